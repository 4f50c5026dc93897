"""The server's YAML configuration: listen addresses, the state store, per-asset pipelines.

``configs/server.example.yaml`` documents every key. The file is read with
``yaml.safe_load`` into frozen dataclasses; every mistake raises `ConfigError`
naming the file, the key and what was expected, because a server that starts
with a typo'd key silently ignored would monitor the wrong thing for months.

Command-line flags (``--grpc-listen``, ``--metrics-listen``, ``--state``) win
over the file, so scripts and tests need no config file at all.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

from gearwatch.common.config_file import load_yaml
from gearwatch.common.ids import check_asset_id, split_host_port
from gearwatch.common.wire import MAX_SAMPLES_PER_REV, MIN_SAMPLES_PER_REV
from gearwatch.server.audit import audit_path_for
from gearwatch.server.budget import AssetBudget
from gearwatch.server.detector_runner import DEFAULT_DEADLINE_SECONDS
from gearwatch.server.pipeline_config import (
    DEFAULT_PIPELINE,
    ConfigError,
    PipelineConfig,
    parse_pipeline,
)
from gearwatch.server.security_config import (
    AuthConfig,
    TlsFiles,
    parse_grpc_security,
    parse_tls_files,
)
from gearwatch.server.store_select import describe_spec, is_database_url, state_spec

__all__ = [
    "DEFAULT_AUDIT_FILE",
    "DEFAULT_GRPC_LISTEN",
    "DEFAULT_MAX_ASSETS",
    "DEFAULT_MAX_ASSETS_PER_IDENTITY",
    "DEFAULT_METRICS_LISTEN",
    "DEFAULT_STATE_FILE",
    "OVERRIDE_KEYS",
    "AdmissionConfig",
    "AssetBudget",
    "ConfigError",
    "DetectorWorkConfig",
    "GrpcConfig",
    "MetricsConfig",
    "ServerConfig",
    "StateConfig",
    "UnknownAssets",
    "load_server_config",
    "split_host_port",
]

log = logging.getLogger(__name__)

DEFAULT_GRPC_LISTEN = "127.0.0.1:50051"
DEFAULT_METRICS_LISTEN = "127.0.0.1:9109"
DEFAULT_STATE_FILE = "gearwatch-state.sqlite"
DEFAULT_AUDIT_FILE = "gearwatch-audit.sqlite"
"""The audit trail's file, in the current directory, of a server on a shared database."""

OVERRIDE_KEYS = frozenset({"grpc_listen", "metrics_listen", "state"})
"""Keys `load_server_config` takes as overrides: the ``argparse`` dests of the CLI flags."""

_MAX_INT32 = 2**31 - 1


class UnknownAssets(enum.StrEnum):
    """What the server does with an asset the configuration does not list."""

    ACCEPT = "accept"
    REFUSE = "refuse"


@dataclass(frozen=True)
class GrpcConfig:
    """The agent-facing gRPC port.

    ``max_streams`` bounds concurrent agent streams (None: one per asset the
    server may hold, ``admission.max_assets``). A stream holds no thread
    (`gearwatch.server.ingest_stream`), so the cap is a number of agents,
    budgeted by memory: ≈ 46 kB of server RSS per open idle stream and its
    connection, measured at 1,000 (``benchmarks/bench_stream_memory.py``),
    ≈ 92 MB at the default 2,000, beside the assets' own state;
    ``max_message_bytes`` bounds one message in either direction;
    ``hello_timeout_seconds`` is how long a new stream may take to send its
    Hello (it holds a stream slot meanwhile) before it is ended.
    ``max_workers`` is the thread count of the former thread-per-stream
    server: still read, so configurations in the field load, but ignored
    (a warning says so).
    """

    listen: str = DEFAULT_GRPC_LISTEN
    max_workers: int | None = None
    max_streams: int | None = None
    max_message_bytes: int = 16 * 1024 * 1024
    hello_timeout_seconds: float = 10.0


DEFAULT_MAX_ASSETS = 2_000
"""Assets a server holds at most (configured, stored, or created by a first valid frame).

The budget is the scrape: an asset of the default pipeline exposes 34 series
and 2.7 kB, so 2,000 make a 5.3 MB scrape of 68,000 series, rendered in 0.27 s
from scratch (133 µs an asset measured), a thirtieth of Prometheus' default
10 s scrape timeout; and about 0.3 GB of server memory at the measured 141 kB
an asset.
"""

DEFAULT_MAX_ASSETS_PER_IDENTITY = 100
"""New assets one authenticated identity may create (a grant like ``line-2-*``).

An identity is one agent box or gateway: 100 gearboxes is beyond one line's,
and a leaked token then takes at most a twentieth of the server's cap.
"""


@dataclass(frozen=True)
class AdmissionConfig:
    """Which streams and assets the server admits (`gearwatch.server.stream_admission`).

    ``max_assets`` bounds the assets the server holds; ``max_assets_per_identity``
    bounds the new assets each authenticated identity may create (assets it
    did not create, such as configured ones, do not count against it).
    """

    max_assets: int = DEFAULT_MAX_ASSETS
    max_assets_per_identity: int = DEFAULT_MAX_ASSETS_PER_IDENTITY


@dataclass(frozen=True)
class DetectorWorkConfig:
    """Where batches' detector work runs (`gearwatch.server.detector_runner`).

    ``workers`` batches compute at once (None: one per core);
    ``deadline_seconds`` is how long one batch's detector work may take
    before the detector running is quarantined on that asset.
    """

    workers: int | None = None
    deadline_seconds: float = DEFAULT_DEADLINE_SECONDS


@dataclass(frozen=True)
class MetricsConfig:
    """The Prometheus endpoint (``/metrics``, landing page at ``/``); HTTPS with ``tls``."""

    listen: str = DEFAULT_METRICS_LISTEN
    tls: TlsFiles | None = None


@dataclass(frozen=True)
class StateConfig:
    """The state store: an SQLite file (an absolute path) or a PostgreSQL URL (a `str`).

    ``state.path`` in the file gives an SQLite file, ``state.url`` a shared
    PostgreSQL database (`gearwatch.server.store_select`); ``--state`` either.
    A URL stays a `str`: a `Path` would eat one of its slashes.

    Attributes
    ----------
    spec : str or Path
        What `gearwatch.server.store_select.open_store` opens.
    audit_path : Path or None
        The audit trail's file (``state.audit_path``); None: beside an SQLite
        file, `DEFAULT_AUDIT_FILE` in the current directory for a database.
    """

    spec: str | Path
    audit_path: Path | None = None

    @property
    def shared(self) -> bool:
        """Whether the store is a database replicas share (PostgreSQL)."""
        return is_database_url(self.spec)

    @property
    def where(self) -> str:
        """The store as logs and messages name it (a URL without its password)."""
        return describe_spec(self.spec)

    @property
    def path(self) -> Path:
        """The SQLite file; `ConfigError` for a database URL (it has no file)."""
        if isinstance(self.spec, str):
            raise ConfigError("state: a PostgreSQL database has no state file path")
        return self.spec

    @property
    def audit_file(self) -> Path:
        """Where the operator actions' trail is kept.

        Beside an SQLite file, under its lock; for a shared database, a file
        of this replica's own (``state.audit_path``, else `DEFAULT_AUDIT_FILE`
        in the current directory): each replica records the actions it serves.
        """
        if self.audit_path is not None:
            return self.audit_path
        if isinstance(self.spec, str):
            return Path.cwd() / DEFAULT_AUDIT_FILE
        return audit_path_for(self.spec)


@dataclass(frozen=True)
class ServerConfig:
    """The whole server configuration.

    Attributes
    ----------
    grpc, metrics, state
        The sections of the same names.
    default_pipeline : PipelineConfig
        The pipeline of an asset without its own entry.
    unknown_assets : UnknownAssets
        Whether an asset not under ``assets`` is served with the default
        pipeline or refused.
    assets : Mapping[str, PipelineConfig]
        The assets listed in the file, each with its pipeline.
    source : Path or None
        The file read, if any (for messages).
    tls, auth : TlsFiles, AuthConfig or None
        The gRPC port's TLS and its identities (``gearwatch.server.security_config``).
    detector_work : DetectorWorkConfig
        Workers and the deadline of a batch's detector work.
    admission : AdmissionConfig
        The asset caps, server-wide and per identity.
    asset_budget : AssetBudget
        What one asset may cost (``gearwatch.server.budget``): the longest
        revolution it may take derives from it.
    """

    grpc: GrpcConfig = GrpcConfig()
    metrics: MetricsConfig = MetricsConfig()
    state: StateConfig = field(default_factory=lambda: StateConfig(Path.cwd() / DEFAULT_STATE_FILE))
    default_pipeline: PipelineConfig = DEFAULT_PIPELINE
    unknown_assets: UnknownAssets = UnknownAssets.ACCEPT
    assets: Mapping[str, PipelineConfig] = field(default_factory=lambda: MappingProxyType({}))
    source: Path | None = None
    tls: TlsFiles | None = None
    auth: AuthConfig | None = None
    detector_work: DetectorWorkConfig = DetectorWorkConfig()
    admission: AdmissionConfig = AdmissionConfig()
    asset_budget: AssetBudget = field(default_factory=AssetBudget)

    def pipeline_for(self, asset: str) -> PipelineConfig | None:
        """The pipeline ``asset`` runs, or None if the server refuses it."""
        listed = self.assets.get(asset)
        if listed is not None:
            return listed
        if self.unknown_assets is UnknownAssets.ACCEPT:
            return self.default_pipeline
        return None


# -- values --------------------------------------------------------------------


def _listen(value: Any, where: str) -> str:
    try:
        split_host_port(value)
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return str(value)


def _int(value: Any, where: str, low: int, high: int = _MAX_INT32) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{where}: expected an integer from {low} to {high}, got {value!r}")
    return value


def _seconds(value: Any, where: str, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= value <= high:
        raise ConfigError(
            f"{where}: expected a number of seconds from {low:g} to {high:g}, got {value!r}"
        )
    return float(value)


def _section(data: Any, where: str, keys: set[str]) -> Mapping[str, Any]:
    """A mapping with only ``keys`` (an absent or empty section is an empty mapping)."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(str(k) for k in set(data) - keys)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown} (expected {', '.join(sorted(keys))})")
    return data


def _path(value: Any, where: str, base: Path) -> Path:
    if not isinstance(value, str | Path) or not str(value) or "\0" in str(value):
        raise ConfigError(f"{where}: expected a file path, got {value!r}")
    try:
        path = Path(value).expanduser()
    except RuntimeError as exc:  # "~name" of a user this system does not know
        raise ConfigError(f"{where}: cannot expand {value!r}: {exc}") from None
    return path if path.is_absolute() else base / path


# -- sections ------------------------------------------------------------------


def _grpc(data: Any, where: str, max_assets: int) -> GrpcConfig:
    """The grpc section; ``max_streams`` is at most ``max_assets`` (a stream holds an asset)."""
    section = _section(
        data,
        where,
        {"listen", "max_workers", "max_streams", "max_message_bytes", "hello_timeout_seconds"},
    )
    default = GrpcConfig()
    workers = section.get("max_workers")
    if workers is not None:
        workers = _int(workers, f"{where}.max_workers", 1)
        log.warning(
            "%s.max_workers is deprecated and ignored: a stream no longer holds a thread; "
            "the stream cap is grpc.max_streams (left out: admission.max_assets, %d)",
            where,
            max_assets,
        )
    streams = section.get("max_streams")
    if streams is not None:
        # Beyond the asset cap a stream could only be refused too_many_assets.
        streams = _int(
            streams, f"{where}.max_streams (at most admission.max_assets)", 1, max_assets
        )
    message_bytes = section.get("max_message_bytes", default.max_message_bytes)
    return GrpcConfig(
        listen=_listen(section.get("listen", default.listen), f"{where}.listen"),
        max_workers=workers,
        max_streams=streams,
        max_message_bytes=_int(message_bytes, f"{where}.max_message_bytes", 1024),
        hello_timeout_seconds=_seconds(
            section.get("hello_timeout_seconds", default.hello_timeout_seconds),
            f"{where}.hello_timeout_seconds",
            0.1,
            3600,
        ),
    )


def _detector_work(data: Any, where: str) -> DetectorWorkConfig:
    section = _section(data, where, {"workers", "deadline_seconds"})
    default = DetectorWorkConfig()
    workers = section.get("workers")
    if workers is not None:
        workers = _int(workers, f"{where}.workers", 1, 1024)
    deadline = section.get("deadline_seconds", default.deadline_seconds)
    deadline = _seconds(deadline, f"{where}.deadline_seconds", 0.01, 3600)
    return DetectorWorkConfig(workers=workers, deadline_seconds=deadline)


def _admission(data: Any, where: str) -> AdmissionConfig:
    section = _section(data, where, {"max_assets", "max_assets_per_identity"})
    default = AdmissionConfig()
    return AdmissionConfig(
        max_assets=_int(section.get("max_assets", default.max_assets), f"{where}.max_assets", 1),
        max_assets_per_identity=_int(
            section.get("max_assets_per_identity", default.max_assets_per_identity),
            f"{where}.max_assets_per_identity",
            1,
        ),
    )


def _bytes(section: Mapping[str, Any], key: str, default: int, where: str) -> int:
    return _int(section.get(key, default), f"{where}.{key}", 1 << 20, 2**40)


def _asset_budget(data: Any, where: str) -> AssetBudget:
    section = _section(
        data, where, {"memory_bytes", "state_bytes", "max_samples_per_rev", "max_channels"}
    )
    default = AssetBudget()
    spr = section.get("max_samples_per_rev")
    return AssetBudget(
        memory_bytes=_bytes(section, "memory_bytes", default.memory_bytes, where),
        state_bytes=_bytes(section, "state_bytes", default.state_bytes, where),
        max_samples_per_rev=None
        if spr is None
        else _int(spr, f"{where}.max_samples_per_rev", MIN_SAMPLES_PER_REV, MAX_SAMPLES_PER_REV),
        max_channels=_int(
            section.get("max_channels", default.max_channels), f"{where}.max_channels", 1, 1024
        ),
    )


def _metrics(data: Any, where: str, base: Path) -> MetricsConfig:
    section = _section(data, where, {"listen", "tls"})
    return MetricsConfig(
        listen=_listen(section.get("listen", DEFAULT_METRICS_LISTEN), f"{where}.listen"),
        tls=parse_tls_files(section.get("tls"), f"{where}.tls", base),
    )


def _state(data: Any, where: str, base: Path) -> StateConfig:
    """``state``: ``path`` (an SQLite file) or ``url`` (PostgreSQL), never both; ``audit_path``."""
    section = _section(data, where, {"path", "url", "audit_path"})
    if "path" in section and "url" in section:
        raise ConfigError(
            f"{where}: both path and url given: expected one of them (path: an SQLite file of "
            "this server, url: a postgresql:// database shared by replicas)"
        )
    audit = section.get("audit_path")
    audit_path = None if audit is None else _path(audit, f"{where}.audit_path", base)
    if "url" in section:
        url = section["url"]
        if not isinstance(url, str) or not is_database_url(url):
            raise ConfigError(
                f"{where}.url: expected a postgresql:// (or postgres://) URL, got {url!r} "
                "(an SQLite file goes under state.path)"
            )
        return StateConfig(url, audit_path)
    path = _path(section.get("path", DEFAULT_STATE_FILE), f"{where}.path", base)
    if is_database_url(str(section.get("path", ""))):
        raise ConfigError(f"{where}.path: a database URL goes under state.url, got {path}")
    return StateConfig(path, audit_path)


def _unknown_assets(value: Any, where: str) -> UnknownAssets:
    try:
        return UnknownAssets(value)
    except ValueError:
        raise ConfigError(f"{where}: expected accept or refuse, got {value!r}") from None


def _assets(data: Any, where: str, default: PipelineConfig) -> Mapping[str, PipelineConfig]:
    if data is None:
        return MappingProxyType({})
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of asset id to pipeline")
    assets: dict[str, PipelineConfig] = {}
    for asset, pipeline in data.items():
        if not isinstance(asset, str):
            raise ConfigError(
                f"{where}: asset id {asset!r}: expected a string (quote ids YAML reads as numbers)"
            )
        try:
            check_asset_id(asset)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        assets[asset] = parse_pipeline(pipeline, f"{where}.{asset}", default)
    return MappingProxyType(assets)


_TOP_KEYS = {
    "grpc",
    "metrics",
    "state",
    "default_pipeline",
    "unknown_assets",
    "assets",
    "tls",
    "auth",
    "detector_work",
    "admission",
    "asset_budget",
}


def _parse(data: Any, source: str, base: Path) -> ServerConfig:
    top = _section(data, f"{source}: (top level)", _TOP_KEYS)
    default = parse_pipeline(top.get("default_pipeline"), f"{source}: default_pipeline")
    tls, auth = parse_grpc_security(top.get("tls"), top.get("auth"), source, base)
    admission = _admission(top.get("admission"), f"{source}: admission")
    return ServerConfig(
        grpc=_grpc(top.get("grpc"), f"{source}: grpc", admission.max_assets),
        metrics=_metrics(top.get("metrics"), f"{source}: metrics", base),
        state=_state(top.get("state"), f"{source}: state", base),
        default_pipeline=default,
        unknown_assets=_unknown_assets(
            top.get("unknown_assets", UnknownAssets.ACCEPT.value), f"{source}: unknown_assets"
        ),
        assets=_assets(top.get("assets"), f"{source}: assets", default),
        tls=tls,
        auth=auth,
        detector_work=_detector_work(top.get("detector_work"), f"{source}: detector_work"),
        admission=admission,
        asset_budget=_asset_budget(top.get("asset_budget"), f"{source}: asset_budget"),
    )


def _apply_overrides(config: ServerConfig, overrides: Mapping[str, Any]) -> ServerConfig:
    unknown = sorted(set(overrides) - OVERRIDE_KEYS)
    if unknown:
        raise ConfigError(
            f"overrides: unknown keys {unknown} (expected {', '.join(sorted(OVERRIDE_KEYS))})"
        )
    if overrides.get("grpc_listen") is not None:
        listen = _listen(overrides["grpc_listen"], "command line: --grpc-listen")
        config = replace(config, grpc=replace(config.grpc, listen=listen))
    if overrides.get("metrics_listen") is not None:
        listen = _listen(overrides["metrics_listen"], "command line: --metrics-listen")
        config = replace(config, metrics=replace(config.metrics, listen=listen))
    if overrides.get("state") is not None:
        value = overrides["state"]
        spec: str | Path = (
            str(value)
            if is_database_url(str(value))
            else _path(value, "command line: --state", Path.cwd())
        )
        config = replace(config, state=replace(config.state, spec=state_spec(spec, Path.cwd())))
    return config


def load_server_config(
    path: Path | None, overrides: Mapping[str, Any] | None = None
) -> ServerConfig:
    """Read the server configuration and apply command-line overrides.

    Parameters
    ----------
    path : Path or None
        The YAML file; None uses the defaults (state file in the current
        directory).
    overrides : mapping, optional
        ``grpc_listen``, ``metrics_listen``, ``state`` from the command line;
        None values are ignored, so ``argparse`` dests can be passed as they
        are. A relative ``state`` resolves against the current directory, a
        relative ``state.path`` in the file against the file's folder.

    Raises
    ------
    ConfigError
        Naming the file (or the flag), the key and what was expected.
    """
    if path is None:
        config = ServerConfig(state=StateConfig(Path.cwd() / DEFAULT_STATE_FILE))
    else:
        path = Path(path)
        config = _parse(load_yaml(path), str(path), path.resolve().parent)
        config = replace(config, source=path)
    return _apply_overrides(config, overrides or {})

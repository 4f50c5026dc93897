"""The agent's YAML configuration, read into frozen dataclasses.

One file describes one agent: which server, which asset, where revolutions
come from and how they are cut and batched (``configs/agent.example.yaml``)::

    server: localhost:50051
    asset: gearbox-1
    source: {type: simulator, rate: max, revolutions_per_day: 2000}
    framing: {samples_per_rev: 1200, rpm: 1000}
    batch: {revolutions: 16, max_latency_seconds: 0.5}
    buffer: {type: disk, path: /var/lib/gearwatch/buffer/gearbox-1, max_bytes: 268435456}
    connect_timeout_seconds: 30
    summary_interval_seconds: 60
    heartbeat_seconds: 10
    ack_timeout_seconds: 30

Files are parsed with ``yaml.safe_load`` only. Every error names the file, the
key and what was expected, because an agent is usually configured by someone
reading its log on a remote box. The ``source`` section is kept as a mapping:
each source type reads (and checks) its own keys through `Options`.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from gearwatch.agent.activity import DEFAULT_SUMMARY_INTERVAL
from gearwatch.agent.credentials import ClientTlsConfig, parse_client_tls, parse_token_file
from gearwatch.agent.transport_liveness import ACK_TIMEOUT_SECONDS, HEARTBEAT_SECONDS
from gearwatch.common.config_file import ConfigError
from gearwatch.common.config_file import load_yaml as read_yaml
from gearwatch.common.ids import ASSET_ID_RULE, check_asset_id, check_grpc_target

__all__ = [
    "DEFAULT_BUFFER_BYTES",
    "MIN_BUFFER_BYTES",
    "AgentConfig",
    "BatchConfig",
    "BufferConfig",
    "ConfigError",
    "FramingConfig",
    "Options",
    "SourceConfig",
    "load_config",
    "parse_config",
    "read_yaml",
    "with_overrides",
]

_REQUIRED: Any = object()


class Options:
    """Typed reads of one mapping of a configuration, with errors that locate the value.

    Parameters
    ----------
    data : mapping
        The section as parsed.
    origin : str
        The file (or ``command line``) the section came from.
    prefix : str
        The section's dotted key (``""`` for the top level).

    Examples
    --------
    >>> opts = Options({"revolutions": 16}, "agent.yaml", "batch")
    >>> opts.integer("revolutions", 1, minimum=1)
    16
    >>> opts.number("max_latency_seconds", 0.5)
    0.5
    >>> opts.done()
    """

    def __init__(self, data: Mapping[str, Any], origin: str, prefix: str = "") -> None:
        self._data = data
        self._origin = origin
        self._prefix = prefix
        self._read: set[str] = set()

    @property
    def origin(self) -> str:
        """Where the section came from."""
        return self._origin

    def error(self, key: str, expected: str, got: Any = _REQUIRED) -> ConfigError:
        """A `ConfigError` for ``key``: file, dotted key, expectation and what was found."""
        found = "" if got is _REQUIRED else f", got {got!r}"
        return ConfigError(f"{self._origin}: {self.key(key)}: expected {expected}{found}")

    def key(self, key: str) -> str:
        """The dotted name of ``key`` in this section."""
        return f"{self._prefix}.{key}" if self._prefix else key

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        """The value as parsed; a missing required key is an error."""
        self._read.add(key)
        if key in self._data and self._data[key] is not None:
            return self._data[key]
        if key in self._data and default is _REQUIRED:
            raise self.error(key, "a value", None)
        if default is _REQUIRED:
            raise ConfigError(f"{self._origin}: {self.key(key)}: required key is missing")
        return default

    def string(self, key: str, default: Any = _REQUIRED) -> str:
        """A non-empty string."""
        value = self.raw(key, default)
        if not isinstance(value, str) or not value:
            raise self.error(key, "a non-empty string", value)
        return value

    def optional_string(self, key: str) -> str | None:
        """A non-empty string, or ``None`` when absent or null."""
        return None if self.raw(key, None) is None else self.string(key)

    def integer(self, key: str, default: Any = _REQUIRED, *, minimum: int = 0) -> int:
        """An integer of at least ``minimum`` (booleans are not integers here)."""
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.error(key, f"an integer >= {minimum}", value)
        return value

    def optional_integer(self, key: str, *, minimum: int = 0) -> int | None:
        """An integer of at least ``minimum``, or ``None`` when absent or null."""
        return None if self.raw(key, None) is None else self.integer(key, minimum=minimum)

    def number(self, key: str, default: Any = _REQUIRED, *, zero: bool = False) -> float:
        """A finite number above zero (or at least zero, with ``zero=True``)."""
        value = self.raw(key, default)
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or value < 0
            or (value == 0 and not zero)
        ):
            raise self.error(key, "a number >= 0" if zero else "a positive number", value)
        return float(value)

    def optional_number(self, key: str, default: float | None = None) -> float | None:
        """A positive finite number, or ``None`` when null (``default`` when absent)."""
        if key in self._data and self._data[key] is None:
            self._read.add(key)
            return None
        if key not in self._data:
            self._read.add(key)
            return default
        return self.number(key)

    def section(self, key: str) -> Options:
        """A nested mapping (empty when absent)."""
        value = self.raw(key, {})
        if not isinstance(value, Mapping):
            raise self.error(key, "a mapping", value)
        return Options(value, self._origin, self.key(key))

    def mapping(self) -> Mapping[str, Any]:
        """The whole section, read-only."""
        return MappingProxyType(dict(self._data))

    def done(self, *, ignore: frozenset[str] = frozenset()) -> None:
        """Raise if the section holds a key nobody read (a typo must not pass silently)."""
        unknown = sorted(str(k) for k in self._data if k not in self._read and k not in ignore)
        if unknown:
            where = self._prefix or "the top level"
            raise ConfigError(f"{self._origin}: unknown key(s) in {where}: {', '.join(unknown)}")


@dataclass(frozen=True)
class FramingConfig:
    """How revolutions are cut: points per revolution, and the rate and speed if time-sampled.

    ``fs`` (Hz) and ``rpm`` are ``None`` for angular data, or when the file states
    its rate or a tacho channel gives the speed.
    """

    samples_per_rev: int = 1200
    fs: float | None = None
    rpm: float | None = None


@dataclass(frozen=True)
class BatchConfig:
    """Revolutions per message, and how long the oldest may wait for a batch to fill."""

    revolutions: int = 16
    max_latency_seconds: float = 0.5


DEFAULT_BUFFER_BYTES = 256 * 1024 * 1024
"""Default bound of a disk buffer: about 52 000 revolutions of 1200 samples (51 min at 17/s)."""

MIN_BUFFER_BYTES = 1024 * 1024


@dataclass(frozen=True)
class BufferConfig:
    """Where unacknowledged revolutions wait for their acknowledgement.

    ``type: memory`` keeps up to ``max_revolutions``; when full the source
    waits (backpressure): right for replays of recordings, which lose nothing
    by pausing. ``type: disk`` keeps them in the folder ``path`` (one per
    agent), at most ``max_bytes``, survives a crash, and when full drops the
    oldest, reported to the server as a gap: right for a live sensor, which
    cannot be paused. ``fsync`` is ``always``, ``batch`` or ``never``
    (`gearwatch.agent.disk_buffer`). ``type`` defaults to ``disk`` when
    ``path`` is given, else ``memory``; a relative ``path`` is taken from the
    working directory.
    """

    max_revolutions: int = 4096
    type: str = "memory"
    path: Path | None = None
    max_bytes: int = DEFAULT_BUFFER_BYTES
    fsync: str = "batch"


@dataclass(frozen=True)
class SourceConfig:
    """The source type and its own options (read by the source through `Options`)."""

    type: str
    options: Mapping[str, Any]
    origin: str

    def reader(self) -> Options:
        """An `Options` over this source's keys (``type`` already read)."""
        opts = Options(self.options, self.origin, "source")
        opts.raw("type", None)
        return opts


@dataclass(frozen=True)
class AgentConfig:
    """One agent: server target, asset, source, framing, batching, buffer, connect timeout.

    ``connect_timeout_seconds`` bounds an outage (and the first connection):
    past it the agent gives up; ``None`` retries for ever. ``tls`` and
    ``token_file`` say how it proves itself (``gearwatch.agent.credentials``).
    ``summary_interval_seconds`` paces the log: one summary line per interval,
    and rejected frames at most one line per reason per interval
    (`gearwatch.agent.activity`).

    ``heartbeat_seconds``: after that long with nothing sent, the agent sends
    an empty batch, so a proxy's idle timeout (HAProxy's ``timeout
    client/server``) never cuts a quiet stream; keep it well below that
    timeout. ``ack_timeout_seconds``: a stream whose oldest batch or heartbeat
    has waited that long for its Ack is given up and reopened (a replica that
    hung behind a proxy); keep it above the server's worst batch (its 5 s
    detector deadline several times over). ``None`` turns either off
    (`gearwatch.agent.transport_liveness`).
    """

    server: str
    asset: str
    source: SourceConfig
    agent_id: str = field(default_factory=socket.gethostname)
    """Names the agent in the server's log; the host name unless configured."""
    framing: FramingConfig = FramingConfig()
    batch: BatchConfig = BatchConfig()
    buffer: BufferConfig = BufferConfig()
    connect_timeout_seconds: float | None = 30.0
    origin: str = "command line"
    tls: ClientTlsConfig | None = None
    token_file: Path | None = None
    summary_interval_seconds: float = DEFAULT_SUMMARY_INTERVAL
    heartbeat_seconds: float | None = HEARTBEAT_SECONDS
    ack_timeout_seconds: float | None = ACK_TIMEOUT_SECONDS


def _server(opts: Options) -> str:
    target = opts.string("server")
    try:
        return check_grpc_target(target)
    except ValueError as exc:
        raise opts.error(
            "server", f"HOST:PORT (or a gRPC target such as unix:PATH): {exc}", target
        ) from None


def _asset(opts: Options) -> str:
    asset = opts.string("asset")
    try:
        return check_asset_id(asset)
    except ValueError:
        raise opts.error("asset", ASSET_ID_RULE, asset) from None


def _framing(opts: Options) -> FramingConfig:
    framing = FramingConfig(
        samples_per_rev=opts.integer("samples_per_rev", 1200, minimum=8),
        fs=opts.optional_number("fs"),
        rpm=opts.optional_number("rpm"),
    )
    opts.done()
    return framing


def _batch(opts: Options) -> BatchConfig:
    batch = BatchConfig(
        revolutions=opts.integer("revolutions", 16, minimum=1),
        max_latency_seconds=opts.number("max_latency_seconds", 0.5),
    )
    opts.done()
    return batch


def _only_for(opts: Options, keys: tuple[str, ...], kind: str) -> None:
    for key in keys:
        if key in opts.mapping():
            raise opts.error(key, f"no value: it applies to type {kind}", opts.raw(key, None))


def _disk_buffer(opts: Options) -> BufferConfig:
    _only_for(opts, ("max_revolutions",), "memory")
    path = opts.optional_string("path")
    if path is None:
        raise opts.error("path", "the folder of the disk buffer (type disk)")
    fsync = opts.string("fsync", "batch")
    if fsync not in ("always", "batch", "never"):
        raise opts.error("fsync", "always, batch or never", fsync)
    try:
        folder = Path(path).expanduser().absolute()
    except RuntimeError:  # "~name" of a user this system does not know
        raise opts.error("path", "a folder (no home folder for its ~user)", path) from None
    buffer = BufferConfig(
        type="disk",
        path=folder,
        max_bytes=opts.integer("max_bytes", DEFAULT_BUFFER_BYTES, minimum=MIN_BUFFER_BYTES),
        fsync=fsync,
    )
    opts.done()
    return buffer


def _buffer(opts: Options, batch: BatchConfig) -> BufferConfig:
    kind = opts.string("type", "disk" if opts.raw("path", None) is not None else "memory")
    if kind == "disk":
        return _disk_buffer(opts)
    if kind != "memory":
        raise opts.error("type", "memory or disk", kind)
    _only_for(opts, ("path", "max_bytes", "fsync"), "disk")
    buffer = BufferConfig(max_revolutions=opts.integer("max_revolutions", 4096, minimum=1))
    opts.done()
    if buffer.max_revolutions < batch.revolutions:
        raise opts.error(
            "max_revolutions",
            f"at least batch.revolutions ({batch.revolutions})",
            buffer.max_revolutions,
        )
    return buffer


def _source(opts: Options) -> SourceConfig:
    section = opts.section("source")
    kind = section.string("type")
    return SourceConfig(type=kind, options=section.mapping(), origin=opts.origin)


def parse_config(data: Any, origin: str) -> AgentConfig:
    """Check parsed YAML (or the equivalent built from the command line) and freeze it.

    Parameters
    ----------
    data : Any
        What ``yaml.safe_load`` returned.
    origin : str
        Named in every error: the file, or ``command line``.

    Raises
    ------
    ConfigError
        Naming the origin, the key and what was expected.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{origin}: expected a mapping at the top level, got {data!r}")
    opts = Options(data, origin)
    batch = _batch(opts.section("batch"))
    tls = parse_client_tls(opts)
    config = AgentConfig(
        server=_server(opts),
        asset=_asset(opts),
        source=_source(opts),
        agent_id=opts.raw("agent_id", socket.gethostname()),
        framing=_framing(opts.section("framing")),
        batch=batch,
        buffer=_buffer(opts.section("buffer"), batch),
        connect_timeout_seconds=opts.optional_number("connect_timeout_seconds", 30.0),
        origin=origin,
        tls=tls,
        token_file=parse_token_file(opts, tls),
        summary_interval_seconds=opts.number("summary_interval_seconds", DEFAULT_SUMMARY_INTERVAL),
        heartbeat_seconds=opts.optional_number("heartbeat_seconds", HEARTBEAT_SECONDS),
        ack_timeout_seconds=opts.optional_number("ack_timeout_seconds", ACK_TIMEOUT_SECONDS),
    )
    if not isinstance(config.agent_id, str):
        raise opts.error("agent_id", "a string", config.agent_id)
    opts.done()
    return config


def load_config(path: Path | str) -> AgentConfig:
    """Read and check an agent configuration file."""
    file = Path(path)
    return parse_config(read_yaml(file), str(file))


def with_overrides(data: Any, overrides: Mapping[str, Any], origin: str) -> dict[str, Any]:
    """A copy of parsed YAML (``None`` for none) with dotted keys set.

    The command line's options are applied this way (``{"framing.rpm": 1000.0}``),
    so they pass through the same checks as the file's values.
    """
    if data is not None and not isinstance(data, Mapping):
        raise ConfigError(f"{origin}: expected a mapping at the top level, got {data!r}")
    merged: dict[str, Any] = dict(data or {})
    for dotted, value in overrides.items():
        *parents, leaf = dotted.split(".")
        node = merged
        for part in parents:
            child = node.get(part)
            node[part] = dict(child) if isinstance(child, Mapping) else {}
            node = node[part]
        node[leaf] = value
    return merged

"""The server process: state store, metrics endpoint, ingest and gRPC, started and stopped together.

Start order follows the data: every configured pipeline is built once first
(a bad detector parameter must stop the server naming the file, asset and
detector, not end every stream later), then the store (a damaged state file
must stop the server before it accepts a frame), then the metrics endpoint, the ingest
that restores every asset's baseline, and last the gRPC port. Stop order is
the reverse, after health turns NOT_SERVING and open batches are committed.

The store is what ``state`` names (`gearwatch.server.store_select`): an SQLite
file this server holds alone, or a PostgreSQL database that replicas share.
On a shared database nothing is restored at start: each asset is acquired
and loaded when its stream opens and let go when it ends
(`gearwatch.server.ingest.Ingest.release`, told by the admission's signals),
and the audit trail is this replica's own file (`StateConfig.audit_file`).
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator
from dataclasses import replace
from types import FrameType

from prometheus_client import CollectorRegistry

from gearwatch.server.audit import AuditStore
from gearwatch.server.audited_admin import AuditedAdmin, peer_identity, principal_identity
from gearwatch.server.auth import AuthInterceptor
from gearwatch.server.config import ConfigError, ServerConfig, UnknownAssets, split_host_port
from gearwatch.server.detector_runner import DetectorRunner
from gearwatch.server.grpc_service import AioServer, build_grpc_server, shutdown
from gearwatch.server.health import ServedHealth
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.metrics_http import MetricsHttpServer, cannot_listen, start_metrics_http
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, PipelineConfig
from gearwatch.server.plugin_host import PluginError, PluginHost
from gearwatch.server.status_page import SAMPLE_SECONDS, StatusPage
from gearwatch.server.store_api import StateStore
from gearwatch.server.store_select import open_store
from gearwatch.server.stream_admission import (
    AdmissionSignals,
    ForgettingSignals,
    StreamAdmission,
    StreamRefusal,
)
from gearwatch.server.tls import grpc_server_credentials, https_context

__all__ = ["ServerApp", "check_pipelines", "serve_until_signalled"]

log = logging.getLogger(__name__)


def _pipelines(config: ServerConfig) -> Iterator[tuple[str, PipelineConfig]]:
    """Each configured pipeline with the key it came from.

    The default pipeline counts when it serves unlisted assets or the file
    gave one; the built-in default of a server that refuses unlisted assets
    never runs, so a host without its plugins may still serve the listed ones.
    """
    if config.unknown_assets is UnknownAssets.ACCEPT or config.default_pipeline != DEFAULT_PIPELINE:
        yield "default_pipeline", config.default_pipeline
    for asset, pipeline in config.assets.items():
        yield f"assets.{asset}", pipeline


def check_pipelines(config: ServerConfig, host: PluginHost) -> None:
    """Build every configured detector once; `ConfigError` naming file, asset and detector.

    A detector's parameters are checked when it is built, which the server
    otherwise does when an asset's stream opens: a bad value would let the
    server start and then end every stream INTERNAL. Identical pipelines (the
    assets that take the default) are built once.
    """
    source = config.source or "(defaults)"
    checked: list[PipelineConfig] = []
    for where, pipeline in _pipelines(config):
        if pipeline in checked:
            continue
        checked.append(pipeline)
        for spec in pipeline.detectors:
            try:
                AssetPipeline(where, replace(pipeline, detectors=(spec,)), host)
            except (PluginError, ValueError) as exc:
                raise ConfigError(
                    f"{source}: {where}: detector {spec.name!r} (plugin {spec.plugin!r}): {exc}"
                ) from exc


class _Releasing:
    """Admission signals that also let the ingest drop an asset whose stream ended.

    On a shared store an asset is held only while a stream of it is open
    here (`Ingest.release`); the admission reports the end as the asset's
    disconnection, after the stream's last batch.
    """

    def __init__(self, signals: AdmissionSignals, ingest: Ingest) -> None:
        self._signals = signals
        self._ingest = ingest
        self._admission: StreamAdmission | None = None

    def bind_admission(self, admission: StreamAdmission) -> None:
        """The admission whose count of existing assets a shared store's release gives back."""
        self._admission = admission

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count ``count`` refusals for ``reason``."""
        self._signals.stream_refused(reason, count)

    def asset_connected(self, asset: str, connected: bool) -> None:
        """Report the connection; at a disconnection, release the asset at the ingest."""
        self._signals.asset_connected(asset, connected)
        if not connected:
            self._ingest.release(asset)
            if self._ingest.shared and self._admission is not None:
                self._admission.forget(asset)  # held here no more: not counted against the cap

    def asset_reserved(self, asset: str) -> None:
        """Keep ``asset`` out of sight until it commits something."""
        self._signals.asset_reserved(asset)

    def asset_released(self, asset: str) -> None:
        """Forget a reserved asset that committed nothing."""
        self._signals.asset_released(asset)


class ServerApp:
    """A gearwatch server, in-process (the CLI, the demo and tests use it alike).

    Parameters
    ----------
    config : ServerConfig
        Addresses, state file, pipelines.
    registry : CollectorRegistry or None
        Metrics registry; None makes a fresh one with the process collectors.
    host : PluginHost or None
        Detector plugins; None loads the installed ones.
    detector_deadline : float or None
        Seconds a batch's detector work may take before the overrunning
        detector is quarantined on that asset (`gearwatch.server.ingest.Ingest`);
        None: the configuration's ``detector_work.deadline_seconds``.
    detector_workers : int or None
        Batches whose detectors run at once; None: the configuration's
        ``detector_work.workers`` (by default one per core).
    status_sample_seconds : float
        Seconds between two samples of the status page at ``/`` on the
        metrics port (`gearwatch.server.status_page`).
    """

    def __init__(
        self,
        config: ServerConfig,
        *,
        registry: CollectorRegistry | None = None,
        host: PluginHost | None = None,
        detector_deadline: float | None = None,
        detector_workers: int | None = None,
        status_sample_seconds: float = SAMPLE_SECONDS,
    ) -> None:
        self.config = config
        work = config.detector_work
        self._deadline = work.deadline_seconds if detector_deadline is None else detector_deadline
        self._workers = work.workers if detector_workers is None else detector_workers
        self._registry = registry
        self._host = host
        self._started = False
        self.ingest: Ingest | None = None
        self.grpc_port = 0
        self.metrics_port = 0
        self._grpc: AioServer | None = None
        self._health: ServedHealth | None = None
        self._http: MetricsHttpServer | None = None
        self._store: StateStore | None = None
        self._audit: AuditStore | None = None
        self._status_seconds = status_sample_seconds
        self.status_page: StatusPage | None = None

    def start(self) -> ServerApp:
        """Open the store, restore the assets, and start serving; returns ``self``."""
        host = self._host or PluginHost()
        check_pipelines(self.config, host)
        state = self.config.state
        self._store = open_store(state.spec, exclusive=True)
        try:
            # The operator actions' trail: beside an SQLite file, under its lock; this
            # replica's own file for a shared database (`StateConfig.audit_file`).
            self._audit = AuditStore(state.audit_file)
            metrics = ServerMetrics(self._registry)
            https = self.config.metrics.tls
            self.status_page = StatusPage(
                metrics.registry, version=metrics.version, sample_seconds=self._status_seconds
            )
            self._http, self.metrics_port = start_metrics_http(
                self.config.metrics.listen,
                metrics.registry,
                version=metrics.version,
                tls=None if https is None else https_context(https),
                board=metrics.collector,
                status=self.status_page,
            )
            self.ingest = Ingest(
                self.config,
                self._store,
                metrics,
                host,
                runner=DetectorRunner(self._workers),
                deadline=self._deadline,
                store_errors=metrics.store_failed,
            )
            self.status_page.attach(self.ingest)
            grpc_config, tls, auth = self.config.grpc, self.config.tls, self.config.auth
            credentials = None if tls is None else grpc_server_credentials(tls)
            try:
                identify = peer_identity if auth is None else principal_identity(auth)
                self._grpc, self._health, self.grpc_port = build_grpc_server(
                    self.ingest,
                    AuditedAdmin(self.ingest, self._audit, identify),
                    grpc_config.listen,
                    max_streams=grpc_config.max_streams,
                    max_message_bytes=grpc_config.max_message_bytes,
                    credentials=credentials,
                    interceptors=() if auth is None else (AuthInterceptor(auth),),
                    hello_timeout=grpc_config.hello_timeout_seconds,
                    admission=self.config.admission,
                    signals=_Releasing(
                        ForgettingSignals(metrics, self.ingest.forget_uncommitted), self.ingest
                    ),
                    max_channels=self.config.asset_budget.max_channels,
                )
            except OSError as exc:  # gRPC's text says neither the port's use nor why
                raise cannot_listen(grpc_config.listen, "gRPC", exc) from exc
            self._grpc.start()
        except BaseException:
            self.stop(grace=0.0)
            raise
        self._started = True
        log.info(
            "gearwatch server: gRPC on port %d, metrics on port %d, state %s%s, audit trail %s",
            self.grpc_port,
            self.metrics_port,
            state.where,
            " (shared: assets acquired per stream)" if state.shared else "",
            state.audit_file,
        )
        return self

    def stop(self, grace: float = 5.0) -> None:
        """Stop serving (health NOT_SERVING, commit open batches), close the store; idempotent."""
        if self._grpc is not None and self._health is not None:
            shutdown(self._grpc, self._health, grace)
            self._grpc = None
        if self.status_page is not None:
            self.status_page.stop()
        if self._http is not None:
            self._http.stop()
            self._http = None
        if self.ingest is not None:
            self.ingest.close()
        if self._audit is not None:  # before the store: its lock guards the audit file too
            self._audit.close()
            self._audit = None
        if self._store is not None:
            self._store.close()
            self._store = None
        self._started = False

    def __enter__(self) -> ServerApp:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_until_signalled(app: ServerApp, *, grace: float = 10.0) -> None:
    """Run ``app`` until SIGTERM or SIGINT, then shut it down gracefully."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.warning("gearwatch server: %s received, shutting down", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        app.start()
        metrics_host, _ = split_host_port(app.config.metrics.listen)
        scheme = "http" if app.config.metrics.tls is None else "https"
        print(
            f"gearwatch server: gRPC {app.config.grpc.listen} (port {app.grpc_port}), "
            f"metrics {scheme}://{metrics_host}:{app.metrics_port}/metrics "
            f"(status page at /), "
            f"state {app.config.state.where}",
            flush=True,
        )
        stop.wait()
    finally:
        app.stop(grace)
        for sig, handler in previous.items():
            signal.signal(sig, handler)

"""The gRPC face of the server: Ingest, Admin and health on one ``grpc.aio`` server.

The Ingest stream is a coroutine (`gearwatch.server.ingest_stream`): an open
stream holds no thread, so the stream cap (``grpc.max_streams``) is a number
of agents, not of threads. Each batch's validation and apply run on one
bounded batch pool sized from the cores (`batch_threads`). Admin calls are
sync handlers on a small fixed pool (`UNARY_WORKERS`); health is a coroutine
too (`gearwatch.server.health`), so a probe's open Watch costs no thread.
The server runs on its own event-loop thread (`gearwatch.server.aio_server`)
so sync code builds, starts and stops it as it would a ``grpc.Server``.

The Admin service is `gearwatch.server.admin_service`; exceptions become
status codes in one place, `gearwatch.server.grpc_errors.status_for`.

Examples
--------
>>> server, health, port = build_grpc_server(sink, admin, "127.0.0.1:0")  # doctest: +SKIP
>>> server.start()  # doctest: +SKIP
>>> shutdown(server, health, grace=5.0)  # on SIGTERM  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gearwatch.server.admin_service import AdminHandler, AdminServicer, admin_rpc_handler
from gearwatch.server.aio_server import AioServer
from gearwatch.server.auth import AuthInterceptor
from gearwatch.server.config import AdmissionConfig
from gearwatch.server.frames import DEFAULT_MAX_CHANNELS, FrameSink
from gearwatch.server.health import ServedHealth
from gearwatch.server.ingest_stream import (
    DEFAULT_HELLO_TIMEOUT_SECONDS,
    DEFAULT_MAX_MESSAGE_BYTES,
    IngestServicer,
    batch_threads,
)
from gearwatch.server.stream_admission import AdmissionSignals, StreamAdmission
from gearwatch.v1 import ingest_pb2

__all__ = [
    "DEFAULT_HELLO_TIMEOUT_SECONDS",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "KEEPALIVE_OPTIONS",
    "UNARY_WORKERS",
    "AioServer",
    "IngestServicer",
    "build_grpc_server",
    "server_options",
    "shutdown",
]

log = logging.getLogger(__name__)

UNARY_WORKERS = 4
"""Threads running the sync Admin handlers (and their auth checks); operator calls are rare."""

KEEPALIVE_OPTIONS: tuple[tuple[str, int], ...] = (
    # The server pings every agent every 20 s and drops one silent for 10 s more:
    # a dead (half-open) connection frees its asset within 30 s, so an agent that
    # reconnects meanwhile is refused `asset_streaming` for 30 s at most
    # (gearwatch.server.stream_admission). Pings go out on an idle stream too.
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.http2.max_pings_without_data", 0),
    # Agents ping every 20 s (gearwatch.agent.transport.KEEPALIVE_OPTIONS) even when
    # no data flows; accepting pings 10 s apart leaves a factor of two before the
    # server would answer them with GOAWAY (too_many_pings). The key is gRPC's
    # GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS, whose string has no
    # "recv" in it: a misspelt key is ignored silently and the 5-minute default
    # cuts an idle agent off after three pings (tests/server/test_limits.py).
    ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
    ("grpc.http2.max_ping_strikes", 2),
    ("grpc.keepalive_permit_without_calls", 1),
)
"""Keepalive settings; they must agree with the agent's (a test checks it)."""

_STREAM_METHOD = ingest_pb2.DESCRIPTOR.services_by_name["Ingest"].methods_by_name["Stream"]


def _handlers(
    ingest: IngestServicer, admin: AdminServicer
) -> list[grpc.GenericRpcHandler[Any, Any]]:
    """Method handlers named from the proto descriptor, typed (the generated module is not)."""
    stream = grpc.stream_stream_rpc_method_handler(
        ingest.stream,
        request_deserializer=ingest_pb2.AgentMessage.FromString,
        response_serializer=ingest_pb2.ServerMessage.SerializeToString,
    )
    return [
        grpc.method_handlers_generic_handler(
            _STREAM_METHOD.containing_service.full_name, {_STREAM_METHOD.name: stream}
        ),
        admin_rpc_handler(admin),
    ]


def server_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """Channel arguments of the server: message size limits and `KEEPALIVE_OPTIONS`.

    No buffer or window argument is set: an open idle stream with its
    connection costs ≈ 46 kB of server RSS whatever they are (BDP probing,
    lookahead bytes, write buffer, frame size, TCP read chunks, HPACK tables,
    optimization target, concurrent streams: all within 1 % of the default,
    ``benchmarks/bench_stream_memory.py``), while some slow large messages.
    """
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        # gRPC shares ports by default (SO_REUSEPORT): a second server on the same
        # address would silently take half the agents. Fail to bind instead.
        ("grpc.so_reuseport", 0),
        *KEEPALIVE_OPTIONS,
    ]


_INGEST: weakref.WeakKeyDictionary[AioServer, IngestServicer] = weakref.WeakKeyDictionary()

_SERVICES: Sequence[str] = ("", "gearwatch.v1.Ingest", "gearwatch.v1.Admin")


def build_grpc_server(
    sink: FrameSink,
    admin: AdminHandler,
    listen: str,
    *,
    max_streams: int | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    extra_handlers: Iterable[grpc.GenericRpcHandler[Any, Any]] = (),
    credentials: grpc.ServerCredentials | None = None,
    interceptors: Sequence[grpc.aio.ServerInterceptor[Any, Any]] = (),
    hello_timeout: float = DEFAULT_HELLO_TIMEOUT_SECONDS,
    admission: AdmissionConfig | None = None,
    signals: AdmissionSignals | None = None,
    max_channels: int = DEFAULT_MAX_CHANNELS,
    threads: int | None = None,
    max_workers: int | None = None,
) -> tuple[AioServer, ServedHealth, int]:
    """Build the gRPC server with Ingest, Admin and health, bound to ``listen`` but not started.

    Parameters
    ----------
    sink : FrameSink
        Where the Ingest stream's frames go.
    admin : AdminHandler
        What the Admin service calls.
    listen : str
        ``HOST:PORT``; port 0 picks a free port (returned).
    max_streams : int or None
        Concurrent Ingest streams; None: one per asset the server may hold
        (``admission.max_assets``), since every admitted stream holds at
        least one asset of its own.
    max_message_bytes : int
        Largest message in either direction.
    extra_handlers : iterable of grpc.GenericRpcHandler
        More services on the same port (reflection, a future auth service).
    credentials : grpc.ServerCredentials or None
        TLS (``gearwatch.server.tls``); None listens in plaintext.
    interceptors : sequence of grpc.aio.ServerInterceptor
        Run before every handler (``gearwatch.server.auth.AuthInterceptor``).
    hello_timeout : float
        Seconds a new stream may wait before its Hello (`IngestServicer`).
    admission : AdmissionConfig or None
        The asset caps (`gearwatch.server.stream_admission`); None: the defaults.
        The assets ``admin.status()`` lists when the server is built exist
        already (configured and stored ones).
    signals : AdmissionSignals or None
        Where refused streams and per-asset connections are reported
        (``gearwatch.server.metrics.ServerMetrics``); an `AuthInterceptor`
        among ``interceptors`` reports its refusals there too.
    max_channels : int
        Vibration channels an asset may have (``asset_budget.max_channels``):
        a frame of one more is rejected ``TOO_MANY_CHANNELS`` on its own.
    threads : int or None
        Threads of the batch pool; None: `batch_threads` of this host's cores.
    max_workers : int or None
        Ignored: the thread count of the former thread-per-stream server,
        still accepted so its callers build (``grpc.max_workers`` in a
        configuration is reported deprecated by `gearwatch.server.config`).

    Returns
    -------
    server : AioServer
        Call ``server.start()``; stop it with `shutdown`.
    health : ServedHealth
        SERVING for ``""``, ``gearwatch.v1.Ingest`` and ``gearwatch.v1.Admin``,
        and no other name.
    port : int
        The bound port.
    """
    caps = admission or AdmissionConfig()
    streams = caps.max_assets if max_streams is None else max_streams
    if streams < 1:
        raise ValueError(f"max_streams must be at least 1, got {streams}")
    admitting = StreamAdmission(
        max_assets=caps.max_assets,
        max_assets_per_identity=caps.max_assets_per_identity,
        existing=[row.asset for row in admin.status()],
        signals=signals,
    )
    bind = getattr(signals, "bind_admission", None)
    if callable(bind):  # signals that act on the admission too (a shared store's releases)
        bind(admitting)
    auth = [i for i in interceptors if isinstance(i, AuthInterceptor)]
    for interceptor in auth:
        interceptor.report_refusals(admitting.refused)
    batch_pool = ThreadPoolExecutor(
        threads or batch_threads(), thread_name_prefix="gearwatch-batch"
    )
    unary_pool = ThreadPoolExecutor(UNARY_WORKERS, thread_name_prefix="gearwatch-unary")
    ingest = IngestServicer(
        sink,
        batch_pool,
        max_streams=streams,
        max_message_bytes=max_message_bytes,
        hello_timeout=hello_timeout,
        admission=admitting,
        identity_of=auth[0].identity_of if auth else None,
        max_channels=max_channels,
    )
    checker = ServedHealth(_SERVICES)
    for service in _SERVICES:
        checker.set(service, health_pb2.HealthCheckResponse.SERVING)
    handlers = [*_handlers(ingest, AdminServicer(admin)), *extra_handlers]
    bound: list[int] = []

    def build() -> grpc.aio.Server:
        server = grpc.aio.server(
            migration_thread_pool=unary_pool,
            handlers=handlers,
            interceptors=list(interceptors),
            options=server_options(max_message_bytes),
        )
        health_pb2_grpc.add_HealthServicer_to_server(checker, server)
        bound.append(_bind(server, listen, credentials))
        return server

    server = AioServer(build, (batch_pool, unary_pool))
    _INGEST[server] = ingest
    return server, checker, bound[0]


def _bind(server: grpc.aio.Server, listen: str, credentials: grpc.ServerCredentials | None) -> int:
    """Add the listening port; `OSError` naming the address if gRPC cannot bind it."""
    try:
        if credentials is None:
            port = server.add_insecure_port(listen)
        else:
            port = server.add_secure_port(listen, credentials)
    except RuntimeError as exc:
        raise OSError(f"cannot listen on {listen}: {exc}") from None
    if port == 0:
        raise OSError(f"cannot listen on {listen}")
    return port


def shutdown(server: AioServer, health: ServedHealth, grace: float) -> None:
    """Stop gracefully: NOT_SERVING, then finish open batches, then stop after ``grace`` seconds.

    Health turns NOT_SERVING first so load balancers stop sending agents here.
    Open streams end UNAVAILABLE after the batch they are applying (so the
    agent reconnects and resends only what was not committed); a stream still
    open after ``grace`` is cancelled, which the agent also sees as UNAVAILABLE.
    Returns once the server has stopped.
    """
    health.enter_graceful_shutdown()
    ingest = _INGEST.get(server)
    if ingest is not None:
        ingest.drain()  # a flag the streams read after each batch
    server.stop(grace).wait()

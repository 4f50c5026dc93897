"""The gRPC face of the server: the Ingest stream, health, and building and stopping the server.

The servicers decode nothing themselves and keep no detector state: frames go
through `gearwatch.server.frames` to a `FrameSink`, operator calls to an
`AdminHandler`. Each stream runs in its own thread of the server's pool, so one
asset's detector work never stalls another asset's stream; a stream holds its
thread for its whole life, which is why the pool keeps a few threads back from
the stream limit for health checks and admin calls.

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
import os
import threading
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent import futures
from dataclasses import dataclass, replace
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import HealthServicer

from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.ack_budget import check_batch_fits, fit_rejections
from gearwatch.server.admin_service import AdminHandler, AdminServicer, admin_rpc_handler
from gearwatch.server.auth import AuthInterceptor
from gearwatch.server.config import AdmissionConfig
from gearwatch.server.frames import (
    DEFAULT_MAX_CHANNELS,
    PROTOCOL_VERSION,
    FrameSink,
    HelloInfo,
    ProtocolError,
    Rejection,
    RejectReason,
    StreamValidator,
    ValidFrame,
    parse_hello,
)
from gearwatch.server.gaps import commit_gaps, plan_gaps
from gearwatch.server.grpc_errors import (
    FramesRefusedError,
    ShuttingDownError,
    TooManyStreamsError,
    abort_with,
)
from gearwatch.server.health import ServedHealth
from gearwatch.server.stream_admission import (
    AdmissionSignals,
    Lease,
    StreamAdmission,
    StreamRefusal,
)
from gearwatch.v1 import ingest_pb2

__all__ = [
    "DEFAULT_HELLO_TIMEOUT_SECONDS",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "KEEPALIVE_OPTIONS",
    "UNARY_RESERVE",
    "IngestServicer",
    "build_grpc_server",
    "server_options",
    "shutdown",
]

log = logging.getLogger(__name__)

DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest message accepted: 16 MiB holds 16 revolutions of 262,144 samples."""

DEFAULT_HELLO_TIMEOUT_SECONDS = 10.0
"""How long a new stream may take to send its Hello before it is ended DEADLINE_EXCEEDED.

A stream holds its slot from the moment it opens; without a deadline, streams
that never speak would lock agents out for good. An agent sends its Hello
as its first act, so 10 s is far beyond any real one.
"""

UNARY_RESERVE = 4
"""Pool threads kept back from streams so health checks and admin calls still answer."""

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


def _end_silent_stream(context: grpc.ServicerContext, peer: str, seconds: float) -> None:
    """End a stream that sent no Hello in time: DEADLINE_EXCEEDED with the reason, and a log.

    Runs on a timer while the handler's thread waits for the first message;
    only cancelling the call wakes it. gRPC's public ``cancel`` gives the
    client a bare CANCELLED, so the call is cancelled with a status where the
    running gRPC offers that (its ``_rpc_event``), publicly otherwise.
    """
    log.warning("stream from %s sent no Hello within %.1f s: ended", peer, seconds)
    detail = f"no Hello within {seconds:g} s of opening the stream"
    call = getattr(getattr(context, "_rpc_event", None), "call", None)
    try:
        if call is not None:
            call.cancel(grpc.StatusCode.DEADLINE_EXCEEDED.value[0], detail)
            return
    except Exception:  # a gRPC whose internals moved: the public way still ends it
        log.debug("cancel with status failed", exc_info=True)
    context.cancel()  # type: ignore[no-untyped-call]  # grpc's stubs leave it untyped


@dataclass
class _Stream:
    """One admitted stream: its Hello, its assets' positions, their lease, its caller."""

    hello: HelloInfo
    committed: dict[str, int | None]
    lease: Lease
    validator: StreamValidator
    identity: str | None = None

    def counted(self, rejection: Rejection) -> Rejection:
        """``rejection`` as the sink counts it: under an asset that exists and is the caller's.

        A frame for an asset outside the Hello counts under the stream's own
        (first) asset, never the claimed one: a token bound to ``mine`` must not
        raise ``gb1``'s counter. A frame of an asset that does not exist yet
        counts under ``_unknown``, so a Hello and bad frames create no series.
        """
        asset = rejection.asset
        if rejection.reason is RejectReason.ASSET_NOT_IN_HELLO:
            asset = self.hello.assets[0]
        if asset in self.lease.new:
            asset = "_unknown"
        if asset == rejection.asset:
            return rejection
        return replace(rejection, asset=asset, message=f"{rejection.asset}: {rejection.message}")


def _metadata_asset(context: grpc.ServicerContext) -> str | None:
    for key, value in context.invocation_metadata():
        if key == ASSET_METADATA_KEY:
            return value if isinstance(value, str) else value.decode("utf-8", "replace")
    return None


def _position(asset: str, committed: int | None) -> ingest_pb2.AssetPosition:
    return ingest_pb2.AssetPosition(
        asset=asset,
        has_committed=committed is not None,
        committed_sequence=committed or 0,
    )


class IngestServicer:
    """Serves ``gearwatch.v1.Ingest/Stream`` over a `FrameSink`.

    Parameters
    ----------
    sink : FrameSink
        Applies valid frames and counts rejections.
    max_streams : int
        Concurrent streams; one more is refused ``RESOURCE_EXHAUSTED`` at once
        instead of waiting for a pool thread that may never come.
    max_message_bytes : int
        The server's message limit, told to agents in the Welcome; no Ack
        exceeds it (`gearwatch.server.ack_budget`).
    hello_timeout : float
        Seconds a new stream may take to send its Hello before it is ended
        DEADLINE_EXCEEDED (it holds a slot meanwhile).
    max_concurrent_batches : int or None
        Batches validated at the same time (default: twice the number of
        cores, at least 4). Every stream holds a thread; with a thousand of them
        runnable at once the interpreter spends its time handing the GIL around
        (the server benchmark measured p99 latency 313 ms ungated, 73 ms gated
        at 1,000 assets). Waiting streams keep their place and their
        connection. The sink gates its detector work the same way
        (`gearwatch.server.ingest.Ingest`).
    admission : StreamAdmission or None
        The asset caps and the one-stream-per-asset rule; None admits under
        the default caps with no asset existing beforehand.
    identity_of : callable or None
        The authenticated identity of a call (`AuthInterceptor.identity_of`),
        for the per-identity asset cap; None: no identities.
    max_channels : int
        Vibration channels an asset may have (``asset_budget.max_channels``):
        each stream's validator rejects a frame of one more, frame by frame,
        counting the channels the sink already holds (`FrameSink.channels`).
    """

    def __init__(
        self,
        sink: FrameSink,
        *,
        max_streams: int,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_concurrent_batches: int | None = None,
        hello_timeout: float = DEFAULT_HELLO_TIMEOUT_SECONDS,
        admission: StreamAdmission | None = None,
        identity_of: Callable[[grpc.ServicerContext], str | None] | None = None,
        max_channels: int = DEFAULT_MAX_CHANNELS,
    ) -> None:
        if max_channels < 1:
            raise ValueError(f"max_channels must be at least 1, got {max_channels}")
        self._sink = sink
        self._max_channels = max_channels
        self._hello_timeout = hello_timeout
        workers = max_concurrent_batches or max(4, 2 * (os.cpu_count() or 1))
        self._working = threading.BoundedSemaphore(workers)
        self._max_message_bytes = min(max_message_bytes, 2**32 - 1)  # a uint32 on the wire
        self._slots = threading.BoundedSemaphore(max_streams)
        self._max_streams = max_streams
        self._draining = threading.Event()
        defaults = AdmissionConfig()
        self._admission = admission or StreamAdmission(
            max_assets=defaults.max_assets,
            max_assets_per_identity=defaults.max_assets_per_identity,
        )
        self._identity_of = identity_of or (lambda context: None)

    def drain(self) -> None:
        """Refuse new streams and end open ones after their current batch (UNAVAILABLE)."""
        self._draining.set()

    def stream(
        self, requests: Iterator[ingest_pb2.AgentMessage], context: grpc.ServicerContext
    ) -> Iterator[ingest_pb2.ServerMessage]:
        """The stream handler: Hello, Welcome, then one Ack per FrameBatch."""
        peer = context.peer()
        try:
            if self._draining.is_set():
                raise ShuttingDownError
            if not self._slots.acquire(blocking=False):
                self._admission.refused(StreamRefusal.TOO_MANY_STREAMS)
                raise TooManyStreamsError(f"server is at its limit of {self._max_streams} streams")
            try:
                self._sink.agent_connected(1)
                try:
                    yield from self._exchange(requests, context)
                finally:
                    self._sink.agent_connected(-1)
            finally:
                self._slots.release()
        except grpc.RpcError:
            log.info("stream from %s: client went away", peer)
        except Exception as exc:
            abort_with(context, exc, f"stream from {peer}")

    def _exchange(
        self, requests: Iterator[ingest_pb2.AgentMessage], context: grpc.ServicerContext
    ) -> Iterator[ingest_pb2.ServerMessage]:
        first = self._first_message(requests, context)
        if first is None:
            return
        try:
            hello = parse_hello(first, _metadata_asset(context))
        except ProtocolError:
            self._admission.refused(StreamRefusal.BAD_HELLO)
            raise
        identity = self._identity_of(context)
        lease = self._admission.admit(hello.assets, identity)
        context.add_callback(lease.release)  # a call cancelled mid-batch: freed after the batch
        try:
            stream = self._open(hello, lease, identity, context)
            yield self._welcome(stream)
            for message in requests:
                if message.WhichOneof("kind") != "batch":
                    raise ProtocolError(
                        "after the Hello, a stream carries only FrameBatch messages"
                    )
                yield self._batch(message.batch, stream)
                if self._draining.is_set():
                    raise ShuttingDownError
        finally:
            lease.release()

    def _open(
        self,
        hello: HelloInfo,
        lease: Lease,
        identity: str | None,
        context: grpc.ServicerContext,
    ) -> _Stream:
        """Open the admitted assets at the sink; those it refuses are counted and let go."""
        opened = self._sink.open_assets(hello.assets)
        committed = {asset: opened[asset] for asset in hello.assets if asset in opened}
        refused = [a for a in hello.assets if a not in committed]
        if refused:
            self._admission.refused(StreamRefusal.UNKNOWN_ASSET, len(refused))
            lease.drop(refused)
        log.info(
            "agent %r (%s%s) streams %s; refused %s",
            hello.agent_id,
            context.peer(),
            "" if identity is None else f", identity {identity!r}",
            sorted(committed),
            refused,
        )
        validator = StreamValidator(
            hello.assets,
            committed,
            self._sink.samples_per_rev,
            channels=self._sink.channels,
            max_channels=self._max_channels,
        )
        return _Stream(hello, committed, lease, validator, identity)

    def _welcome(self, stream: _Stream) -> ingest_pb2.ServerMessage:
        hello, committed = stream.hello, stream.committed
        return ingest_pb2.ServerMessage(
            welcome=ingest_pb2.Welcome(
                positions=[_position(a, c) for a, c in committed.items()],
                refused_assets=[a for a in hello.assets if a not in committed],
                protocol_version=PROTOCOL_VERSION,
                max_message_bytes=self._max_message_bytes,
            )
        )

    def _first_message(
        self, requests: Iterator[ingest_pb2.AgentMessage], context: grpc.ServicerContext
    ) -> ingest_pb2.AgentMessage | None:
        """The stream's first message, or None if it ended (or sent nothing in time)."""
        expired = threading.Event()

        def expire() -> None:
            expired.set()
            self._admission.refused(StreamRefusal.NO_HELLO)
            _end_silent_stream(context, context.peer(), self._hello_timeout)

        timer = threading.Timer(self._hello_timeout, expire)
        timer.daemon = True
        timer.start()
        try:
            return next(requests, None)
        finally:
            timer.cancel()

    def _batch(self, batch: ingest_pb2.FrameBatch, stream: _Stream) -> ingest_pb2.ServerMessage:
        """Check the whole batch, then apply it per asset, then answer; the Ack leaves last.

        Nothing is committed before the whole batch passed its checks (gaps,
        frames, the worst-case size of its Ack), so a refused batch leaves no
        trace. Validation runs under the batch gate; the sink gates its own
        detector work and waits for its commit outside any gate
        (`Ingest.apply`), so batches waiting for one group commit hold no slot.
        Frames the sink refuses whole (`FramesRefusedError`) are rejected in
        the Ack like the validator's, and never acknowledged.
        """
        with self._working:
            planned, groups, rejections = self._validate(batch, stream)
        touched: dict[str, None] = {}
        with stream.lease.working():
            for asset in commit_gaps(planned, stream.committed, self._sink):
                touched[asset] = None
                stream.lease.created(asset)
            for asset, frames in groups.items():
                rejections.extend(self._apply(asset, frames, stream))
        for frame in batch.frames:
            if frame.asset in stream.committed:
                touched[frame.asset] = None
        wire, left_out = fit_rejections(rejections, list(touched), self._max_message_bytes)
        if left_out:
            log.info(
                "stream of %s: %d of %d rejection messages left out of the Ack to fit %d bytes",
                stream.hello.assets[0],
                left_out,
                len(rejections),
                self._max_message_bytes,
            )
        return ingest_pb2.ServerMessage(
            ack=ingest_pb2.Ack(
                committed=[_position(a, stream.committed[a]) for a in touched],
                rejections=wire,
            )
        )

    def _apply(self, asset: str, frames: list[ValidFrame], stream: _Stream) -> list[Rejection]:
        """Apply one asset's frames; the rejections of frames the sink refused whole."""
        try:
            position = self._sink.apply(asset, frames)
        except FramesRefusedError as exc:
            log.info("asset %s: %d frames refused by the sink: %s", asset, len(frames), exc)
            for rejection in exc.rejections:
                self._sink.reject(stream.counted(rejection))
            return list(exc.rejections)
        if position >= 0:  # a sink that committed nothing may answer -1
            stream.committed[asset] = position
            stream.validator.advance(asset, position)
            stream.lease.created(asset)
        return []

    def _validate(
        self, batch: ingest_pb2.FrameBatch, stream: _Stream
    ) -> tuple[list[tuple[ingest_pb2.Gap, str]], dict[str, list[ValidFrame]], list[Rejection]]:
        """The batch's gaps (checked), its valid frames by asset, and its rejections.

        Raises `ProtocolError` for a malformed gap or a batch whose Ack could
        not fit the message limit, before anything is applied.
        """
        validator = stream.validator
        validator.begin_batch()
        frames = batch.frames
        check_batch_fits(frames, list(stream.committed), self._max_message_bytes)
        planned = plan_gaps(batch.gaps, dict(stream.committed), validator)
        groups: dict[str, list[ValidFrame]] = {}
        rejections: list[Rejection] = []
        for result in validator.check_batch(frames):
            if isinstance(result, Rejection):
                rejections.append(result)
                self._sink.reject(stream.counted(result))
            else:
                groups.setdefault(result.asset, []).append(result)
        return planned, groups, rejections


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
    """Channel arguments of the server: message size limits and `KEEPALIVE_OPTIONS`."""
    return [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        # gRPC shares ports by default (SO_REUSEPORT): a second server on the same
        # address would silently take half the agents. Fail to bind instead.
        ("grpc.so_reuseport", 0),
        *KEEPALIVE_OPTIONS,
    ]


_INGEST: weakref.WeakKeyDictionary[grpc.Server, IngestServicer] = weakref.WeakKeyDictionary()

_SERVICES: Sequence[str] = ("", "gearwatch.v1.Ingest", "gearwatch.v1.Admin")


def build_grpc_server(
    sink: FrameSink,
    admin: AdminHandler,
    listen: str,
    *,
    max_workers: int = 64,
    max_streams: int | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    extra_handlers: Iterable[grpc.GenericRpcHandler[Any, Any]] = (),
    credentials: grpc.ServerCredentials | None = None,
    interceptors: Sequence[grpc.ServerInterceptor[Any, Any]] = (),
    hello_timeout: float = DEFAULT_HELLO_TIMEOUT_SECONDS,
    admission: AdmissionConfig | None = None,
    signals: AdmissionSignals | None = None,
    max_channels: int = DEFAULT_MAX_CHANNELS,
) -> tuple[grpc.Server, HealthServicer, int]:
    """Build the gRPC server with Ingest, Admin and health, bound to ``listen`` but not started.

    Parameters
    ----------
    sink : FrameSink
        Where the Ingest stream's frames go.
    admin : AdminHandler
        What the Admin service calls.
    listen : str
        ``HOST:PORT``; port 0 picks a free port (returned).
    max_workers : int
        Threads in the pool; each open stream holds one.
    max_streams : int or None
        Concurrent streams; default ``max_workers - UNARY_RESERVE``.
    max_message_bytes : int
        Largest message in either direction.
    extra_handlers : iterable of grpc.GenericRpcHandler
        More services on the same port (reflection, a future auth service).
    credentials : grpc.ServerCredentials or None
        TLS (``gearwatch.server.tls``); None listens in plaintext.
    interceptors : sequence of grpc.ServerInterceptor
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

    Returns
    -------
    server : grpc.Server
        Call ``server.start()``; stop it with `shutdown`.
    health : grpc_health.v1.health.HealthServicer
        A `gearwatch.server.health.ServedHealth`: SERVING for ``""``,
        ``gearwatch.v1.Ingest`` and ``gearwatch.v1.Admin``, and no other name.
    port : int
        The bound port.
    """
    if max_workers <= UNARY_RESERVE:
        raise ValueError(f"max_workers must be above {UNARY_RESERVE}, got {max_workers}")
    streams = max_workers - UNARY_RESERVE if max_streams is None else max_streams
    if not 0 < streams <= max_workers - UNARY_RESERVE:
        raise ValueError(
            f"max_streams must be in 1..{max_workers - UNARY_RESERVE} "
            f"(max_workers - {UNARY_RESERVE}), got {streams}"
        )
    caps = admission or AdmissionConfig()
    admitting = StreamAdmission(
        max_assets=caps.max_assets,
        max_assets_per_identity=caps.max_assets_per_identity,
        existing=[row.asset for row in admin.status()],
        signals=signals,
    )
    auth = [i for i in interceptors if isinstance(i, AuthInterceptor)]
    for interceptor in auth:
        interceptor.report_refusals(admitting.refused)
    ingest = IngestServicer(
        sink,
        max_streams=streams,
        max_message_bytes=max_message_bytes,
        hello_timeout=hello_timeout,
        admission=admitting,
        identity_of=auth[0].identity_of if auth else None,
        max_channels=max_channels,
    )
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="gearwatch-grpc"),
        handlers=[*_handlers(ingest, AdminServicer(admin)), *extra_handlers],
        options=server_options(max_message_bytes),
        interceptors=list(interceptors),
    )
    checker = ServedHealth(_SERVICES)
    health_pb2_grpc.add_HealthServicer_to_server(checker, server)
    for service in _SERVICES:
        checker.set(service, health_pb2.HealthCheckResponse.SERVING)
    try:
        if credentials is None:
            port = server.add_insecure_port(listen)
        else:
            port = server.add_secure_port(listen, credentials)
    except RuntimeError as exc:
        raise OSError(f"cannot listen on {listen}: {exc}") from None
    if port == 0:
        raise OSError(f"cannot listen on {listen}")
    _INGEST[server] = ingest
    return server, checker, port


def shutdown(server: grpc.Server, health: HealthServicer, grace: float) -> None:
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
        ingest.drain()
    server.stop(grace).wait()

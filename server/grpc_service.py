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
from collections.abc import Iterable, Iterator, Sequence
from concurrent import futures
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import HealthServicer

from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.admin_service import AdminHandler, AdminServicer, admin_rpc_handler
from gearwatch.server.frames import (
    PROTOCOL_VERSION,
    FrameSink,
    ProtocolError,
    Rejection,
    StreamValidator,
    ValidFrame,
    parse_hello,
)
from gearwatch.server.gaps import apply_gaps
from gearwatch.server.grpc_errors import ShuttingDownError, TooManyStreamsError, abort_with
from gearwatch.server.health import ServedHealth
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
    # The server pings an idle agent every 60 s and drops it after 20 s of silence.
    ("grpc.keepalive_time_ms", 60_000),
    ("grpc.keepalive_timeout_ms", 20_000),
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
        The server's message limit, told to agents in the Welcome.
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
    """

    def __init__(
        self,
        sink: FrameSink,
        *,
        max_streams: int,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_concurrent_batches: int | None = None,
        hello_timeout: float = DEFAULT_HELLO_TIMEOUT_SECONDS,
    ) -> None:
        self._sink = sink
        self._hello_timeout = hello_timeout
        workers = max_concurrent_batches or max(4, 2 * (os.cpu_count() or 1))
        self._working = threading.BoundedSemaphore(workers)
        self._max_message_bytes = min(max_message_bytes, 2**32 - 1)  # a uint32 on the wire
        self._slots = threading.BoundedSemaphore(max_streams)
        self._max_streams = max_streams
        self._draining = threading.Event()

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
        hello = parse_hello(first, _metadata_asset(context))
        opened = self._sink.open_assets(hello.assets)
        committed = {asset: opened[asset] for asset in hello.assets if asset in opened}
        log.info(
            "agent %r (%s) streams %s; refused %s",
            hello.agent_id,
            context.peer(),
            sorted(committed),
            sorted(set(hello.assets) - set(committed)),
        )
        yield ingest_pb2.ServerMessage(
            welcome=ingest_pb2.Welcome(
                positions=[_position(a, c) for a, c in committed.items()],
                refused_assets=[a for a in hello.assets if a not in committed],
                protocol_version=PROTOCOL_VERSION,
                max_message_bytes=self._max_message_bytes,
            )
        )
        validator = StreamValidator(hello.assets, committed, self._sink.samples_per_rev)
        for message in requests:
            if message.WhichOneof("kind") != "batch":
                raise ProtocolError("after the Hello, a stream carries only FrameBatch messages")
            yield self._batch(message.batch, validator, committed)
            if self._draining.is_set():
                raise ShuttingDownError

    def _first_message(
        self, requests: Iterator[ingest_pb2.AgentMessage], context: grpc.ServicerContext
    ) -> ingest_pb2.AgentMessage | None:
        """The stream's first message, or None if it ended (or sent nothing in time)."""
        timer = threading.Timer(
            self._hello_timeout, _end_silent_stream, (context, context.peer(), self._hello_timeout)
        )
        timer.daemon = True
        timer.start()
        try:
            return next(requests, None)
        finally:
            timer.cancel()

    def _batch(
        self,
        batch: ingest_pb2.FrameBatch,
        validator: StreamValidator,
        committed: dict[str, int | None],
    ) -> ingest_pb2.ServerMessage:
        """Validate, apply per asset, and answer; the Ack leaves only after every apply.

        Validation runs under the batch gate; the sink gates its own detector
        work and waits for its commit outside any gate (`Ingest.apply`), so
        batches waiting for one group commit do not hold slots.
        """
        with self._working:
            groups, rejections, touched = self._validate(batch, validator, committed)
        for asset, frames in groups.items():
            position = self._sink.apply(asset, frames)
            if position >= 0:  # a sink that committed nothing may answer -1
                committed[asset] = position
                validator.advance(asset, position)
        return ingest_pb2.ServerMessage(
            ack=ingest_pb2.Ack(
                committed=[_position(a, committed[a]) for a in touched],
                rejections=[r.to_proto() for r in rejections],
            )
        )

    def _validate(
        self,
        batch: ingest_pb2.FrameBatch,
        validator: StreamValidator,
        committed: dict[str, int | None],
    ) -> tuple[dict[str, list[ValidFrame]], list[Rejection], dict[str, None]]:
        """The batch's valid frames by asset, its rejections, and the assets its Ack reports."""
        validator.begin_batch()
        groups: dict[str, list[ValidFrame]] = {}
        rejections: list[Rejection] = []
        # Gaps lie below the batch's frames: they are committed first (gearwatch.server.gaps).
        touched = dict.fromkeys(apply_gaps(batch.gaps, committed, self._sink, validator))
        frames = batch.frames
        for frame, result in zip(frames, validator.check_batch(frames), strict=True):
            if isinstance(result, Rejection):
                rejections.append(result)
                self._sink.reject(result)
            else:
                groups.setdefault(result.asset, []).append(result)
            if frame.asset in committed:
                touched[frame.asset] = None
        return groups, rejections, touched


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
    ingest = IngestServicer(
        sink,
        max_streams=streams,
        max_message_bytes=max_message_bytes,
        hello_timeout=hello_timeout,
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

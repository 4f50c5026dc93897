"""The Ingest stream on ``grpc.aio``: one coroutine per stream, batches applied on a bounded pool.

An open stream is a coroutine waiting on the event loop, not a thread: a
thousand idle agents cost their buffers and nothing else. What a batch does
(validation, detector work, the group commit before its Ack) is blocking
code behind the sync `FrameSink`, so each batch's whole check-and-apply runs
on one bounded thread pool (`batch_threads`) and the Ack is written once it
returns: commit-before-ack is exactly as before. Anything else that touches
the sink or the admission's signals (opening the assets, releasing them)
runs there too (they may read the store), so the loop never waits on disk;
only counters and the admission's in-memory bookkeeping, each under a short
lock, run on the loop itself.

The gRPC server around it is `gearwatch.server.grpc_service`.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from functools import partial
from typing import Any, TypeVar

import grpc

from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.ack_budget import check_batch_fits, fit_rejections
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
    NoHelloError,
    ShuttingDownError,
    TooManyStreamsError,
    abort_with_async,
)
from gearwatch.server.stream_admission import Lease, StreamAdmission, StreamRefusal
from gearwatch.v1 import ingest_pb2

__all__ = [
    "BATCH_THREADS_PER_CORE",
    "DEFAULT_HELLO_TIMEOUT_SECONDS",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "IngestServicer",
    "batch_threads",
]

# The stream's log lines keep the logger name operators filter on.
log = logging.getLogger("gearwatch.server.grpc_service")

T = TypeVar("T")

_Context = grpc.aio.ServicerContext[ingest_pb2.AgentMessage, ingest_pb2.ServerMessage]

DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""Largest message accepted: 16 MiB holds 16 revolutions of 262,144 samples."""

DEFAULT_HELLO_TIMEOUT_SECONDS = 10.0
"""How long a new stream may take to send its Hello before it is ended DEADLINE_EXCEEDED.

A stream holds its slot from the moment it opens; without a deadline, streams
that never speak would lock agents out for good. An agent sends its Hello
as its first act, so 10 s is far beyond any real one.
"""

BATCH_THREADS_PER_CORE = 8
"""Batch threads per core (`batch_threads`).

A batch thread mostly waits: for a detector worker (one per core,
`gearwatch.server.detector_runner`) and then for the group commit
(`gearwatch.server.group_commit`), which writes in one fsync every batch
that finished during the previous one. A core computes a few batches of the
default pipeline in one fsync (≈ 1 ms of detector work a batch against a
2–8 ms fsync), so eight waiting batches per core let a whole group queue
while the detectors stay busy; more threads would only add GIL hand-offs.
"""


def batch_threads(cores: int | None = None) -> int:
    """Threads of the batch pool: `BATCH_THREADS_PER_CORE` per core, at least 16.

    Sixteen keep a one- or two-core host able to group commits and to ride
    out a few hung detectors (each holds a thread until its deadline).
    """
    return max(16, BATCH_THREADS_PER_CORE * (cores or os.cpu_count() or 1))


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


def _metadata_asset(context: _Context) -> str | None:
    for key, value in context.invocation_metadata() or ():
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
    """Serves ``gearwatch.v1.Ingest/Stream`` over a `FrameSink`, as a ``grpc.aio`` handler.

    Parameters
    ----------
    sink : FrameSink
        Applies valid frames and counts rejections.
    pool : concurrent.futures.Executor
        Where each batch's validation and apply run (and every other sink
        call), off the event loop; bounded (`batch_threads`).
    max_streams : int
        Concurrent streams (``grpc.max_streams``); one more is refused
        ``RESOURCE_EXHAUSTED`` at once, counted ``too_many_streams``.
    max_message_bytes : int
        The server's message limit, told to agents in the Welcome; no Ack
        exceeds it (`gearwatch.server.ack_budget`).
    hello_timeout : float
        Seconds a new stream may take to send its Hello before it is ended
        DEADLINE_EXCEEDED (it holds a slot meanwhile).
    max_concurrent_batches : int or None
        Batches validated at the same time (default: twice the number of
        cores, at least 4): validation is pure Python, and more of it at once
        only trades the GIL. The sink gates its detector work itself.
    admission : StreamAdmission or None
        The asset caps and the one-stream-per-asset rule; None admits under
        the default caps with no asset existing beforehand.
    identity_of : callable or None
        The authenticated identity of a call (`AuthInterceptor.identity_of`),
        for the per-identity asset cap; None: no identities.
    max_channels : int
        Vibration channels an asset may have (``asset_budget.max_channels``).
    """

    def __init__(
        self,
        sink: FrameSink,
        pool: Executor,
        *,
        max_streams: int,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_concurrent_batches: int | None = None,
        hello_timeout: float = DEFAULT_HELLO_TIMEOUT_SECONDS,
        admission: StreamAdmission | None = None,
        identity_of: Callable[[Any], str | None] | None = None,
        max_channels: int = DEFAULT_MAX_CHANNELS,
    ) -> None:
        if max_channels < 1:
            raise ValueError(f"max_channels must be at least 1, got {max_channels}")
        if max_streams < 1:
            raise ValueError(f"max_streams must be at least 1, got {max_streams}")
        self._sink = sink
        self._pool = pool
        self._max_channels = max_channels
        self._hello_timeout = hello_timeout
        workers = max_concurrent_batches or max(4, 2 * (os.cpu_count() or 1))
        self._working = threading.BoundedSemaphore(workers)
        self._max_message_bytes = min(max_message_bytes, 2**32 - 1)  # a uint32 on the wire
        self._max_streams = max_streams
        self._open = 0  # touched on the event loop only
        self._draining = False
        defaults = AdmissionConfig()
        self._admission = admission or StreamAdmission(
            max_assets=defaults.max_assets,
            max_assets_per_identity=defaults.max_assets_per_identity,
        )
        self._identity_of = identity_of or (lambda context: None)

    @property
    def open_streams(self) -> int:
        """Streams open now (admitted to a slot, Hello or not)."""
        return self._open

    def drain(self) -> None:
        """Refuse new streams and end open ones after their current batch (UNAVAILABLE)."""
        self._draining = True

    async def stream(
        self, requests: AsyncIterator[ingest_pb2.AgentMessage], context: _Context
    ) -> None:
        """The stream handler: Hello, Welcome, then one Ack per FrameBatch."""
        peer = context.peer()
        try:
            if self._draining:
                raise ShuttingDownError
            if self._open >= self._max_streams:
                self._admission.refused(StreamRefusal.TOO_MANY_STREAMS)
                raise TooManyStreamsError(f"server is at its limit of {self._max_streams} streams")
            self._open += 1
            self._sink.agent_connected(1)  # a gauge under a short lock: fine on the loop
            try:
                await self._exchange(requests, context)
            finally:
                self._sink.agent_connected(-1)
                self._open -= 1
        except grpc.RpcError:
            log.info("stream from %s: client went away", peer)
        except asyncio.CancelledError:
            log.info("stream from %s: cancelled", peer)
            raise
        except Exception as exc:
            await abort_with_async(context, exc, f"stream from {peer}")

    async def _off_loop(self, call: Callable[..., T], *args: Any) -> T:
        """``call(*args)`` on the batch pool; the stream's coroutine waits, the loop does not."""
        return await asyncio.get_running_loop().run_in_executor(self._pool, partial(call, *args))

    def _later(self, call: Callable[..., object], *args: Any) -> None:
        """``call(*args)`` on the batch pool without waiting (a stream's end, even cancelled).

        Queued behind the stream's last batch if that is still running; the
        lease frees the assets only once that batch is over anyway.
        """
        try:
            self._pool.submit(call, *args)
        except RuntimeError:  # the pool is shut down (server stopped): do it here
            call(*args)

    async def _exchange(
        self, requests: AsyncIterator[ingest_pb2.AgentMessage], context: _Context
    ) -> None:
        first = await self._first_message(requests, context)
        if first is None:
            return
        try:
            hello = parse_hello(first, _metadata_asset(context))
        except ProtocolError:
            self._admission.refused(StreamRefusal.BAD_HELLO)
            raise
        identity = self._identity_of(context)
        lease = self._admission.admit(hello.assets, identity)
        opening = self._pool.submit(self._open_stream, hello, lease, identity, context.peer())
        try:
            stream = await asyncio.wrap_future(opening)
            await context.write(self._welcome(stream))
            async for message in requests:
                if message.WhichOneof("kind") != "batch":
                    raise ProtocolError(
                        "after the Hello, a stream carries only FrameBatch messages"
                    )
                # A cancelled call stops waiting here; the batch runs to its end
                # in its thread, and the lease frees the assets only after it.
                await context.write(await self._off_loop(self._batch, message.batch, stream))
                if self._draining:
                    raise ShuttingDownError
        finally:
            if opening.done():
                self._later(lease.release)
            else:  # cancelled while the sink opens the assets: release once it has
                opening.add_done_callback(lambda opened: lease.release())

    async def _first_message(
        self, requests: AsyncIterator[ingest_pb2.AgentMessage], context: _Context
    ) -> ingest_pb2.AgentMessage | None:
        """The stream's first message, or None if it ended; `NoHelloError` if none came in time."""
        try:
            async with asyncio.timeout(self._hello_timeout):
                return await anext(aiter(requests), None)
        except TimeoutError:
            self._admission.refused(StreamRefusal.NO_HELLO)
            log.warning(
                "stream from %s sent no Hello within %.1f s: ended",
                context.peer(),
                self._hello_timeout,
            )
            raise NoHelloError(
                f"no Hello within {self._hello_timeout:g} s of opening the stream"
            ) from None

    def _open_stream(
        self, hello: HelloInfo, lease: Lease, identity: str | None, peer: str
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
            peer,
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

    def _batch(self, batch: ingest_pb2.FrameBatch, stream: _Stream) -> ingest_pb2.ServerMessage:
        """Check the whole batch, then apply it per asset, then answer (on a batch thread).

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

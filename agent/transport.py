"""The agent's streaming client: batches revolutions to the server and keeps them until acked.

The client opens one ``gearwatch.v1.Ingest/Stream`` (with call metadata
``gearwatch-asset`` so a proxy can route it), sends the Hello, and learns from
the Welcome the last sequence number the server has committed for the asset.
Numbering resumes right after it (0 on a fresh server). Revolutions travel in
batches of up to ``batch_revolutions``; a partial batch leaves once its oldest
revolution has waited ``max_latency_seconds``.

Every revolution stays in a buffer until an Ack says it is committed (or
rejected): in memory (when full the source is paused, not dropped from:
backpressure, logged), or in a `gearwatch.agent.disk_buffer.DiskBuffer` that
survives a crash (when full its oldest revolutions go, reported to the server
as a gap). After a reconnect the Welcome says what the server committed
meanwhile; the rest is sent again under the same sequence numbers, so the
server applies each revolution once (`gearwatch.agent.send_buffer`).

What it logs (`gearwatch.agent.activity`): a line on connect (the target,
the assets, the server's committed position and what is to be resent), one
on reconnect after an outage (its downtime and the revolutions resent), one
per gap (range and reason), a warning when an outage starts, a summary every
``summary_interval_seconds`` and rejected frames at most once per reason per
interval, with their count.

Behind a load balancer (`gearwatch.agent.transport_liveness`): an empty batch
is sent as a heartbeat after ``heartbeat_seconds`` of quiet, so a proxy never
cuts an idle stream, and a stream whose oldest batch or heartbeat waits for
its Ack beyond ``ack_timeout_seconds`` is given up and reopened.

Reconnects wait with jittered exponential backoff (0.2 s doubling to 10 s) and
happen for UNAVAILABLE, DEADLINE_EXCEEDED, RESOURCE_EXHAUSTED, a CANCELLED the
agent did not cause, and an INTERNAL or UNKNOWN showing a stream reset on the
way (`gearwatch.agent.transport_retry`); any other status is fatal, as is an
outage longer than ``connect_timeout_seconds``. An outage is logged once when
it starts (later attempts at DEBUG) and once when a stream works again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, cast

import grpc
import numpy as np

from gearwatch.agent.activity import (
    DEFAULT_SUMMARY_INTERVAL,
    ActivityCounts,
    ActivityReporter,
    RejectionLog,
)
from gearwatch.agent.credentials import ChannelSecurity, open_channel
from gearwatch.agent.record_stores import MemoryStore, RecordStore, encode_revolution
from gearwatch.agent.send_buffer import SendBuffer
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport_liveness import (
    ACK_TIMEOUT_SECONDS,
    HEARTBEAT_SECONDS,
    Handoff,
    StreamLiveness,
    outgoing,
)
from gearwatch.agent.transport_result import (
    ServerUnreachableError,
    TransportError,
    TransportResult,
)
from gearwatch.agent.transport_retry import RETRYABLE, Backoff, classify
from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.v1 import ingest_pb2

__all__ = [
    "ASSET_METADATA_KEY",
    "KEEPALIVE_OPTIONS",
    "RETRYABLE",
    "Backoff",
    "ServerUnreachableError",
    "StreamClient",
    "TransportError",
    "TransportResult",
]

log = logging.getLogger(__name__)

KEEPALIVE_OPTIONS: tuple[tuple[str, int], ...] = (
    # Ping every 20 s even while idle (a slow source, a NAT that forgets quiet flows);
    # the server accepts pings 10 s apart (gearwatch.server.grpc_service.KEEPALIVE_OPTIONS).
    ("grpc.keepalive_time_ms", 20_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.http2.max_pings_without_data", 0),
    ("grpc.keepalive_permit_without_calls", 0),
)
"""Keepalive settings; they must agree with the server's (a test checks it)."""

_STREAM_PATH = "/{}/{}".format(ingest_pb2.DESCRIPTOR.services_by_name["Ingest"].full_name, "Stream")


if TYPE_CHECKING:  # grpc's classes are generic only in the grpc-stubs
    _Stream = grpc.StreamStreamMultiCallable[ingest_pb2.AgentMessage, ingest_pb2.ServerMessage]


class _HandshakeTimeoutError(Exception):
    """The server accepted the connection but sent no Welcome in time."""


class _AckTimeoutError(Exception):
    """A batch or heartbeat waited for its Ack beyond the bound: the agent gave the stream up."""


class StreamClient:
    """Streams one asset's revolutions to a gearwatch server until the source ends.

    Parameters
    ----------
    target : str
        ``HOST:PORT`` (or any gRPC target).
    asset : str
        The asset id.
    agent_id : str
        Names this agent in the server's log.
    batch_revolutions : int
        Revolutions per message at most.
    max_latency_seconds : float
        How long a revolution may wait for its batch to fill.
    max_buffer_revolutions : int
        Unacknowledged revolutions kept in memory; when full the source waits.
        Ignored when ``store`` is given.
    connect_timeout_seconds : float or None
        Longest outage (or first connection) before giving up; ``None``: never.
    handshake_timeout_seconds : float
        How long a connected server may take to send the Welcome.
    max_message_bytes : int
        Batches are cut below this (the server's default limit is 4 MiB).
    backoff : Backoff
        Delays between reconnect attempts.
    security : ChannelSecurity or None
        TLS and token (``gearwatch.agent.credentials``); None streams in plaintext.
    store : RecordStore or None
        Where unacknowledged revolutions are kept: a
        `gearwatch.agent.disk_buffer.DiskBuffer` survives a crash (the caller
        opens and closes it); None keeps ``max_buffer_revolutions`` in memory.
    summary_interval_seconds : float
        Seconds between two summary lines in the log, and between two lines
        of rejected frames of one reason (`gearwatch.agent.activity`).
    heartbeat_seconds : float or None
        Quiet time after which an empty batch is sent (well below a proxy's
        idle timeout); None: no heartbeat.
    ack_timeout_seconds : float or None
        Longest wait for a batch's or heartbeat's Ack before the stream is
        given up and reopened; None: no bound.
    """

    def __init__(
        self,
        target: str,
        asset: str,
        *,
        agent_id: str = "",
        batch_revolutions: int = 16,
        max_latency_seconds: float = 0.5,
        max_buffer_revolutions: int = 4096,
        connect_timeout_seconds: float | None = 30.0,
        handshake_timeout_seconds: float = 10.0,
        max_message_bytes: int = 4 * 1024 * 1024,
        backoff: Backoff | None = None,
        security: ChannelSecurity | None = None,
        store: RecordStore | None = None,
        summary_interval_seconds: float = DEFAULT_SUMMARY_INTERVAL,
        heartbeat_seconds: float | None = HEARTBEAT_SECONDS,
        ack_timeout_seconds: float | None = ACK_TIMEOUT_SECONDS,
    ) -> None:
        if batch_revolutions < 1 or max_buffer_revolutions < batch_revolutions:
            raise ValueError("need 1 <= batch_revolutions <= max_buffer_revolutions")
        for name, value in (("heartbeat", heartbeat_seconds), ("ack_timeout", ack_timeout_seconds)):
            if value is not None and not value > 0:
                raise ValueError(f"{name}_seconds must be positive or None, got {value!r}")
        self.target = target
        self.asset = asset
        self.agent_id = agent_id
        self._batch = batch_revolutions
        self._latency = max_latency_seconds
        memory = MemoryStore(max_buffer_revolutions) if store is None else store
        self._rejections = RejectionLog(asset, summary_interval_seconds)
        self._buffer = SendBuffer(asset, memory, batch_revolutions, self._rejections)
        self._summary_interval = summary_interval_seconds
        self._connect_timeout = connect_timeout_seconds
        self._handshake_timeout = handshake_timeout_seconds
        self._max_bytes = max_message_bytes
        self._limit = max_message_bytes  # lowered to the server's limit by the Welcome
        self._oversized: int | None = None  # bytes of a lone revolution over the limit
        self._backoff = backoff or Backoff()
        self._heartbeat = heartbeat_seconds
        self._ack_timeout = ack_timeout_seconds
        self._failed_attempts = 0
        self._heartbeats = 0
        self._episode_failures = 0  # failed attempts of the outage under way
        self._security = security
        self._stopping = threading.Event()
        self._aborting = threading.Event()
        self._source_error: BaseException | None = None
        self._reconnects = 0
        self._welcomes = 0
        self._down_since: float | None = None  # when the last working stream ended
        self._cancel: Callable[[], object] | None = None

    def stop(self) -> None:
        """Stop reading the source; `run` returns once the buffer is acknowledged."""
        self._stopping.set()
        self._buffer.finish_source()

    def abort(self) -> None:
        """Stop now: cancel the stream; `run` returns with what is unacknowledged."""
        self.stop()
        self._aborting.set()
        cancel = self._cancel
        if cancel is not None:
            cancel()

    def result(self) -> TransportResult:
        """The counts so far."""
        counts = self._buffer.result()
        return TransportResult(
            sent=counts.sent,
            resent=counts.resent,
            acknowledged=counts.acknowledged,
            rejected=counts.rejected,
            examples=counts.examples,
            reconnects=self._reconnects,
            unacknowledged=counts.unacknowledged,
            next_sequence=counts.next_sequence,
            dropped=counts.dropped,
            damaged=counts.damaged,
            overruns=counts.overruns,
            failed_attempts=self._failed_attempts,
            heartbeats=self._heartbeats,
        )

    def run(self, blocks: Iterable[RevolutionBlock]) -> TransportResult:
        """Stream ``blocks`` and return once every revolution is acknowledged or rejected.

        Raises
        ------
        TransportError
            On a fatal status, a refused asset, or an exception from the source.
        ServerUnreachableError
            When no stream works for ``connect_timeout_seconds``.
        """
        producer = threading.Thread(
            target=self._produce, args=(blocks,), name=f"source-{self.asset}", daemon=True
        )
        reporter = ActivityReporter(
            self.asset, self._activity, self._rejections, self._summary_interval
        )
        producer.start()
        reporter.start()
        try:
            self._connect_loop()
        finally:
            self._stopping.set()
            self._buffer.seal()  # no append under way: the caller may close the store
            reporter.stop()
        if self._source_error is not None:
            raise TransportError(f"source failed: {self._source_error}") from self._source_error
        return self.result()

    def _activity(self) -> ActivityCounts:
        counts = self._buffer.result()
        return ActivityCounts(
            sent=counts.sent,
            resent=counts.resent,
            acknowledged=counts.acknowledged,
            buffered=counts.unacknowledged,
            rejected=counts.rejected,
            overruns=counts.overruns,
            dropped=counts.dropped,
            reconnects=self._reconnects,
            failed_attempts=self._failed_attempts,
        )

    def _produce(self, blocks: Iterable[RevolutionBlock]) -> None:
        try:
            for block in blocks:
                if not self._put_block(block):
                    return
                if self._stopping.is_set():
                    return
        except Exception as exc:
            log.exception("asset %s: source failed", self.asset)
            self._source_error = exc
        finally:
            self._buffer.finish_source()

    def _put_block(self, block: RevolutionBlock) -> bool:
        """Buffer a block, one record per channel per revolution; False if stopped meanwhile.

        A revolution's channels take consecutive numbers (``channel`` first,
        `RevolutionBlock.channel_rows`); revolutions lost in acquisition are lost
        on every channel, so they take as many numbers.
        """
        channels = [
            (name, np.ascontiguousarray(rows, dtype="<f4")) for name, rows in block.channel_rows()
        ]
        if block.lost_before and not self._buffer.put_lost(
            block.lost_before * len(channels), self._stopping
        ):
            return False
        stamps = np.rint(np.asarray(block.timestamps) * 1e9).astype(np.int64)
        states = zip(block.speeds(), block.loads(), strict=True)
        for i, (stamp, (speed, load)) in enumerate(zip(stamps, states, strict=True)):
            for name, raw in channels:
                record = encode_revolution(
                    raw[i].tobytes(), raw.shape[1], int(stamp), speed, load=load, channel=name
                )
                if not self._buffer.put(record, self._stopping):
                    return False
        return True

    def _done(self) -> bool:
        return self._buffer.finished or self._source_error is not None or self._aborting.is_set()

    def _connect_loop(self) -> None:
        attempt = 0
        outage_start = time.monotonic()
        while not self._done():
            welcomes = self._welcomes
            reason = self._attempt()
            if reason is None or self._done():
                return
            if self._welcomes != welcomes:  # the stream worked: a new outage starts now
                attempt, outage_start = 0, time.monotonic()
                self._down_since = outage_start
                self._episode_failures = 0
            else:
                self._failed_attempts += 1
                self._episode_failures += 1
            delay = self._backoff.delay(attempt)
            attempt += 1
            down = time.monotonic() - outage_start
            if self._connect_timeout is not None and down + delay > self._connect_timeout:
                raise ServerUnreachableError(
                    f"cannot stream to {self.target} for {self._connect_timeout:g} s: {reason}",
                    grpc.StatusCode.UNAVAILABLE,
                )
            # Once per outage at WARNING, with its reason; the attempts after it at DEBUG.
            level = logging.WARNING if attempt == 1 else logging.DEBUG
            log.log(level, "asset %s: %s; reconnecting in %.2f s", self.asset, reason, delay)
            self._aborting.wait(delay)

    def _attempt(self) -> str | None:
        """One stream; why it ended, to be retried (None: the agent is stopping).

        Raises
        ------
        TransportError
            When the end is final (`gearwatch.agent.transport_retry`).
        """
        try:
            self._stream_once()
        except grpc.RpcError as err:
            if self._aborting.is_set():
                return None
            code = err.code()
            # The agent's own cancels raised their own errors above (abort, no Welcome,
            # no Ack); a CANCELLED here came from the other end, or a proxy.
            end = classify(code, err.details(), cancelled_by_agent=False)
            if not end.retry:
                raise TransportError(f"{self.target}: {end.reason}", code) from None
            if code is grpc.StatusCode.RESOURCE_EXHAUSTED and self._oversized is not None:
                raise TransportError(
                    f"{self.target}: one revolution is {self._oversized} bytes, over the "
                    f"server's message limit of {self._limit} bytes: raise the server's "
                    "grpc.max_message_bytes or lower samples_per_rev",
                    code,
                ) from None
            return end.reason
        except _HandshakeTimeoutError:
            return f"no Welcome within {self._handshake_timeout:g} s"
        except _AckTimeoutError as exc:
            return str(exc)
        return "the server ended the stream"

    def _stream_once(self) -> None:
        """One stream, from the Hello until it ends."""
        generation = self._buffer.open()
        welcomed = threading.Event()
        timed_out = threading.Event()
        liveness = StreamLiveness(self._ack_timeout)
        handoff = Handoff()
        requests = outgoing(
            self._hello(), handoff, liveness, heartbeat=self._heartbeat, welcomed=welcomed
        )
        with open_channel(self.target, self._security, self._channel_options()) as channel:
            stream: _Stream = channel.stream_stream(
                _STREAM_PATH,
                request_serializer=ingest_pb2.AgentMessage.SerializeToString,
                response_deserializer=ingest_pb2.ServerMessage.FromString,
            )
            call = stream(requests, metadata=((ASSET_METADATA_KEY, self.asset),))
            cancel = cast(Callable[[], object], call.cancel)

            def expire() -> None:
                if not welcomed.is_set():
                    timed_out.set()
                    cancel()

            timer = threading.Timer(self._handshake_timeout, expire)
            timer.daemon = True
            timer.start()
            self._cancel = cancel
            handoff.pump(lambda: self._next_batch(generation))
            liveness.watch(cancel)
            try:
                for message in call:
                    if message.WhichOneof("kind") == "welcome":
                        self._on_welcome(message.welcome)
                        welcomed.set()
                    elif message.WhichOneof("kind") == "ack" and not liveness.acked():
                        self._buffer.ack(message.ack)
            except grpc.RpcError:
                if handoff.error is not None:
                    raise TransportError(
                        f"reading the buffer failed: {handoff.error}"
                    ) from handoff.error
                if timed_out.is_set():
                    raise _HandshakeTimeoutError from None
                if liveness.expired:
                    raise _AckTimeoutError(self._ack_overdue(liveness)) from None
                raise
            finally:
                self._cancel = None
                timer.cancel()
                liveness.stop()
                handoff.close()
                self._heartbeats += liveness.heartbeats
                self._buffer.close(generation)

    def _ack_overdue(self, liveness: StreamLiveness) -> str:
        what = f"{liveness.heartbeats} heartbeats" if liveness.heartbeats else "no heartbeat"
        return (
            f"no Ack within the bound of {self._ack_timeout:g} s (ack_timeout_seconds; "
            f"{what} sent on the stream): the agent gave the stream up"
        )

    def _channel_options(self) -> list[tuple[str, int]]:
        return [
            ("grpc.max_send_message_length", self._max_bytes),
            ("grpc.max_receive_message_length", self._max_bytes),
            *KEEPALIVE_OPTIONS,
        ]

    def _on_welcome(self, welcome: ingest_pb2.Welcome) -> None:
        if self.asset in welcome.refused_assets:
            raise TransportError(
                f"{self.target} refuses asset {self.asset!r} (not configured on the server)",
                grpc.StatusCode.NOT_FOUND,
            )
        position = next((p for p in welcome.positions if p.asset == self.asset), None)
        resend = self._buffer.welcome(position)
        self._limit = min(self._max_bytes, welcome.max_message_bytes or self._max_bytes)
        self._welcomes += 1
        committed = position.committed_sequence if position and position.has_committed else None
        if self._down_since is None:
            log.info(
                "asset %s: connected to %s, committed %s (the server's position; stream for "
                "assets %s, agent %s); resending %d revolutions",
                self.asset,
                self.target,
                "nothing" if committed is None else committed,
                self.asset,
                self.agent_id or "unnamed",
                resend,
            )
            return
        self._reconnects += 1
        log.info(
            "asset %s: reconnected to %s after %.1f s down (reconnect %d), committed %s; "
            "resending %d revolutions (%d attempts failed meanwhile)",
            self.asset,
            self.target,
            time.monotonic() - self._down_since,
            self._reconnects,
            "nothing" if committed is None else committed,
            resend,
            self._episode_failures,
        )
        self._down_since = None

    def _hello(self) -> ingest_pb2.AgentMessage:
        return ingest_pb2.AgentMessage(
            hello=ingest_pb2.Hello(
                assets=[self.asset],
                agent_id=self.agent_id,
                protocol_version=ingest_pb2.PROTOCOL_VERSION_1,
            )
        )

    def _next_batch(self, generation: int) -> ingest_pb2.AgentMessage | None:
        """The next batch of stream ``generation`` (waiting for it); None ends the stream."""
        batch = self._buffer.take(generation, self._batch, self._latency, self._limit - 1024)
        if batch is None:
            return None
        message = ingest_pb2.AgentMessage(batch=batch)
        if len(batch.frames) == 1 and message.ByteSize() > self._limit:
            # One revolution alone is over the server's limit: no batching or
            # retry can ever deliver it (the server would answer
            # RESOURCE_EXHAUSTED, which is otherwise retried for ever).
            self._oversized = message.ByteSize()
        return message

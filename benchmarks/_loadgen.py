"""Benchmark agents: one gRPC stream per simulated gearbox, thousands of them from one process.

The product's agent (`gearwatch.agent.transport.StreamClient`) runs three
threads and a channel per gearbox; a thousand of them would spend the load
generator's core on thread switches before the server is loaded. This load
generator speaks the same wire contract (``gearwatch.v1.Ingest/Stream``: Hello
with the ``gearwatch-asset`` metadata, Welcome, then FrameBatch/Ack) from one
asyncio loop, with one stream per asset, as many streams per HTTP/2
connection as asked. Each revolution carries real simulated samples (float32
bytes) and a fresh sequence number, so the server decodes, checks, scores and
commits exactly what it would from a real agent.

Two ways to send: as fast as the acks come back (``rate_per_asset=None``, a
window of ``in_flight`` unacknowledged messages per stream: the throughput
benchmarks), or on a schedule (a gearbox turning at a given speed: the latency
benchmark). Every message's send time is stamped (monotonic clock) and its ack
matched to it (acks come in order, one per message), which gives the send → ack
latency; the frames also carry the send time as their timestamp, which the
server exports as ``gearwatch_last_revolution_timestamp_seconds``.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import grpc.aio
import numpy as np

from gearwatch.agent.transport import ASSET_METADATA_KEY
from gearwatch.v1 import ingest_pb2

__all__ = ["Load", "Window", "run_load", "summary"]

_STREAM_PATH = "/gearwatch.v1.Ingest/Stream"
_Call = grpc.aio.StreamStreamCall[ingest_pb2.AgentMessage, ingest_pb2.ServerMessage]
_CONNECT_TIMEOUT_SECONDS = 120.0
_CONNECT_AT_ONCE = 250
"""Streams opened at a time: a burst of thousands makes gRPC fail some with INTERNAL."""
_DRAIN_TIMEOUT_SECONDS = 30.0
_MAX_MESSAGE_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class Load:
    """What the simulated fleet sends.

    Attributes
    ----------
    target : str
        The server's ``HOST:PORT``.
    assets : sequence of str
        One stream per asset.
    revolutions_per_message : int
        Frames in each FrameBatch.
    payloads : sequence of bytes
        Revolutions as little-endian float32 bytes, sent in turn.
    rate_per_asset : float or None
        Revolutions per second per asset; None sends as fast as acks allow.
    in_flight : int
        Unacknowledged messages a stream may have (its send window).
    streams_per_channel : int
        Streams sharing one HTTP/2 connection.
    drain : bool
        At the end, wait for the acks of messages in flight (up to a bound);
        False cancels the streams at once (a saturated fleet of thousands
        would otherwise wait for its whole queue).
    """

    target: str
    assets: Sequence[str]
    revolutions_per_message: int
    payloads: Sequence[bytes]
    rate_per_asset: float | None = None
    in_flight: int = 4
    streams_per_channel: int = 50
    drain: bool = True


@dataclass
class Window:
    """What the fleet got acknowledged inside the measurement window.

    ``latencies`` holds send → ack seconds of every message acked in the
    window; ``acks`` per asset the (monotonic ack time, frame timestamp in ns)
    of each, for checking what a metrics scrape saw; ``late_sends`` counts
    scheduled messages sent more than one period behind their schedule (the
    server did not keep up with the offered load).
    """

    seconds: float = 0.0
    revolutions: int = 0
    messages: int = 0
    rejected: int = 0
    late_sends: int = 0
    server_cpu_seconds: float = 0.0
    latencies: list[float] = field(default_factory=list)
    acks: dict[str, list[tuple[float, int]]] = field(default_factory=dict)
    opened_at: float = 0.0


class _Recorder:
    """Collects acks into the `Window` while it is open."""

    def __init__(self, keep_acks: bool) -> None:
        self.window = Window()
        self.open = False
        self._keep_acks = keep_acks

    def ack(
        self, asset: str, sent_at: float, revolutions: int, stamp_ns: int, rejected: int
    ) -> None:
        if not self.open:
            return
        now = time.monotonic()
        w = self.window
        w.revolutions += revolutions - rejected
        w.messages += 1
        w.rejected += rejected
        w.latencies.append(now - sent_at)
        if self._keep_acks:
            w.acks.setdefault(asset, []).append((now, stamp_ns))

    def late(self) -> None:
        if self.open:
            self.window.late_sends += 1


class _Agent:
    """One asset's stream: Hello, Welcome, then batches until stopped."""

    def __init__(
        self, channel: grpc.aio.Channel, asset: str, load: Load, recorder: _Recorder
    ) -> None:
        self.asset = asset
        self._load = load
        self._recorder = recorder
        self._channel = channel
        self._call: _Call | None = None
        self._pending: deque[tuple[float, int, int]] = deque()
        self._slots = asyncio.Semaphore(load.in_flight)
        self._sequence = 0

    @property
    def call(self) -> _Call:
        """The stream (opened by `connect`)."""
        assert self._call is not None, "connect() first"
        return self._call

    async def connect(self) -> None:
        """Open the stream, send the Hello, resume numbering after the server's position."""
        self._call = self._channel.stream_stream(
            _STREAM_PATH,
            request_serializer=ingest_pb2.AgentMessage.SerializeToString,
            response_deserializer=ingest_pb2.ServerMessage.FromString,
        )(None, metadata=((ASSET_METADATA_KEY, self.asset),))
        hello = ingest_pb2.Hello(
            assets=[self.asset],
            agent_id="benchmark",
            protocol_version=ingest_pb2.PROTOCOL_VERSION_1,
        )
        await self.call.write(ingest_pb2.AgentMessage(hello=hello))
        first = await self.call.read()
        if not isinstance(first, ingest_pb2.ServerMessage) or first.WhichOneof("kind") != "welcome":
            raise RuntimeError(f"{self.asset}: no Welcome (got {first!r})")
        if self.asset in first.welcome.refused_assets:
            raise RuntimeError(f"{self.asset}: refused by the server")
        for position in first.welcome.positions:
            if position.asset == self.asset and position.has_committed:
                self._sequence = position.committed_sequence + 1

    async def run(self, stop: asyncio.Event) -> None:
        """Send until ``stop``, then finish writing and read the last acks."""
        reader = asyncio.create_task(self._read_acks())
        try:
            await self._send(stop)
            await self.call.done_writing()
            await reader
        finally:
            reader.cancel()
            self.call.cancel()

    async def _send(self, stop: asyncio.Event) -> None:
        load = self._load
        count = load.revolutions_per_message
        period = None if load.rate_per_asset is None else count / load.rate_per_asset
        next_at = time.monotonic() + (0.0 if period is None else random.uniform(0, period))
        while not stop.is_set():
            if period is not None:
                delay = next_at - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif -delay > period:
                    self._recorder.late()
                    next_at = time.monotonic()
                next_at += period
            await self._slots.acquire()
            if stop.is_set():
                return
            await self.call.write(self._message(count))

    def _message(self, count: int) -> ingest_pb2.AgentMessage:
        payloads = self._load.payloads
        stamp = time.time_ns()
        first = self._sequence
        frames = [
            ingest_pb2.Frame(
                asset=self.asset,
                sequence=sequence,
                samples_per_rev=len(payloads[0]) // 4,
                timestamp_unix_nano=stamp,
                speed_rpm=1000.0,
                samples=payloads[sequence % len(payloads)],
            )
            for sequence in range(first, first + count)
        ]
        self._sequence += count
        self._pending.append((time.monotonic(), count, stamp))
        return ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames))

    async def _read_acks(self) -> None:
        while True:
            message = await self.call.read()
            if not isinstance(message, ingest_pb2.ServerMessage):
                return  # end of stream
            sent_at, count, stamp = self._pending.popleft()
            self._slots.release()
            rejected = len(message.ack.rejections)
            self._recorder.ack(self.asset, sent_at, count, stamp, rejected)


def _channel(target: str) -> grpc.aio.Channel:
    return grpc.aio.insecure_channel(
        target,
        options=[
            ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
            # separate connections, not one shared subchannel, for every channel object
            ("grpc.use_local_subchannel_pool", 1),
        ],
    )


async def _run(
    load: Load,
    warmup: float,
    duration: float,
    probe: Callable[[], float],
    keep_acks: bool,
    on_connected: Callable[[], None] | None,
) -> Window:
    recorder = _Recorder(keep_acks)
    per = load.streams_per_channel
    channels = [_channel(load.target) for _ in range(0, len(load.assets), per)]
    agents = [
        _Agent(channels[i // per], asset, load, recorder) for i, asset in enumerate(load.assets)
    ]
    stop = asyncio.Event()
    gate = asyncio.Semaphore(_CONNECT_AT_ONCE)

    async def connect(agent: _Agent) -> None:
        async with gate:
            await agent.connect()

    try:
        await asyncio.wait_for(
            asyncio.gather(*(connect(a) for a in agents)), _CONNECT_TIMEOUT_SECONDS
        )
        if on_connected is not None:
            on_connected()
        tasks = [asyncio.create_task(a.run(stop)) for a in agents]
        await asyncio.sleep(warmup)
        cpu_before = probe()
        recorder.open, opened = True, time.monotonic()
        await asyncio.sleep(duration)
        recorder.open, closed = False, time.monotonic()
        window = recorder.window
        window.server_cpu_seconds = probe() - cpu_before
        window.seconds = closed - opened
        window.opened_at = opened
        stop.set()
        drain = _DRAIN_TIMEOUT_SECONDS if load.drain else 0.0
        done, running = await asyncio.wait(tasks, timeout=drain)
        for task in running:
            task.cancel()
        for task in done:
            if task.exception() is not None:
                raise RuntimeError("an agent stream failed") from task.exception()
        return window
    finally:
        for channel in channels:
            await channel.close(grace=None)


def run_load(
    load: Load,
    *,
    warmup: float,
    duration: float,
    probe: Callable[[], float],
    keep_acks: bool = False,
    on_connected: Callable[[], None] | None = None,
) -> Window:
    """Connect every stream, send for ``warmup`` seconds, then measure ``duration`` seconds.

    Parameters
    ----------
    load : Load
        The fleet and how it sends.
    warmup, duration : float
        Seconds before the window opens, and the window's length.
    probe : callable
        Returns the server's CPU seconds so far; read at both ends of the window.
    keep_acks : bool
        Keep every ack's time and frame timestamp per asset (`Window.acks`).
    on_connected : callable, optional
        Called once every stream has its Welcome, before any frame is sent.
    """
    return asyncio.run(_run(load, warmup, duration, probe, keep_acks, on_connected))


def summary(window: Window) -> dict[str, Any]:
    """The window's figures: rates per wall and per server CPU second, latency percentiles."""
    seconds = max(window.seconds, 1e-9)
    cpu = max(window.server_cpu_seconds, 1e-9)
    latencies = np.asarray(window.latencies) * 1e3
    return {
        "revolutions": window.revolutions,
        "messages": window.messages,
        "seconds": round(window.seconds, 3),
        "server_cpu_seconds": round(window.server_cpu_seconds, 3),
        "revolutions_per_cpu_second": window.revolutions / cpu,
        "revolutions_per_second": window.revolutions / seconds,
        "messages_per_second": window.messages / seconds,
        "server_cpu_utilisation": window.server_cpu_seconds / seconds,
        "latency_p50_ms": float(np.percentile(latencies, 50)) if latencies.size else None,
        "latency_p99_ms": float(np.percentile(latencies, 99)) if latencies.size else None,
        "rejected": window.rejected,
        "late_sends": window.late_sends,
    }

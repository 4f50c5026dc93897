"""The Ingest stream on ``grpc.aio``: open streams hold no thread; the cap is a number of streams.

A thousand agents' streams are opened on one real server over loopback, by
an asyncio client on one thread (a sync gRPC client would spend a thread per
stream itself), and the process's threads are counted while they are all open,
idle or sending: the server's threads stay those of its pools, however many
streams are open. The thread-per-stream server it replaces held one thread
per open stream, so this count was above a thousand.
"""

from __future__ import annotations

import asyncio
import random
import threading
from collections.abc import Awaitable, Callable, Coroutine, Iterator
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gearwatch.server.config import AdmissionConfig
from gearwatch.server.frames import PROTOCOL_VERSION
from gearwatch.server.grpc_service import UNARY_WORKERS, build_grpc_server
from gearwatch.server.ingest_stream import batch_threads
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.test_grpc_service import TIMEOUT, FakeAdmin, FakeSink, frame

pytestmark = pytest.mark.integration

T = TypeVar("T")

STREAMS = 1_000
BATCH_THREADS = 8
OUR_LOOPS = 2  # the server's event-loop thread and this test's client loop


def os_threads() -> int:
    """Threads of this process as the kernel counts them (gRPC core's own included)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    raise AssertionError("no Threads: line in /proc/self/status")


class ClientLoop:
    """An asyncio loop on one thread, for as many client streams as a test opens."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()

    def run(self, coroutine: Coroutine[Any, Any, T], timeout: float = 120.0) -> T:
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(TIMEOUT)
        self.loop.close()


class Agent:
    """One client stream on its own channel (its own connection, as an agent box has).

    Made on the client loop (`agents`): a ``grpc.aio`` channel belongs to the
    loop it is made on.
    """

    def __init__(self, target: str, asset: str) -> None:
        self.asset = asset
        # Channels of one process share a connection unless told not to.
        self.channel = grpc.aio.insecure_channel(
            target, options=[("grpc.use_local_subchannel_pool", 1)]
        )
        self._stub = ingest_pb2_grpc.IngestStub(self.channel)
        self.call: Any = None

    def open(self) -> Any:
        """Open the stream (it holds a server slot from now on, Hello or not)."""
        self.call = self._stub.Stream()
        return self.call

    async def hello(self) -> ingest_pb2.Welcome:
        # Opened just before its Hello: a thousand opened at once could wait
        # past the server's Hello timeout for their turn to send it.
        self.open()
        hello = ingest_pb2.Hello(assets=[self.asset], protocol_version=PROTOCOL_VERSION)
        await self.call.write(ingest_pb2.AgentMessage(hello=hello))
        reply = await asyncio.wait_for(self.call.read(), TIMEOUT)
        return reply.welcome

    async def batch(self, seq: int) -> ingest_pb2.Ack:
        batch = ingest_pb2.FrameBatch(frames=[frame(seq, self.asset)])
        await self.call.write(ingest_pb2.AgentMessage(batch=batch))
        reply = await asyncio.wait_for(self.call.read(), TIMEOUT)
        return reply.ack

    async def close(self) -> None:
        if self.call is not None:
            self.call.cancel()
        await self.channel.close()


async def agents(target: str, assets: list[str]) -> list[Agent]:
    """One `Agent` per asset, made on the running loop."""
    return [Agent(target, asset) for asset in assets]


async def gather_bounded(calls: list[Callable[[], Awaitable[T]]], at_once: int = 100) -> list[T]:
    """Await every call, ``at_once`` at a time (a thousand connects at once overrun the backlog)."""
    gate = asyncio.Semaphore(at_once)

    async def one(call: Callable[[], Awaitable[T]]) -> T:
        async with gate:
            return await call()

    return list(await asyncio.gather(*(one(c) for c in calls)))


@pytest.fixture
def client() -> Iterator[ClientLoop]:
    loop = ClientLoop()
    yield loop
    loop.close()


def test_a_thousand_open_streams_hold_no_thread_each(client: ClientLoop) -> None:
    python_before, os_before = threading.active_count(), os_threads()
    sink = FakeSink()
    server, health, port = build_grpc_server(
        sink,
        FakeAdmin(),
        "127.0.0.1:0",
        max_streams=STREAMS,
        admission=AdmissionConfig(max_assets=STREAMS + 2),  # FakeAdmin has 2
        threads=BATCH_THREADS,
    )
    server.start()
    target = f"127.0.0.1:{port}"
    streams = client.run(agents(target, [f"a{i}" for i in range(STREAMS)]))
    ceiling = python_before + BATCH_THREADS + UNARY_WORKERS + OUR_LOOPS
    try:
        welcomes = client.run(gather_bounded([a.hello for a in streams]))
        assert [list(w.refused_assets) for w in welcomes] == [[]] * STREAMS
        assert sink.connected == STREAMS
        idle = threading.active_count()
        # Every stream open and idle after its Welcome; then some send while all stay open.
        for seed in range(3):
            sending = random.Random(seed).sample(streams, 200)
            acks = client.run(gather_bounded([partial(a.batch, seed) for a in sending]))
            assert [[(p.asset, p.committed_sequence) for p in ack.committed] for ack in acks] == [
                [(a.asset, seed)] for a in sending
            ]
            assert threading.active_count() <= ceiling, threading.enumerate()
        # Health watches are coroutines too: twenty open probes add no thread.
        watches = client.run(watch_health(target, 20))
        assert health.watchers == 20
        assert threading.active_count() <= ceiling, threading.enumerate()
        assert idle <= ceiling, idle
        # gRPC core's own threads (pollers, timers) are a handful, not one a stream.
        assert os_threads() - os_before < BATCH_THREADS + UNARY_WORKERS + OUR_LOOPS + 32
        assert sink.connected == STREAMS and len(sink.applied) == 3 * 200
        client.run(close_all(watches))
    finally:
        client.run(gather_bounded([a.close for a in streams]))
        server.stop(0).wait(TIMEOUT)


async def watch_health(target: str, count: int) -> list[tuple[grpc.aio.Channel, Any]]:
    """``count`` open Watch calls, each past its first answer (SERVING)."""
    watches = []
    for _ in range(count):
        channel = grpc.aio.insecure_channel(target)
        call = health_pb2_grpc.HealthStub(channel).Watch(health_pb2.HealthCheckRequest())
        reply = await asyncio.wait_for(call.read(), TIMEOUT)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        watches.append((channel, call))
    return watches


async def close_all(watches: list[tuple[grpc.aio.Channel, Any]]) -> None:
    for channel, call in watches:
        call.cancel()
        await channel.close()


def test_the_stream_cap_defaults_to_the_asset_cap(client: ClientLoop) -> None:
    cap = 5
    sink = FakeSink()
    server, _, port = build_grpc_server(
        sink, FakeAdmin(), "127.0.0.1:0", admission=AdmissionConfig(max_assets=cap)
    )
    server.start()
    target = f"127.0.0.1:{port}"
    holding = client.run(agents(target, [f"h{i}" for i in range(cap)]))
    extra: list[Agent] = []
    try:

        async def opened_then_refused() -> tuple[grpc.StatusCode, str]:
            # The slots are held from the stream's opening, before any Hello.
            for agent in holding:
                await agent.open().wait_for_connection()
            await until(lambda: sink.connected == cap)  # each counted once it has its slot
            extra.append(Agent(target, "extra"))
            call = extra[0].open()  # refused before it says anything
            return await call.code(), await call.details()

        code, details = client.run(opened_then_refused())
        assert code is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert f"limit of {cap} streams" in details
    finally:
        client.run(gather_bounded([a.close for a in [*holding, *extra]]))
        server.stop(0).wait(TIMEOUT)


async def until(condition: Callable[[], bool]) -> None:
    """Wait (bounded by TIMEOUT) until ``condition`` holds."""
    async with asyncio.timeout(TIMEOUT):
        while not condition():
            await asyncio.sleep(0.01)


def test_the_batch_pool_is_sized_from_the_cores() -> None:
    assert batch_threads(1) == batch_threads(2) == 16  # enough to group commits on a small host
    assert batch_threads(4) == 32 and batch_threads(16) == 128

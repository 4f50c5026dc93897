"""The heartbeat on a quiet stream and the ack bound, over real gRPC on loopback.

A hung replica is played by `HungReplica`, a small real gRPC server that
welcomes the agent and then acknowledges nothing (or, in ``quiet`` mode,
its batches but no heartbeat: a replica that hung once the stream went
quiet). The agent must give the stream up itself within its bound, say so
with the bound, reconnect, and, once a working server takes the port over,
send exactly what that server's Welcome does not show committed.
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
import pytest

from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import Backoff, StreamClient, TransportResult
from gearwatch.agent.transport_liveness import Handoff, StreamLiveness, heartbeat_message
from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.frames import Rejection, ValidFrame
from gearwatch.server.grpc_service import build_grpc_server
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

TIMEOUT = 20.0
SPR = 8
BOUND = 0.6  # the agent's ack bound in these tests
BEAT = 0.2  # its heartbeat


@dataclass
class Sink:
    """A real server's frame sink in memory: every apply and rejection recorded."""

    committed: dict[str, int | None] = field(default_factory=dict)
    applied: list[int] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return {a: self.committed.get(a) for a in assets}

    def samples_per_rev(self, asset: str) -> int | None:
        return SPR if self.committed.get(asset) is not None else None

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        with self.lock:
            self.applied.extend(f.sequence for f in frames)
            self.committed[asset] = frames[-1].sequence
            return frames[-1].sequence

    def reject(self, rejection: Rejection) -> None:
        self.rejected.append(rejection)

    def agent_connected(self, delta: int) -> None:
        pass


class NoAdmin:
    def relearn(self, asset: str) -> bool:
        return False

    def status(self) -> list[AssetStatusData]:
        return []


@contextlib.contextmanager
def real_server(sink: Sink, port: int = 0) -> Iterator[int]:
    server, _, bound = build_grpc_server(sink, NoAdmin(), f"127.0.0.1:{port}", max_workers=8)
    server.start()
    try:
        yield bound
    finally:
        server.stop(0).wait(TIMEOUT)


class HungReplica:
    """Welcomes every stream (nothing committed), then acks nothing (``quiet``: no heartbeat)."""

    def __init__(self, *, quiet: bool) -> None:
        self.quiet = quiet
        self.streams = 0
        self.cancelled = 0  # streams the agent ended while their acks were overdue
        self.frames: list[list[int]] = []  # per stream, the sequences received
        self.heartbeats: list[int] = []  # per stream
        self.lock = threading.Lock()
        handler = grpc.stream_stream_rpc_method_handler(
            self._stream,
            request_deserializer=ingest_pb2.AgentMessage.FromString,
            response_serializer=ingest_pb2.ServerMessage.SerializeToString,
        )
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=8),
            handlers=[
                grpc.method_handlers_generic_handler("gearwatch.v1.Ingest", {"Stream": handler})
            ],
        )
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()

    def _stream(
        self, requests: Iterator[ingest_pb2.AgentMessage], context: grpc.ServicerContext
    ) -> Iterator[ingest_pb2.ServerMessage]:
        hello = next(requests)
        with self.lock:
            index = self.streams
            self.streams += 1
            self.frames.append([])
            self.heartbeats.append(0)
        context.add_callback(self._on_end)
        yield ingest_pb2.ServerMessage(
            welcome=ingest_pb2.Welcome(
                positions=[ingest_pb2.AssetPosition(asset=a) for a in hello.hello.assets],
                protocol_version=ingest_pb2.PROTOCOL_VERSION_1,
            )
        )
        try:
            for message in requests:
                batch = message.batch
                with self.lock:
                    self.frames[index].extend(f.sequence for f in batch.frames)
                    self.heartbeats[index] += not batch.frames and not batch.gaps
                if self.quiet and batch.frames:  # healthy until the stream goes quiet
                    last = batch.frames[-1].sequence
                    yield ingest_pb2.ServerMessage(
                        ack=ingest_pb2.Ack(
                            committed=[
                                ingest_pb2.AssetPosition(
                                    asset="gb1", committed_sequence=last, has_committed=True
                                )
                            ]
                        )
                    )
        except grpc.RpcError:
            return

    def _on_end(self) -> None:
        with self.lock:
            self.cancelled += 1

    def stop(self) -> None:
        self.server.stop(0).wait(TIMEOUT)


def wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + TIMEOUT
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.01)


def client(port: int, **options: Any) -> StreamClient:
    settings: dict[str, Any] = {
        "batch_revolutions": 2,
        "max_latency_seconds": 0.01,
        "connect_timeout_seconds": TIMEOUT,
        "handshake_timeout_seconds": TIMEOUT,
        "backoff": Backoff(base=0.02, cap=0.1, rng=random.Random(0)),
        "heartbeat_seconds": BEAT,
        "ack_timeout_seconds": BOUND,
    }
    settings.update(options)
    return StreamClient(f"127.0.0.1:{port}", "gb1", **settings)


def revolutions(
    count: int, *, pause_after: int | None = None, resume: threading.Event | None = None
) -> Iterator[RevolutionBlock]:
    for i in range(count):
        if pause_after is not None and i == pause_after and resume is not None:
            resume.wait(TIMEOUT)
        yield RevolutionBlock(np.full((1, SPR), float(i)), np.array([1.7e9 + i]), 900.0)


class Running:
    """``client.run(source)`` in a thread, its result or error kept."""

    def __init__(self, c: StreamClient, source: Iterator[RevolutionBlock]) -> None:
        self.client = c
        self.out: dict[str, Any] = {}
        self.thread = threading.Thread(target=self._run, args=(source,), daemon=True)
        self.thread.start()

    def _run(self, source: Iterator[RevolutionBlock]) -> None:
        try:
            self.out["result"] = self.client.run(source)
        except Exception as exc:
            self.out["error"] = exc

    def result(self) -> TransportResult:
        self.thread.join(TIMEOUT * 2)
        if self.thread.is_alive():
            self.client.abort()
            self.thread.join(TIMEOUT)
            pytest.fail("the agent did not finish")
        if "error" in self.out:
            raise self.out["error"]
        result: TransportResult = self.out["result"]
        return result


def _gave_up(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if f"no Ack within the bound of {BOUND:g} s (ack_timeout_seconds" in r.getMessage()
    ]


@pytest.mark.parametrize("committed_by_the_hung_one", [0, 3, 9, 15])
def test_a_stream_without_acks_is_given_up_and_only_the_uncommitted_is_resent(
    committed_by_the_hung_one: int, caplog: pytest.LogCaptureFixture
) -> None:
    """The hung replica got every frame; what it committed (shared state) is never sent again."""
    total = 16
    hung = HungReplica(quiet=False)
    port = hung.port
    with caplog.at_level(logging.INFO, logger="gearwatch.agent"):
        run = Running(client(port), revolutions(total))
        try:
            wait_for(lambda: hung.streams >= 2 and hung.cancelled >= 1, "a give-up and a reconnect")
        finally:
            hung.stop()
        assert hung.frames[0] == list(range(total))  # all sent, none acknowledged
        assert hung.cancelled >= 1 and _gave_up(caplog)
        # A working server takes the port over with what the hung replica had committed.
        last = committed_by_the_hung_one - 1
        sink = Sink(committed={"gb1": None if last < 0 else last})
        with real_server(sink, port):
            result = run.result()
    assert sink.applied == list(range(committed_by_the_hung_one, total))
    assert sink.rejected == [] and result.rejected == {}  # nothing committed was sent again
    assert result.acknowledged == total and result.unacknowledged == 0
    assert result.reconnects >= 2  # each stream the hung one welcomed, then the working one


def test_a_replica_that_hangs_on_a_quiet_stream_shows_up_as_a_heartbeat_without_ack(
    caplog: pytest.LogCaptureFixture,
) -> None:
    hung = HungReplica(quiet=True)
    port = hung.port
    resume = threading.Event()
    with caplog.at_level(logging.INFO, logger="gearwatch.agent"):
        run = Running(client(port), revolutions(8, pause_after=4, resume=resume))
        try:
            wait_for(lambda: hung.streams >= 2 and hung.cancelled >= 1, "a give-up and a reconnect")
        finally:
            hung.stop()
        # Its batches were acked; then only heartbeats went out, and none came back.
        assert hung.frames[0] == [0, 1, 2, 3] and hung.heartbeats[0] >= 1
        assert _gave_up(caplog) and "heartbeats sent on the stream" in _gave_up(caplog)[0]
        sink = Sink(committed={"gb1": 3})
        with real_server(sink, port):
            resume.set()
            result = run.result()
    assert sink.applied == [4, 5, 6, 7] and sink.rejected == []
    assert result.acknowledged == 8 and result.heartbeats >= 1


def test_a_quiet_stream_to_a_working_server_lives_on_heartbeats() -> None:
    """The server acks an empty batch; the stream outlives many times the ack bound unharmed."""
    sink = Sink()
    resume = threading.Event()
    with real_server(sink) as port:
        run = Running(client(port), revolutions(6, pause_after=3, resume=resume))
        wait_for(lambda: len(sink.applied) == 3, "the first revolutions")
        time.sleep(4 * BOUND)  # quiet: only heartbeats (BEAT) and their acks
        resume.set()
        result = run.result()
    assert sink.applied == list(range(6))
    assert result.heartbeats >= 2  # they went out while it was quiet
    assert result.reconnects == 0 and result.failed_attempts == 0


def test_without_heartbeat_and_bound_a_quiet_stream_sends_nothing() -> None:
    sink = Sink()
    resume = threading.Event()
    with real_server(sink) as port:
        c = client(port, heartbeat_seconds=None, ack_timeout_seconds=None)
        run = Running(c, revolutions(4, pause_after=2, resume=resume))
        wait_for(lambda: len(sink.applied) == 2, "the first revolutions")
        time.sleep(3 * BEAT)
        resume.set()
        result = run.result()
    assert result.heartbeats == 0 and sink.applied == list(range(4))


def test_the_server_acks_an_empty_batch_with_no_position() -> None:
    sink = Sink(committed={"gb1": 41})
    with real_server(sink) as port, grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = ingest_pb2_grpc.IngestStub(channel)  # type: ignore[no-untyped-call]
        hello = ingest_pb2.AgentMessage(
            hello=ingest_pb2.Hello(assets=["gb1"], protocol_version=ingest_pb2.PROTOCOL_VERSION_1)
        )
        replies = list(
            stub.Stream(
                iter([hello, heartbeat_message(), heartbeat_message()]),
                metadata=((ASSET_METADATA_KEY, "gb1"),),
                timeout=TIMEOUT,
            )
        )
    kinds = [r.WhichOneof("kind") for r in replies]
    assert kinds == ["welcome", "ack", "ack"]
    assert all(not r.ack.committed and not r.ack.rejections for r in replies[1:])
    assert sink.applied == [] and sink.committed == {"gb1": 41}


@pytest.mark.parametrize("seed", range(5))
def test_acks_are_matched_to_what_was_sent_in_order(seed: int) -> None:
    rng = random.Random(seed)
    liveness = StreamLiveness(None)
    sent: list[bool] = []
    for _ in range(200):
        if sent and rng.random() < 0.5:
            assert liveness.acked() is sent.pop(0)
        else:
            beat = rng.random() < 0.3
            liveness.sent(heartbeat=beat)
            sent.append(beat)
    while sent:
        assert liveness.acked() is sent.pop(0)
    assert liveness.acked() is False and liveness.oldest_age() is None


def test_the_watchdog_gives_up_only_on_an_overdue_ack() -> None:
    liveness = StreamLiveness(0.2)
    gave_up = threading.Event()
    liveness.watch(gave_up.set)
    for _ in range(5):  # each acked in time: no give-up
        liveness.sent(heartbeat=True)
        time.sleep(0.05)
        liveness.acked()
    assert not gave_up.is_set() and not liveness.expired
    liveness.sent(heartbeat=False)
    assert gave_up.wait(TIMEOUT) and liveness.expired
    liveness.stop()


def test_a_backlog_in_flight_gets_the_bound_per_message_not_in_all() -> None:
    """Thirty batches sent at once, acked one by one: longer than the bound in all, no give-up."""
    liveness = StreamLiveness(1.0)
    gave_up = threading.Event()
    liveness.watch(gave_up.set)
    for _ in range(30):
        liveness.sent(heartbeat=False)
    for _ in range(30):
        time.sleep(0.05)
        liveness.acked()
    assert not gave_up.is_set() and not liveness.expired
    liveness.stop()


def test_a_failing_take_ends_the_iterator_with_its_error() -> None:
    handoff = Handoff()

    def take() -> ingest_pb2.AgentMessage | None:
        raise OSError("disk buffer unreadable")

    handoff.pump(take)
    ended, message = handoff.get(TIMEOUT)
    assert ended and message is None and isinstance(handoff.error, OSError)

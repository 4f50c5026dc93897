"""The streaming client against a real server on loopback, with a fake FrameSink."""

from __future__ import annotations

import contextlib
import random
import socket
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import grpc
import numpy as np
import pytest

from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import (
    Backoff,
    ServerUnreachableError,
    StreamClient,
    TransportError,
)
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.frames import Rejection, ValidFrame
from gearwatch.server.grpc_service import build_grpc_server

TIMEOUT = 10.0
SPR = 8
FAST = Backoff(base=0.05, cap=0.2, rng=random.Random(0))


@dataclass
class FakeSink:
    """Commits in memory. Apply calls after the first ``pass_applies`` wait for ``gate``."""

    committed: dict[str, int | None] = field(default_factory=dict)
    refuse: frozenset[str] = frozenset()
    applied: list[list[int]] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    lengths: dict[str, int] = field(default_factory=dict)
    pass_applies: int | None = None
    gate: threading.Event = field(default_factory=threading.Event)
    blocked: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return {a: self.committed.get(a) for a in assets if a not in self.refuse}

    def samples_per_rev(self, asset: str) -> int | None:
        return self.lengths.get(asset, SPR if self.committed.get(asset) is not None else None)

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()  # none held before a stream: the stream's own are counted

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        if self.pass_applies is not None and len(self.applied) >= self.pass_applies:
            self.blocked.set()
            self.gate.wait(TIMEOUT)
            raise RuntimeError("server went away mid-apply")
        with self.lock:
            self.applied.append([f.sequence for f in frames])
            self.committed[asset] = frames[-1].sequence
            self.lengths[asset] = frames[0].samples.shape[0]
            return frames[-1].sequence

    def reject(self, rejection: Rejection) -> None:
        self.rejected.append(rejection)

    def agent_connected(self, delta: int) -> None:
        pass

    @property
    def sequences(self) -> list[int]:
        return [s for batch in self.applied for s in batch]


class NoAdmin:
    def relearn(self, asset: str) -> bool:
        return False

    def status(self) -> list[AssetStatusData]:
        return []


@contextlib.contextmanager
def serve(sink: FakeSink, port: int = 0, **options: int) -> Iterator[int]:
    server, _, bound = build_grpc_server(
        sink, NoAdmin(), f"127.0.0.1:{port}", max_workers=8, **options
    )
    server.start()
    try:
        yield bound
    finally:
        server.stop(0).wait(TIMEOUT)
        sink.gate.set()  # a hung apply ends only after the server is gone


def blocks(count: int, *, size: int = 5, spr: int = SPR) -> Iterator[RevolutionBlock]:
    for first in range(0, count, size):
        n = min(size, count - first)
        rows = np.arange(first, first + n, dtype=np.float64)[:, None] * np.ones(spr)
        yield RevolutionBlock(rows, 1.7e9 + np.arange(first, first + n), 1000.0)


def client(port: int, **kwargs: object) -> StreamClient:
    options: dict[str, object] = {
        "batch_revolutions": 4,
        "max_latency_seconds": 0.05,
        "connect_timeout_seconds": 5.0,
        "backoff": FAST,
    }
    options.update(kwargs)
    return StreamClient(f"127.0.0.1:{port}", "gb1", agent_id="test", **options)  # type: ignore[arg-type]


def run_bounded(c: StreamClient, source: Iterator[RevolutionBlock]) -> object:
    """Run the client in a thread, so a hang fails the test instead of the suite."""
    out: dict[str, object] = {}

    def target() -> None:
        try:
            out["result"] = c.run(source)
        except Exception as exc:
            out["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(TIMEOUT * 2)
    if thread.is_alive():
        c.abort()
        thread.join(TIMEOUT)
        pytest.fail("client did not finish in time")
    if "error" in out:
        raise out["error"]  # type: ignore[misc]
    return out["result"]


def test_fresh_server_numbers_from_zero_and_everything_is_acked() -> None:
    sink = FakeSink()
    with serve(sink) as port:
        result = run_bounded(client(port), blocks(23))
    assert sink.sequences == list(range(23))
    assert all(len(batch) <= 4 for batch in sink.applied)
    assert max(len(batch) for batch in sink.applied) == 4
    assert (result.sent, result.acknowledged, result.rejected_total) == (23, 23, 0)
    assert result.unacknowledged == 0 and result.next_sequence == 23


def test_numbering_resumes_after_the_committed_sequence() -> None:
    sink = FakeSink(committed={"gb1": 41})
    with serve(sink) as port:
        result = run_bounded(client(port), blocks(6))
    assert sink.sequences == list(range(42, 48))
    assert result.acknowledged == 6


def test_batches_are_cut_to_the_message_limit_the_server_states() -> None:
    sink = FakeSink()
    with serve(sink, max_message_bytes=4096) as port:
        result = run_bounded(client(port, batch_revolutions=16), blocks(10, spr=256))
    assert result.acknowledged == 10
    assert max(len(batch) for batch in sink.applied) == 2  # (4096 - 1024) // (1024 + 64)


def test_partial_batch_leaves_after_the_latency_bound() -> None:
    sink = FakeSink()
    release = threading.Event()

    def slow_source() -> Iterator[RevolutionBlock]:
        yield from blocks(3)
        assert release.wait(TIMEOUT)  # the source stalls: the 3 must not wait for it
        yield from blocks(2)

    with serve(sink) as port:
        c = client(port, batch_revolutions=16, max_latency_seconds=0.05)
        thread = threading.Thread(target=c.run, args=(slow_source(),), daemon=True)
        thread.start()
        try:
            for _ in range(200):
                if sink.sequences:
                    break
                threading.Event().wait(0.05)
            assert sink.applied == [[0, 1, 2]]
        finally:
            release.set()
            thread.join(TIMEOUT)
    assert sink.sequences == [0, 1, 2, 3, 4]


def test_rejected_frames_are_counted_by_reason() -> None:
    def source() -> Iterator[RevolutionBlock]:
        yield from blocks(2)
        bad = np.zeros((1, SPR))
        bad[0, 3] = np.nan
        yield RevolutionBlock(bad, np.array([1.8e9]))
        yield RevolutionBlock(np.zeros((1, SPR * 2)), np.array([1.8e9]))
        yield from blocks(1)

    sink = FakeSink()
    with serve(sink) as port:
        result = run_bounded(client(port), source())
    assert result.rejected == {"non_finite": 1, "wrong_length": 1}
    assert set(result.examples) == {"non_finite", "wrong_length"}
    assert result.acknowledged == 3 and result.unacknowledged == 0
    assert sink.sequences == [0, 1, 4]


def test_full_buffer_pauses_the_source_instead_of_dropping() -> None:
    sink = FakeSink(pass_applies=0)
    pulled = 0

    def counting() -> Iterator[RevolutionBlock]:
        nonlocal pulled
        for block in blocks(40, size=1):
            pulled += 1
            yield block

    with serve(sink) as port:
        c = client(port, batch_revolutions=2, max_buffer_revolutions=6)
        thread = threading.Thread(target=c.run, args=(counting(),), daemon=True)
        thread.start()
        try:
            assert sink.blocked.wait(TIMEOUT)
            threading.Event().wait(0.3)
            assert c.result().unacknowledged == 6
            assert pulled <= 7  # the buffer plus the block the producer holds
        finally:
            c.abort()
            thread.join(TIMEOUT)
    assert not thread.is_alive()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unacked_frames_are_resent_after_a_server_restart_on_the_same_port() -> None:
    first = FakeSink(pass_applies=2)
    port = free_port()
    c = client(port, connect_timeout_seconds=TIMEOUT)
    out: dict[str, object] = {}
    thread = threading.Thread(target=lambda: out.setdefault("r", c.run(blocks(20))), daemon=True)
    with serve(first, port):
        thread.start()
        assert first.blocked.wait(TIMEOUT)  # two batches committed, the third hangs
    # The server is gone with frames unacknowledged; a new one starts from the
    # state the first one committed (as a restart restores it from the store).
    second = FakeSink(committed=dict(first.committed))
    with serve(second, port):
        thread.join(TIMEOUT * 2)
    assert not thread.is_alive()
    result = out["r"]
    assert first.sequences == list(range(8))
    assert second.sequences == list(range(8, 20))  # each revolution applied once
    assert result.acknowledged == 20 and result.sent == 20
    assert result.resent >= 4 and result.reconnects == 1  # one outage, one stream re-established


def test_committed_but_unacked_frames_are_not_resent() -> None:
    """The server committed a batch but its ack was lost: the Welcome says so."""
    sink = FakeSink(committed={"gb1": 9})
    with serve(sink) as port:
        c = client(port)
        # Frames 0..9 were sent and then (we pretend) lost their ack.
        result = run_bounded(c, blocks(12))
    assert sink.sequences == list(range(10, 22))
    assert result.resent == 0


def test_a_server_that_leaves_frames_unaccounted_cannot_hang_the_agent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sink = FakeSink()

    def forgetful(asset: str, frames: Sequence[ValidFrame]) -> int:
        sink.applied.append([f.sequence for f in frames])
        return frames[0].sequence  # claims less than it was given

    monkeypatch.setattr(sink, "apply", forgetful)
    with serve(sink) as port:
        result = run_bounded(client(port), blocks(8))
    assert result.acknowledged == 2 and result.rejected == {"unaccounted": 6}


def test_unreachable_server_fails_after_the_connect_timeout() -> None:
    c = client(free_port(), connect_timeout_seconds=0.5)
    with pytest.raises(ServerUnreachableError, match="cannot stream") as info:
        run_bounded(c, blocks(3))
    assert info.value.code is grpc.StatusCode.UNAVAILABLE
    # Never connected: every attempt failed, and none re-established a stream.
    assert c.result().failed_attempts >= 1 and c.result().reconnects == 0


def test_invalid_argument_is_fatal_without_retry() -> None:
    sink = FakeSink()
    with serve(sink) as port:
        c = StreamClient(f"127.0.0.1:{port}", "not an id", backoff=FAST)
        with pytest.raises(TransportError) as info:
            run_bounded(c, blocks(3))
    assert info.value.code is grpc.StatusCode.INVALID_ARGUMENT
    assert c.result().reconnects == 0


def test_refused_asset_is_fatal() -> None:
    sink = FakeSink(refuse=frozenset({"gb1"}))
    with serve(sink) as port, pytest.raises(TransportError, match="refuses asset"):
        run_bounded(client(port), blocks(3))


def test_source_failure_is_reported() -> None:
    def broken() -> Iterator[RevolutionBlock]:
        yield from blocks(2)
        raise OSError("sensor unplugged")

    with serve(FakeSink()) as port, pytest.raises(TransportError, match="sensor unplugged"):
        run_bounded(client(port), broken())


def test_backoff_is_jittered_exponential_and_capped() -> None:
    backoff = Backoff(rng=random.Random(1))
    for attempt, ceiling in [(0, 0.2), (1, 0.4), (3, 1.6), (6, 10.0), (50, 10.0)]:
        delays = [backoff.delay(attempt) for _ in range(50)]
        assert all(ceiling / 2 <= d <= ceiling for d in delays)
        assert len(set(delays)) > 1

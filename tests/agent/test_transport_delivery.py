"""Delivery over real loopback gRPC: which failures are retried, and the disk buffer end to end."""

from __future__ import annotations

import contextlib
import random
import socket
import threading
from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from gearwatch.agent.disk_buffer import DiskBuffer
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import RETRYABLE, Backoff, StreamClient, TransportError
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.frames import Rejection, ValidFrame
from gearwatch.server.grpc_service import build_grpc_server
from gearwatch.v1 import ingest_pb2

TIMEOUT = 10.0
SPR = 64


@dataclass
class Sink:
    """Commits in memory, like the real ingest: dedup by sequence, gaps commit their last."""

    committed: dict[str, int | None] = field(default_factory=dict)
    applied: list[int] = field(default_factory=list)
    gaps: list[tuple[int, int, str]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return {a: self.committed.get(a) for a in assets}

    def samples_per_rev(self, asset: str) -> int | None:
        return SPR if self.applied else None

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()  # none held before a stream: the stream's own are counted

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        with self.lock:
            last = self.committed.get(asset)
            fresh = [f.sequence for f in frames if last is None or f.sequence > last]
            self.applied.extend(fresh)
            self.committed[asset] = frames[-1].sequence if fresh else last
            return frames[-1].sequence

    def report_gap(self, asset: str, first: int, last: int, reason: str) -> int:
        with self.lock:
            self.gaps.append((first, last, reason))
            self.committed[asset] = last
            return last

    def reject(self, rejection: Rejection) -> None:
        raise AssertionError(f"unexpected rejection {rejection}")

    def agent_connected(self, delta: int) -> None:
        pass


class NoAdmin:
    def relearn(self, asset: str) -> bool:
        return False

    def status(self) -> list[AssetStatusData]:
        return []


class FailFirst(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """Ends the first ``failures`` Ingest streams with status ``fail``; counts every stream."""

    def __init__(self, fail: grpc.StatusCode | None, failures: int) -> None:
        self.fail = fail
        self.failures = failures
        self.calls = [0]

    async def intercept_service(
        self, continuation: Callable[[Any], Awaitable[Any]], details: Any
    ) -> Any:
        if details.method == "/gearwatch.v1.Ingest/Stream":
            self.calls[0] += 1
            fail = self.fail
            if fail is not None and self.calls[0] <= self.failures:

                async def abort(requests: Any, context: grpc.aio.ServicerContext[Any, Any]) -> None:
                    await context.abort(fail, f"test: {fail.name}")

                return grpc.stream_stream_rpc_method_handler(
                    abort,
                    request_deserializer=ingest_pb2.AgentMessage.FromString,
                    response_serializer=ingest_pb2.ServerMessage.SerializeToString,
                )
        return await continuation(details)


@contextlib.contextmanager
def serve(
    sink: Sink, *, fail: grpc.StatusCode | None = None, failures: int = 0, port: int = 0
) -> Iterator[tuple[int, list[int]]]:
    """A real gearwatch server whose first ``failures`` streams end with status ``fail``."""
    failing = FailFirst(fail, failures)
    server, _, bound = build_grpc_server(
        sink, NoAdmin(), f"127.0.0.1:{port}", max_streams=4, interceptors=[failing]
    )
    server.start()
    try:
        yield bound, failing.calls
    finally:
        server.stop(0).wait(TIMEOUT)


def blocks(count: int, first: int = 0) -> Iterator[RevolutionBlock]:
    for start in range(first, first + count, 5):
        n = min(5, first + count - start)
        rows = np.arange(start, start + n, dtype=np.float64)[:, None] * np.ones(SPR)
        yield RevolutionBlock(rows, 1.7e9 + np.arange(start, start + n), 1000.0)


def client(port: int, **options: Any) -> StreamClient:
    settings: dict[str, Any] = {
        "batch_revolutions": 4,
        "max_latency_seconds": 0.02,
        "connect_timeout_seconds": TIMEOUT,
        "handshake_timeout_seconds": TIMEOUT,
        "backoff": Backoff(base=0.02, cap=0.1, rng=random.Random(0)),
    }
    settings.update(options)
    return StreamClient(f"127.0.0.1:{port}", "gb1", **settings)


def run_bounded(c: StreamClient, source: Iterator[RevolutionBlock]) -> Any:
    out: dict[str, Any] = {}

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
        raise out["error"]
    return out["result"]


def test_only_transient_codes_are_retried() -> None:
    assert {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
    } == RETRYABLE


@pytest.mark.parametrize("code", sorted(RETRYABLE, key=lambda c: c.name))
def test_a_transient_failure_is_retried_with_backoff(code: grpc.StatusCode) -> None:
    sink = Sink()
    with serve(sink, fail=code, failures=3) as (port, calls):
        result = run_bounded(client(port), blocks(10))
    # Three attempts failed before any stream worked: no stream was re-established.
    assert calls[0] == 4 and result.failed_attempts == 3 and result.reconnects == 0
    assert sink.applied == list(range(10))


@pytest.mark.parametrize(
    "code",
    [
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.UNAUTHENTICATED,
        grpc.StatusCode.PERMISSION_DENIED,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.INTERNAL,
        grpc.StatusCode.UNIMPLEMENTED,
    ],
)
def test_any_other_failure_is_fatal_at_once(code: grpc.StatusCode) -> None:
    with serve(Sink(), fail=code, failures=100) as (port, calls):
        c = client(port)
        with pytest.raises(TransportError) as info:
            run_bounded(c, blocks(3))
    assert info.value.code is code
    assert calls[0] == 1 and c.result().reconnects == 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_restarted_agent_sends_its_disk_buffer_under_the_same_numbers(tmp_path: Path) -> None:
    """The agent dies with revolutions unacknowledged; the next one delivers them, once each."""
    port = free_port()
    with DiskBuffer(tmp_path, max_bytes=1 << 20, owner="gb1") as store:
        first = client(port, store=store, connect_timeout_seconds=0.3)
        with pytest.raises(TransportError):  # no server: everything stays on disk
            run_bounded(first, blocks(20))
        assert store.held == 20 and store.offset is None
    sink = Sink(committed={"gb1": 99})  # the server has seen this asset before
    with serve(sink, port=port), DiskBuffer(tmp_path, max_bytes=1 << 20, owner="gb1") as store:
        assert store.recovery.pending == 20
        result = run_bounded(client(port, store=store), blocks(5, first=20))
    assert sink.applied == list(range(100, 125))  # numbered after the server's position
    assert result.acknowledged == 25 and result.unacknowledged == 0
    assert sink.gaps == []


def test_an_outage_beyond_the_buffer_reaches_the_server_as_a_gap(tmp_path: Path) -> None:
    port = free_port()
    with DiskBuffer(tmp_path, max_bytes=64 * 1024, segment_bytes=8192, owner="gb1") as store:
        with pytest.raises(TransportError):
            run_bounded(client(port, store=store, connect_timeout_seconds=0.3), blocks(300))
        dropped = store.dropped
        assert dropped > 0 and store.first_sequence == dropped
    sink = Sink()
    with serve(sink, port=port), DiskBuffer(tmp_path, max_bytes=64 * 1024, owner="gb1") as store:
        result = run_bounded(client(port, store=store), blocks(0))
        assert store.gaps == []
    assert sink.gaps == [(0, dropped - 1, "buffer_full")]
    assert sink.applied == list(range(dropped, 300))
    assert result.acknowledged == 300 - dropped

"""The Ingest and Admin services over real loopback sockets, with a fake FrameSink."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gearwatch.agent import transport
from gearwatch.server import grpc_service
from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.frames import ASSET_METADATA_KEY, PROTOCOL_VERSION, Rejection, ValidFrame
from gearwatch.server.grpc_service import AioServer, build_grpc_server, shutdown
from gearwatch.server.health import ServedHealth
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

TIMEOUT = 10.0
SPR = 8


@dataclass
class FakeSink:
    """Commits in memory; ``gate`` (if set) holds `apply` until released."""

    committed: dict[str, int | None] = field(default_factory=dict)
    refuse: frozenset[str] = frozenset()
    lengths: dict[str, int] = field(default_factory=dict)
    applied: list[tuple[str, list[int]]] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    connected: int = 0
    gate: threading.Event | None = None
    entered: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return {a: self.committed.get(a) for a in assets if a not in self.refuse}

    def samples_per_rev(self, asset: str) -> int | None:
        return self.lengths.get(asset)

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()  # none held before a stream: the stream's own are counted

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        self.entered.set()
        if self.gate is not None:
            assert self.gate.wait(TIMEOUT)
        with self.lock:
            assert all(f.asset == asset for f in frames)
            seqs = [f.sequence for f in frames]
            assert seqs == sorted(set(seqs))
            self.applied.append((asset, seqs))
            self.committed[asset] = seqs[-1]
            self.lengths[asset] = frames[0].samples.shape[0]
            return seqs[-1]

    def reject(self, rejection: Rejection) -> None:
        with self.lock:
            self.rejected.append(rejection)

    def agent_connected(self, delta: int) -> None:
        with self.lock:
            self.connected += delta


@dataclass
class FakeAdmin:
    known: set[str] = field(default_factory=lambda: {"gb1"})
    relearned: list[str] = field(default_factory=list)

    def relearn(self, asset: str) -> bool:
        self.relearned.append(asset)
        return asset in self.known

    def status(self) -> list[AssetStatusData]:
        detector = DetectorStatusData("optimal_filter", "monitoring", 1.0, 2.5, 1)
        return [
            AssetStatusData("gb2", None, 0),
            AssetStatusData("gb1", 41, 42, (detector,)),
        ]


@dataclass
class Served:
    sink: FakeSink
    admin: FakeAdmin
    server: AioServer
    health: ServedHealth
    port: int

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"


@pytest.fixture
def served() -> Iterator[Served]:
    sink, admin = FakeSink(committed={"gb1": 41}, refuse=frozenset({"refused"})), FakeAdmin()
    server, health, port = build_grpc_server(sink, admin, "127.0.0.1:0")
    server.start()
    try:
        yield Served(sink, admin, server, health, port)
    finally:
        server.stop(0).wait(TIMEOUT)


class RawStream:
    """A hand-driven Ingest stream: send messages one by one, read replies with a timeout."""

    def __init__(self, target: str, metadata: tuple[tuple[str, str], ...] = ()) -> None:
        self.channel = grpc.insecure_channel(target)
        self._out: queue.Queue[ingest_pb2.AgentMessage | None] = queue.Queue()
        self._in: queue.Queue[ingest_pb2.ServerMessage | grpc.RpcError | None] = queue.Queue()
        stub = ingest_pb2_grpc.IngestStub(self.channel)
        self.call = stub.Stream(iter(self._out.get, None), metadata=metadata, timeout=TIMEOUT)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        try:
            for message in self.call:
                self._in.put(message)
            self._in.put(None)
        except grpc.RpcError as err:
            self._in.put(err)

    def send(self, message: ingest_pb2.AgentMessage) -> None:
        self._out.put(message)

    def hello(self, *assets: str) -> ingest_pb2.Welcome:
        self.send(
            ingest_pb2.AgentMessage(
                hello=ingest_pb2.Hello(assets=assets, protocol_version=PROTOCOL_VERSION)
            )
        )
        return self.recv().welcome

    def batch(self, *frames: ingest_pb2.Frame) -> ingest_pb2.Ack:
        self.send(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames)))
        return self.recv().ack

    def recv(self) -> ingest_pb2.ServerMessage:
        item = self._in.get(timeout=TIMEOUT)
        if isinstance(item, grpc.RpcError):
            raise item
        assert item is not None, "stream ended"
        return item

    def status(self) -> grpc.RpcError:
        item = self._in.get(timeout=TIMEOUT)
        assert isinstance(item, grpc.RpcError), item
        return item

    def close(self) -> None:
        self._out.put(None)
        self.channel.close()


@pytest.fixture
def stream(served: Served) -> Iterator[RawStream]:
    s = RawStream(served.target, ((ASSET_METADATA_KEY, "gb1"),))
    yield s
    s.close()


def frame(seq: int, asset: str = "gb1", values: np.ndarray | None = None) -> ingest_pb2.Frame:
    data = np.full(SPR, float(seq)) if values is None else values
    return ingest_pb2.Frame(
        asset=asset,
        sequence=seq,
        samples_per_rev=len(data),
        timestamp_unix_nano=1_700_000_000_000_000_000 + seq,
        samples=np.asarray(data, dtype="<f4").tobytes(),
    )


def positions(message: ingest_pb2.Welcome | ingest_pb2.Ack) -> dict[str, int | None]:
    items = message.positions if isinstance(message, ingest_pb2.Welcome) else message.committed
    return {p.asset: p.committed_sequence if p.has_committed else None for p in items}


def test_welcome_gives_committed_positions_and_refused_assets(
    served: Served, stream: RawStream
) -> None:
    welcome = stream.hello("gb1", "gb2", "refused")
    assert positions(welcome) == {"gb1": 41, "gb2": None}
    assert list(welcome.refused_assets) == ["refused"]
    assert welcome.protocol_version == PROTOCOL_VERSION
    assert welcome.max_message_bytes == grpc_service.DEFAULT_MAX_MESSAGE_BYTES
    assert served.sink.connected == 1


def test_valid_batch_is_applied_then_acked(served: Served, stream: RawStream) -> None:
    stream.hello("gb1", "gb2")
    ack = stream.batch(frame(42), frame(0, "gb2"), frame(43), frame(1, "gb2"))
    assert served.sink.applied == [("gb1", [42, 43]), ("gb2", [0, 1])]
    assert positions(ack) == {"gb1": 43, "gb2": 1}
    assert not ack.rejections


def test_ack_leaves_only_after_apply_returned(served: Served, stream: RawStream) -> None:
    stream.hello("gb1")
    served.sink.gate = threading.Event()
    stream.send(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=[frame(42)])))
    assert served.sink.entered.wait(TIMEOUT)
    with pytest.raises(queue.Empty):
        stream._in.get(timeout=0.3)
    served.sink.gate.set()
    assert positions(stream.recv().ack) == {"gb1": 42}


BAD_FRAMES = {
    "wrong_length": frame(50, values=np.zeros(SPR * 2)),
    "non_finite": frame(50, values=np.r_[np.zeros(SPR - 1), np.nan]),
    "non_finite_inf": frame(50, values=np.r_[np.zeros(SPR - 1), -np.inf]),
    "bad_byte_count": ingest_pb2.Frame(
        asset="gb1", sequence=50, samples_per_rev=SPR, samples=b"\0" * (4 * SPR - 2)
    ),
    "sequence_backwards": frame(41),
    "unknown_asset": frame(0, "refused"),
    "asset_not_in_hello": frame(0, "stranger"),
}


@pytest.mark.parametrize("case", sorted(BAD_FRAMES))
def test_bad_frame_is_rejected_counted_and_the_stream_goes_on(
    served: Served, stream: RawStream, case: str
) -> None:
    stream.hello("gb1", "refused")
    assert positions(stream.batch(frame(42))) == {"gb1": 42}  # establishes the length
    served.sink.applied.clear()
    bad = BAD_FRAMES[case]
    ack = stream.batch(bad)
    reason = case.removesuffix("_inf")
    assert [(r.asset, r.sequence, r.reason) for r in ack.rejections] == [
        (bad.asset, bad.sequence, ingest_pb2.Rejection.Reason.Value(reason.upper()))
    ]
    assert ack.rejections[0].message
    assert [r.reason.value for r in served.sink.rejected] == [reason]
    assert served.sink.applied == []
    assert served.sink.committed["gb1"] == 42
    ack = stream.batch(frame(43))
    assert positions(ack) == {"gb1": 43} and not ack.rejections
    assert served.sink.applied == [("gb1", [43])]


def test_bad_frame_inside_a_batch_spares_its_neighbours(served: Served, stream: RawStream) -> None:
    stream.hello("gb1")
    ack = stream.batch(frame(42), frame(43, values=np.full(SPR, np.nan)), frame(44))
    assert served.sink.applied == [("gb1", [42, 44])]
    assert positions(ack) == {"gb1": 44}
    assert [r.sequence for r in ack.rejections] == [43]


@pytest.mark.parametrize(
    ("first", "metadata", "match"),
    [
        (ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch()), "gb1", "Hello"),
        (
            ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb1"], protocol_version=9)),
            "gb1",
            "protocol version",
        ),
        (
            ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb1"], protocol_version=1)),
            "gb2",
            ASSET_METADATA_KEY,
        ),
    ],
)
def test_malformed_exchange_ends_invalid_argument(
    served: Served, first: ingest_pb2.AgentMessage, metadata: str, match: str
) -> None:
    s = RawStream(served.target, ((ASSET_METADATA_KEY, metadata),))
    try:
        s.send(first)
        err = s.status()
        assert err.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert match in (err.details() or "")
        assert "Traceback" not in (err.details() or "")
    finally:
        s.close()


def test_second_hello_ends_invalid_argument(stream: RawStream) -> None:
    stream.hello("gb1")
    stream.send(ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb1"], protocol_version=1)))
    assert stream.status().code() is grpc.StatusCode.INVALID_ARGUMENT


def test_sink_failure_is_internal_without_traceback(
    served: Served, stream: RawStream, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(asset: str, frames: Sequence[ValidFrame]) -> int:
        raise RuntimeError("disk on fire at /secret/path")

    monkeypatch.setattr(served.sink, "apply", broken)
    stream.hello("gb1")
    stream.send(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=[frame(42)])))
    err = stream.status()
    assert err.code() is grpc.StatusCode.INTERNAL
    assert "secret" not in (err.details() or "") and "incident" in (err.details() or "")


def test_connected_gauge_goes_back_down_when_the_stream_ends(
    served: Served, stream: RawStream
) -> None:
    stream.hello("gb1")
    assert served.sink.connected == 1
    stream._out.put(None)  # half-close: the server ends the stream
    assert stream._in.get(timeout=TIMEOUT) is None
    for _ in range(100):
        if served.sink.connected == 0:
            break
        threading.Event().wait(0.05)
    assert served.sink.connected == 0


def test_stream_beyond_the_limit_is_resource_exhausted_and_health_still_answers() -> None:
    sink = FakeSink()
    server, _, port = build_grpc_server(sink, FakeAdmin(), "127.0.0.1:0", max_streams=1)
    server.start()
    first = RawStream(f"127.0.0.1:{port}")
    first.hello("gb1")
    second = RawStream(f"127.0.0.1:{port}")
    try:
        second.send(
            ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb2"], protocol_version=1))
        )
        assert second.status().code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(), timeout=TIMEOUT
            )
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
    finally:
        first.close()
        second.close()
        server.stop(0).wait(TIMEOUT)


def check_health(target: str, service: str = "") -> int:
    with grpc.insecure_channel(target) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=service), timeout=TIMEOUT
        )
    return int(reply.status)


def test_health_serving_then_not_serving_on_shutdown() -> None:
    sink = FakeSink()
    server, health, port = build_grpc_server(sink, FakeAdmin(), "127.0.0.1:0")
    server.start()
    target = f"127.0.0.1:{port}"
    channel = grpc.insecure_channel(target)
    try:
        for service in ("", "gearwatch.v1.Ingest", "gearwatch.v1.Admin"):
            assert check_health(target, service) == health_pb2.HealthCheckResponse.SERVING
        # A load balancer watches; new calls are refused once the server stops.
        watch = health_pb2_grpc.HealthStub(channel).Watch(
            health_pb2.HealthCheckRequest(), timeout=TIMEOUT
        )
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        s = RawStream(target)
        s.hello("gb1")
        done = threading.Thread(target=shutdown, args=(server, health, 5.0))
        done.start()
        assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
        # The open stream finishes the batch it is sent, then ends UNAVAILABLE.
        s.send(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=[frame(0)])))
        assert positions(s.recv().ack) == {"gb1": 0}
        assert s.status().code() is grpc.StatusCode.UNAVAILABLE
        assert sink.applied == [("gb1", [0])]
        s.close()
        watch.cancel()
        done.join(TIMEOUT)
        assert not done.is_alive()
    finally:
        channel.close()
        server.stop(0).wait(TIMEOUT)


def admin_call(target: str, method: str, request: object) -> object:
    with grpc.insecure_channel(target) as channel:
        stub = ingest_pb2_grpc.AdminStub(channel)
        return getattr(stub, method)(request, timeout=TIMEOUT)


def test_admin_status_and_relearn(served: Served) -> None:
    reply = admin_call(served.target, "Status", ingest_pb2.StatusRequest())
    assert isinstance(reply, ingest_pb2.StatusResponse)
    assert [a.asset for a in reply.assets] == ["gb1", "gb2"]
    gb1 = reply.assets[0]
    assert (gb1.has_committed, gb1.committed_sequence, gb1.revolutions) == (True, 41, 42)
    assert [(d.name, d.phase, d.threshold, d.cdd) for d in gb1.detectors] == [
        ("optimal_filter", "monitoring", 2.5, 1)
    ]
    assert not reply.assets[1].has_committed
    admin_call(served.target, "Relearn", ingest_pb2.RelearnRequest(asset="gb1"))
    assert served.admin.relearned == ["gb1"]
    with pytest.raises(grpc.RpcError) as missing:
        admin_call(served.target, "Relearn", ingest_pb2.RelearnRequest(asset="nope"))
    assert missing.value.code() is grpc.StatusCode.NOT_FOUND
    with pytest.raises(grpc.RpcError) as malformed:
        admin_call(served.target, "Relearn", ingest_pb2.RelearnRequest(asset=""))
    assert malformed.value.code() is grpc.StatusCode.INVALID_ARGUMENT


def test_keepalive_agrees_with_the_agent() -> None:
    server = dict(grpc_service.KEEPALIVE_OPTIONS)
    agent = dict(transport.KEEPALIVE_OPTIONS)
    # The server must accept the agent's pings, idle or not, or it sends GOAWAY.
    assert server["grpc.http2.min_ping_interval_without_data_ms"] <= agent["grpc.keepalive_time_ms"]
    assert server["grpc.keepalive_permit_without_calls"] == 1
    assert transport.ASSET_METADATA_KEY == ASSET_METADATA_KEY


def test_listen_failure_is_an_os_error(served: Served) -> None:
    with pytest.raises(OSError, match="cannot listen"):
        build_grpc_server(FakeSink(), FakeAdmin(), served.target)


def test_health_answers_only_for_served_names_and_keeps_no_other(served: Served) -> None:
    with grpc.insecure_channel(served.target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for i in range(40):
            name = f"{i}-" + "x" * 64 * 1024  # the attack sent 8 MiB names
            watch = stub.Watch(health_pb2.HealthCheckRequest(service=name), timeout=TIMEOUT)
            replies = list(watch)  # the call ends after one answer
            assert [r.status for r in replies] == [health_pb2.HealthCheckResponse.SERVICE_UNKNOWN]
            with pytest.raises(grpc.RpcError) as info:
                stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=TIMEOUT)
            assert info.value.code() is grpc.StatusCode.NOT_FOUND
        watch = stub.Watch(health_pb2.HealthCheckRequest(service=""), timeout=TIMEOUT)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        watch.cancel()
    assert isinstance(served.health, ServedHealth)
    assert served.health.watched <= {"", "gearwatch.v1.Ingest", "gearwatch.v1.Admin"}


def test_a_stream_without_its_hello_is_ended_and_gives_its_slot_back(
    caplog: pytest.LogCaptureFixture,
) -> None:
    sink = FakeSink()
    server, _, port = build_grpc_server(
        sink, FakeAdmin(), "127.0.0.1:0", max_streams=1, hello_timeout=0.3
    )
    server.start()
    silent = RawStream(f"127.0.0.1:{port}")
    try:
        with caplog.at_level(logging.WARNING, logger="gearwatch.server.grpc_service"):
            err = silent.status()
        assert err.code() is grpc.StatusCode.DEADLINE_EXCEEDED
        assert "no Hello within 0.3 s" in (err.details() or "")
        assert "sent no Hello within 0.3 s" in caplog.text
        agent = RawStream(f"127.0.0.1:{port}")  # the one slot is free again
        try:
            assert positions(agent.hello("gb1")) == {"gb1": None}
            threading.Event().wait(0.6)  # past the deadline: a stream that said Hello stays
            assert positions(agent.batch(frame(0))) == {"gb1": 0}
        finally:
            agent.close()
    finally:
        silent.close()
        server.stop(0).wait(TIMEOUT)


def test_the_hello_deadline_defaults_to_ten_seconds() -> None:
    assert grpc_service.DEFAULT_HELLO_TIMEOUT_SECONDS == 10.0

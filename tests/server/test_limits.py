"""Limits and overload on real loopback sockets: message size, stream count, keepalive.

Each limit is shown from the side that hits it: an agent's oversized message
is refused RESOURCE_EXHAUSTED and applies nothing; an agent beyond the stream
limit is refused before it sends anything, while health and admin calls still
answer; and the keepalive settings the agent and the server ship with keep an
idle stream open, where a mismatch of the same shape gets the agent cut off.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from gearwatch.agent import transport
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.server import grpc_service
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.frames import PROTOCOL_VERSION, Rejection, ValidFrame
from gearwatch.server.grpc_service import build_grpc_server
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

TIMEOUT = 10.0


@dataclass
class Sink:
    applied: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return dict.fromkeys(assets)

    def samples_per_rev(self, asset: str) -> int | None:
        return None

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()  # none held before a stream: the stream's own are counted

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        with self.lock:
            self.applied.extend(f.sequence for f in frames)
        return frames[-1].sequence

    def reject(self, rejection: Rejection) -> None:
        pass

    def agent_connected(self, delta: int) -> None:
        pass


class Admin:
    def relearn(self, asset: str) -> bool:
        return False

    def status(self) -> list[AssetStatusData]:
        return [AssetStatusData("gb1", None, 0)]


@dataclass
class Served:
    sink: Sink
    server: grpc.Server
    port: int

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"


def serve(**options: Any) -> Served:
    sink = Sink()
    server, _, port = build_grpc_server(sink, Admin(), "127.0.0.1:0", **options)
    server.start()
    return Served(sink, server, port)


@pytest.fixture
def small() -> Iterator[Served]:
    served = serve(max_message_bytes=4096)
    yield served
    served.server.stop(0).wait(TIMEOUT)


class Stream:
    """A hand-driven stream on its own channel: send messages, read replies within a bound."""

    def __init__(self, target: str, options: Sequence[tuple[str, Any]] = ()) -> None:
        self.channel = grpc.insecure_channel(target, options=list(options))
        self._out: queue.Queue[ingest_pb2.AgentMessage | None] = queue.Queue()
        self._in: queue.Queue[object] = queue.Queue()
        stub = ingest_pb2_grpc.IngestStub(self.channel)
        self.call = stub.Stream(iter(self._out.get, None), timeout=60)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        try:
            for message in self.call:
                self._in.put(message)
            self._in.put(None)
        except grpc.RpcError as err:
            self._in.put(err)

    def hello(self, asset: str = "gb1") -> None:
        hello = ingest_pb2.Hello(assets=[asset], protocol_version=PROTOCOL_VERSION)
        self._out.put(ingest_pb2.AgentMessage(hello=hello))

    def batch(self, *frames: ingest_pb2.Frame) -> None:
        self._out.put(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames)))

    def reply(self, timeout: float = TIMEOUT) -> ingest_pb2.ServerMessage:
        item = self._in.get(timeout=timeout)
        if isinstance(item, grpc.RpcError):
            raise item
        assert isinstance(item, ingest_pb2.ServerMessage), item
        return item

    def status(self, timeout: float = TIMEOUT) -> grpc.RpcError:
        item = self._in.get(timeout=timeout)
        assert isinstance(item, grpc.RpcError), item
        return item

    def close(self) -> None:
        self._out.put(None)
        self.channel.close()


def frame(seq: int, samples: int = 8) -> ingest_pb2.Frame:
    data = np.full(samples, float(seq), dtype="<f4")
    return ingest_pb2.Frame(
        asset="gb1",
        sequence=seq,
        samples_per_rev=samples,
        timestamp_unix_nano=1_700_000_000_000_000_000 + seq,
        samples=data.tobytes(),
    )


def health(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(), timeout=TIMEOUT
        )
    return int(reply.status)


# -- message size -----------------------------------------------------------------------


def test_message_over_the_server_limit_is_refused_and_applies_nothing(small: Served) -> None:
    s = Stream(small.target)
    try:
        s.hello()
        assert s.reply().welcome.max_message_bytes == 4096  # the agent cuts batches to this
        s.batch(frame(0))
        ack = s.reply().ack
        assert [p.committed_sequence for p in ack.committed] == [0], ack
        s.batch(frame(1, samples=2048))  # 8 KiB of samples
        assert s.status().code() is grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        s.close()
    assert small.sink.applied == [0]


def test_reply_over_the_client_limit_is_refused_by_the_client(small: Served) -> None:
    s = Stream(small.target, [("grpc.max_receive_message_length", 4)])
    try:
        s.hello()
        assert s.status().code() is grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        s.close()


def test_agent_channel_sets_both_limits_from_its_own_setting() -> None:
    client = transport.StreamClient("127.0.0.1:1", "gb1", max_message_bytes=123_456)
    options = dict(client._channel_options())
    assert options["grpc.max_send_message_length"] == 123_456
    assert options["grpc.max_receive_message_length"] == 123_456
    server = dict(grpc_service.server_options(654_321))
    assert server["grpc.max_send_message_length"] == 654_321
    assert server["grpc.max_receive_message_length"] == 654_321


def test_revolution_larger_than_the_server_limit_stops_the_agent(small: Served) -> None:
    client = transport.StreamClient(
        small.target,
        "gb1",
        connect_timeout_seconds=2.0,
        backoff=transport.Backoff(base=0.05, cap=0.1),
    )
    rows = np.ones((1, 2048))  # 8 KiB, over the server's 4096 bytes
    errors: list[BaseException] = []

    def run() -> None:
        try:
            client.run(iter([RevolutionBlock(rows, np.array([1.7e9]), 1000.0)]))
        except BaseException as exc:
            errors.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(3.0)
    stuck = thread.is_alive()
    client.abort()
    thread.join(TIMEOUT)
    assert not stuck, f"still resending after {client.result().reconnects} reconnects"
    assert errors and isinstance(errors[0], transport.TransportError)
    assert small.sink.applied == []


# -- stream count -----------------------------------------------------------------------


def test_extra_stream_is_refused_at_once_while_health_and_admin_answer() -> None:
    served = serve(max_streams=2)
    holders = [Stream(served.target) for _ in range(2)]
    extra: Stream | None = None
    try:
        for i, s in enumerate(holders):
            s.hello(f"gb{i + 1}")  # one stream per asset: each holder its own
            assert s.reply().WhichOneof("kind") == "welcome"
        # Opened only once both slots are taken (streams opened together race for them).
        # The extra agent has sent nothing at all: it is refused before its Hello.
        extra = Stream(served.target)
        error = extra.status()
        assert error.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "limit of 2 streams" in str(error.details())
        assert health(served.target) == health_pb2.HealthCheckResponse.SERVING
        with grpc.insecure_channel(served.target) as channel:
            reply = ingest_pb2_grpc.AdminStub(channel).Status(
                ingest_pb2.StatusRequest(), timeout=TIMEOUT
            )
        assert [a.asset for a in reply.assets] == ["gb1"]
        # A slot freed is a slot taken: the next agent is served.
        holders.pop().close()
        for _ in range(50):  # bounded: the server notices the closed stream quickly
            retry = Stream(served.target)
            retry.hello("gb3")
            try:
                assert retry.reply().WhichOneof("kind") == "welcome"
                break
            except grpc.RpcError as err:
                assert err.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
            finally:
                retry.close()
            threading.Event().wait(0.1)
        else:
            pytest.fail("the freed stream slot was never given to another agent")
    finally:
        for s in [*holders, *([extra] if extra else [])]:
            s.close()
        served.server.stop(0).wait(TIMEOUT)


# -- keepalive --------------------------------------------------------------------------

SCALE = 20
"""Keepalive times divided by this, so the test sees several pings in seconds.

gRPC's client sends at most about one keepalive ping a second whatever it is
set to, so the scaled agent interval (1 s) stays at or above that floor.
"""


def _scaled(options: Sequence[tuple[str, int]], **override: int) -> list[tuple[str, int]]:
    scaled = [(k, v // SCALE if k.endswith("_ms") else v) for k, v in options]
    return [(k, override.get(k.replace(".", "_"), v)) for k, v in scaled]


def _idle_stream(server_options: list[tuple[str, int]], window: float) -> object:
    """Open a stream with the agent's (scaled) keepalive; what it says after ``window`` idle."""
    saved = grpc_service.KEEPALIVE_OPTIONS
    grpc_service.KEEPALIVE_OPTIONS = tuple(server_options)
    try:
        served = serve()
    finally:
        grpc_service.KEEPALIVE_OPTIONS = saved
    s = Stream(served.target, _scaled(transport.KEEPALIVE_OPTIONS))
    try:
        s.hello()
        assert s.reply().WhichOneof("kind") == "welcome"
        try:
            return s.status(timeout=window)
        except queue.Empty:  # still open after the window: prove it still carries frames
            s.batch(frame(0))
            return s.reply()
    finally:
        s.close()
        served.server.stop(0).wait(TIMEOUT)


def test_shipped_keepalive_settings_keep_an_idle_stream_open() -> None:
    agent = dict(_scaled(transport.KEEPALIVE_OPTIONS))
    server = _scaled(grpc_service.KEEPALIVE_OPTIONS)
    assert agent["grpc.keepalive_time_ms"] == 1000
    # Long enough for five agent pings: three too-early ones would have cut it off.
    reply = _idle_stream(server, window=5.0)
    assert isinstance(reply, ingest_pb2.ServerMessage) and reply.WhichOneof("kind") == "ack"


def test_a_server_stricter_than_the_agent_cuts_it_off() -> None:
    # The control: the same shape with the server demanding twice the agent's interval.
    agent_ms = dict(_scaled(transport.KEEPALIVE_OPTIONS))["grpc.keepalive_time_ms"]
    server = _scaled(
        grpc_service.KEEPALIVE_OPTIONS,
        grpc_http2_min_ping_interval_without_data_ms=2 * agent_ms,
    )
    error = _idle_stream(server, window=TIMEOUT)
    assert isinstance(error, grpc.RpcError)
    assert error.code() is grpc.StatusCode.UNAVAILABLE
    assert "Too many pings" in str(error.details())


def test_shipped_keepalive_settings_agree() -> None:
    server = dict(grpc_service.KEEPALIVE_OPTIONS)
    agent = dict(transport.KEEPALIVE_OPTIONS)
    # gRPC's name for the server's minimum ping interval (the "recv" variant is ignored).
    allowed = server["grpc.http2.min_ping_interval_without_data_ms"]
    assert 2 * allowed <= agent["grpc.keepalive_time_ms"]  # a factor of two for clock slop
    assert server["grpc.keepalive_permit_without_calls"] == 1
    assert agent["grpc.keepalive_timeout_ms"] < agent["grpc.keepalive_time_ms"]
    assert server["grpc.keepalive_timeout_ms"] < server["grpc.keepalive_time_ms"]
    assert agent["grpc.http2.max_pings_without_data"] == 0  # a quiet source keeps pinging

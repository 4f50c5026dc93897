"""Gaps an agent reports, on a real server: counted once, committed, logged; bad ones refused."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import MAX_SEQUENCE_JUMP
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

TIMEOUT = 10.0
SPR = 1200
FULL = ingest_pb2.Gap.BUFFER_FULL


class Stream:
    """A hand-driven Ingest stream for asset ``gb``."""

    def __init__(self, port: int, asset: str = "gb") -> None:
        self.channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        self._out: queue.Queue[ingest_pb2.AgentMessage | None] = queue.Queue()
        self._in: queue.Queue[object] = queue.Queue()
        stub = ingest_pb2_grpc.IngestStub(self.channel)  # type: ignore[no-untyped-call]
        self.call = stub.Stream(iter(self._out.get, None), timeout=TIMEOUT)
        threading.Thread(target=self._read, daemon=True).start()
        hello = ingest_pb2.Hello(assets=[asset], protocol_version=ingest_pb2.PROTOCOL_VERSION_1)
        self._out.put(ingest_pb2.AgentMessage(hello=hello))
        self.welcome = self.recv().welcome

    def _read(self) -> None:
        try:
            for message in self.call:
                self._in.put(message)
        except grpc.RpcError as err:
            self._in.put(err)

    def recv(self) -> ingest_pb2.ServerMessage:
        item = self._in.get(timeout=TIMEOUT)
        if isinstance(item, grpc.RpcError):
            raise item
        assert isinstance(item, ingest_pb2.ServerMessage)
        return item

    def send(self, frames: list[ingest_pb2.Frame], gaps: list[ingest_pb2.Gap]) -> ingest_pb2.Ack:
        batch = ingest_pb2.FrameBatch(frames=frames, gaps=gaps)
        self._out.put(ingest_pb2.AgentMessage(batch=batch))
        return self.recv().ack

    def close(self) -> None:
        self._out.put(None)
        self.channel.close()


def frame(seq: int, asset: str = "gb") -> ingest_pb2.Frame:
    samples = np.sin(np.arange(SPR) * 0.3 + seq).astype("<f4")
    return ingest_pb2.Frame(
        asset=asset,
        sequence=seq,
        samples_per_rev=SPR,
        timestamp_unix_nano=1_700_000_000_000_000_000 + seq * 60_000_000,
        samples=samples.tobytes(),
    )


def gap(first: int, last: int, reason: int = FULL, asset: str = "gb") -> ingest_pb2.Gap:
    return ingest_pb2.Gap(asset=asset, first_sequence=first, last_sequence=last, reason=reason)


def committed(ack: ingest_pb2.Ack) -> int | None:
    (position,) = ack.committed
    return position.committed_sequence if position.has_committed else None


@pytest.fixture
def app(tmp_path: Path) -> Iterator[ServerApp]:
    config = load_server_config(
        None,
        {
            "grpc_listen": "127.0.0.1:0",
            "metrics_listen": "127.0.0.1:0",
            "state": tmp_path / "state.sqlite",
        },
    )
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as a:
        yield a


def dropped(app: ServerApp, reason: str = "buffer_full") -> float | None:
    registry = app._registry
    assert registry is not None
    return registry.get_sample_value(
        "gearwatch_frames_dropped_total", {"asset": "gb", "reason": reason}
    )


def test_a_gap_is_counted_logged_committed_and_lets_later_frames_through(
    app: ServerApp, caplog: pytest.LogCaptureFixture
) -> None:
    stream = Stream(app.grpc_port)
    try:
        assert committed(stream.send([frame(0), frame(1)], [])) == 1
        with caplog.at_level(logging.WARNING, logger="gearwatch.server.ingest"):
            ack = stream.send([frame(10), frame(11)], [gap(2, 9)])
        assert committed(ack) == 11 and not ack.rejections
        assert "8 revolutions lost before reaching the server (buffer_full)" in caplog.text
        assert "2 to 9" in caplog.text
        assert dropped(app) == 8
    finally:
        stream.close()
    with SqliteStateStore(app.config.state.path) as store:
        record = store.load("gb")
    assert record is not None
    assert (record.last_sequence, record.revolutions) == (11, 4)  # the gap applied nothing


def test_a_resent_or_overlapping_gap_counts_only_what_is_new(app: ServerApp) -> None:
    stream = Stream(app.grpc_port)
    try:
        stream.send([frame(0)], [])
        assert committed(stream.send([], [gap(1, 4)])) == 4  # a batch of only a gap
        assert committed(stream.send([], [gap(1, 4)])) == 4  # resent after a lost ack
        assert committed(stream.send([], [gap(3, 6)])) == 6  # overlaps: 5 and 6 are new
        assert dropped(app) == 6
    finally:
        stream.close()
    second = Stream(app.grpc_port)  # a reconnect resends it once more
    try:
        assert second.welcome.positions[0].committed_sequence == 6
        second.send([frame(7)], [gap(1, 6)])
        assert dropped(app) == 6
    finally:
        second.close()


def test_damage_has_its_own_reason(app: ServerApp) -> None:
    stream = Stream(app.grpc_port)
    try:
        stream.send([frame(2)], [gap(0, 1, ingest_pb2.Gap.BUFFER_DAMAGED)])
    finally:
        stream.close()
    assert dropped(app, "buffer_damaged") == 2
    assert dropped(app, "buffer_full") == 0  # every reason exists from the start


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (gap(5, 4), "runs backwards"),
        (gap(0, 1, asset="other"), "does not serve"),
        (gap(0, 1, reason=ingest_pb2.Gap.REASON_UNSPECIFIED), "not known"),
    ],
)
def test_a_malformed_gap_ends_the_stream_invalid_argument(
    app: ServerApp, bad: ingest_pb2.Gap, message: str
) -> None:
    stream = Stream(app.grpc_port)
    try:
        with pytest.raises(grpc.RpcError) as info:
            stream.send([frame(0)], [bad])
        assert info.value.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert message in (info.value.details() or "")
    finally:
        stream.close()
    assert not dropped(app)  # 0 from the start, or no series while the asset is only reserved


TOP = 2**63 - 1


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (gap(1, TOP), f"more than {MAX_SEQUENCE_JUMP} above"),
        (gap(1, 2**63), f"is above {TOP}"),
        (gap(2**64 - 2, 2**64 - 1), f"is above {TOP}"),
    ],
)
def test_a_gap_to_the_top_of_the_range_is_refused_and_the_asset_goes_on(
    app: ServerApp, bad: ingest_pb2.Gap, message: str
) -> None:
    stream = Stream(app.grpc_port)
    try:
        assert committed(stream.send([frame(0)], [])) == 0
        with pytest.raises(grpc.RpcError) as info:
            stream.send([], [bad])
        assert info.value.code() is grpc.StatusCode.INVALID_ARGUMENT  # never INTERNAL
        assert message in (info.value.details() or "")
    finally:
        stream.close()
    again = Stream(app.grpc_port)
    try:
        assert again.welcome.positions[0].committed_sequence == 0
        ack = again.send([frame(1)], [])
        assert committed(ack) == 1 and not ack.rejections
    finally:
        again.close()
    assert not dropped(app)  # 0 from the start, or no series while the asset is only reserved


def test_a_gap_of_the_largest_jump_is_taken(app: ServerApp) -> None:
    stream = Stream(app.grpc_port)
    try:
        stream.send([frame(0)], [])
        after = frame(1)
        after.sequence = MAX_SEQUENCE_JUMP + 1
        ack = stream.send([after], [gap(1, MAX_SEQUENCE_JUMP)])
        assert committed(ack) == MAX_SEQUENCE_JUMP + 1 and not ack.rejections
    finally:
        stream.close()


def test_a_frame_at_the_top_of_the_range_is_rejected_and_later_frames_go_on(
    app: ServerApp,
) -> None:
    stream = Stream(app.grpc_port)
    try:
        stream.send([frame(0)], [])
        top = frame(1)
        top.sequence = TOP
        ack = stream.send([top, frame(1)], [])
        assert [(r.sequence, r.reason) for r in ack.rejections] == [
            (TOP, ingest_pb2.Rejection.SEQUENCE_OUT_OF_RANGE)
        ]
        assert "more than" in ack.rejections[0].message
        assert committed(ack) == 1
        assert committed(stream.send([frame(2)], [])) == 2
    finally:
        stream.close()
    registry = app._registry
    assert registry is not None
    assert (
        registry.get_sample_value(
            "gearwatch_frames_rejected_total", {"asset": "gb", "reason": "sequence_out_of_range"}
        )
        == 1
    )

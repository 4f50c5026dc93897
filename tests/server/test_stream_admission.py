"""Stream admission against a real server on loopback (issues #13 items 3, 6, 9 and #15 items 1, 2).

A real `Ingest` with its SQLite store and `ServerMetrics`, served by
`build_grpc_server` with the admission wired to the metrics, driven by
`RawStream`s: refused streams are counted from a counter that exists at 0,
a Hello alone creates no asset, the asset caps hold (server-wide and per
identity), one asset has one live stream and every acknowledged revolution is
applied exactly once, rejections count under the caller, and no Ack exceeds
the message limit.
"""

from __future__ import annotations

import random
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.auth import AuthInterceptor
from gearwatch.server.config import AdmissionConfig, ServerConfig, StateConfig, UnknownAssets
from gearwatch.server.frames import ASSET_METADATA_KEY, RejectReason
from gearwatch.server.gaps import GAP_REASONS
from gearwatch.server.grpc_service import build_grpc_server
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import parse_pipeline
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.security_config import AuthConfig, Grant
from gearwatch.server.store import SqliteStateStore
from gearwatch.server.stream_admission import ForgettingSignals, StreamRefusal
from gearwatch.server.tokens import TokenTable, mint_token, token_digest
from gearwatch.v1 import ingest_pb2
from tests.server.test_grpc_service import RawStream, frame

DEFAULT_CAPS = AdmissionConfig()
PIPELINE = parse_pipeline({"learn_revolutions": 4, "detectors": ["kurtosis"]}, "test")


@dataclass
class Served:
    ingest: Ingest
    metrics: ServerMetrics
    store: SqliteStateStore
    server: grpc.Server
    port: int
    tokens: dict[str, str]

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def sample(self, name: str, **labels: str) -> float | None:
        return self.metrics.registry.get_sample_value(name, labels)

    def refused(self, reason: StreamRefusal) -> float | None:
        return self.sample("gearwatch_streams_refused_total", reason=reason.value)

    def exposed_assets(self) -> set[str]:
        return {
            s.labels["asset"]
            for family in self.metrics.registry.collect()
            for s in family.samples
            if "asset" in s.labels
        }

    def stream(self, asset: str, token: str | None = None) -> RawStream:
        metadata = [(ASSET_METADATA_KEY, asset)]
        if token is not None:
            metadata.append(("authorization", f"Bearer {self.tokens[token]}"))
        return RawStream(self.target, tuple(metadata))


def _serve(
    tmp_path: Path,
    *,
    configured: tuple[str, ...] = (),
    unknown: UnknownAssets = UnknownAssets.ACCEPT,
    admission: AdmissionConfig = DEFAULT_CAPS,
    grants: dict[str, tuple[str, ...]] | None = None,
    max_message_bytes: int = 16 * 1024 * 1024,
) -> Served:
    config = ServerConfig(
        state=StateConfig(tmp_path / "state.sqlite"),
        default_pipeline=PIPELINE,
        unknown_assets=unknown,
        assets={a: PIPELINE for a in configured},
        admission=admission,
    )
    store = SqliteStateStore(config.state.path, exclusive=True)
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    ingest = Ingest(config, store, metrics, PluginHost())
    tokens: dict[str, str] = {}
    interceptors = []
    if grants is not None:
        entries = []
        for identity, patterns in grants.items():
            tokens[identity] = mint_token()
            entries.append((token_digest(tokens[identity]), Grant(identity, patterns)))
        interceptors.append(AuthInterceptor(AuthConfig(tokens=TokenTable(entries))))
    server, _, port = build_grpc_server(
        ingest,
        ingest,
        "127.0.0.1:0",
        max_workers=16,
        max_message_bytes=max_message_bytes,
        interceptors=interceptors,
        admission=admission,
        signals=ForgettingSignals(metrics, ingest.forget_uncommitted),
    )
    server.start()
    return Served(ingest, metrics, store, server, port, tokens)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    s = _serve(tmp_path, configured=("gb1",))
    yield s
    _stop(s)


def _stop(s: Served) -> None:
    s.server.stop(0).wait(10)
    s.ingest.close()
    s.store.close()


def _hello_fails(stream: RawStream, *assets: str) -> grpc.RpcError:
    stream.send(ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=assets, protocol_version=1)))
    return stream.status()


# -- #15.1: refused streams exist at 0 and count -------------------------------------------


def test_every_refusal_reason_exists_at_zero_from_the_start(served: Served) -> None:
    for reason in StreamRefusal:
        assert served.refused(reason) == 0.0, reason


def test_a_refused_unknown_asset_is_counted(tmp_path: Path) -> None:
    s = _serve(tmp_path, configured=("gb1",), unknown=UnknownAssets.REFUSE)
    try:
        stream = s.stream("gb-typo")
        welcome = stream.hello("gb-typo")
        assert list(welcome.refused_assets) == ["gb-typo"]
        stream.close()
        assert s.refused(StreamRefusal.UNKNOWN_ASSET) == 1.0
        assert "gb-typo" not in s.exposed_assets()
    finally:
        _stop(s)


def test_a_bad_hello_is_counted(served: Served) -> None:
    stream = served.stream("gb1")
    error = _hello_fails(stream, "gb1", "gb1")  # an asset twice
    assert error.code() is grpc.StatusCode.INVALID_ARGUMENT
    stream.close()
    assert served.refused(StreamRefusal.BAD_HELLO) == 1.0


def test_unauthenticated_and_denied_streams_are_counted(tmp_path: Path) -> None:
    s = _serve(tmp_path, grants={"edge": ("mine",)})
    try:
        anonymous = s.stream("mine")
        assert _hello_fails(anonymous, "mine").code() is grpc.StatusCode.UNAUTHENTICATED
        anonymous.close()
        denied = s.stream("mine", token="edge")
        assert _hello_fails(denied, "mine", "gb1").code() is grpc.StatusCode.PERMISSION_DENIED
        denied.close()
        assert s.refused(StreamRefusal.UNAUTHENTICATED) == 1.0
        assert s.refused(StreamRefusal.PERMISSION_DENIED) == 1.0
    finally:
        _stop(s)


# -- #15.2: known label sets at 0, per-asset connection --------------------------------------


def test_a_served_asset_has_every_reason_at_zero_and_its_connection(served: Served) -> None:
    for reason in RejectReason:
        assert served.sample("gearwatch_frames_rejected_total", asset="gb1", reason=reason) == 0
    for reason in GAP_REASONS.values():
        assert served.sample("gearwatch_frames_dropped_total", asset="gb1", reason=reason) == 0
    assert served.sample("gearwatch_asset_connected", asset="gb1") == 0
    stream = served.stream("gb1")
    stream.hello("gb1")
    assert served.sample("gearwatch_asset_connected", asset="gb1") == 1
    stream.close()
    for _ in range(100):  # the server sees the close shortly
        if served.sample("gearwatch_asset_connected", asset="gb1") == 0:
            break
        threading.Event().wait(0.05)
    assert served.sample("gearwatch_asset_connected", asset="gb1") == 0


# -- #13.3: a Hello creates nothing; the caps ---------------------------------------------


def test_a_hello_alone_creates_no_asset_a_valid_frame_does(served: Served) -> None:
    stream = served.stream("new-1")
    stream.hello("new-1")
    stream.batch(frame(0, "new-1", np.full(8, np.nan)))  # rejected: still nothing
    assert "new-1" not in served.exposed_assets()
    assert served.sample("gearwatch_assets") == 1.0
    ack = stream.batch(frame(1, "new-1"))
    assert not ack.rejections
    assert "new-1" in served.exposed_assets()
    assert served.sample("gearwatch_assets") == 2.0
    stream.close()


def test_hellos_alone_never_fill_the_metrics(served: Served) -> None:
    for i in range(20):
        stream = served.stream(f"ghost-{i}")
        stream.hello(f"ghost-{i}")
        stream.close()
    assert served.exposed_assets() == {"gb1"}
    assert served.sample("gearwatch_assets") == 1.0
    # Nor the server's memory: each Hello loaded a pipeline, let go at its stream's end.
    for _ in range(100):
        if {row.asset for row in served.ingest.status()} <= {"gb1"}:
            break
        threading.Event().wait(0.05)
    assert {row.asset for row in served.ingest.status()} <= {"gb1"}


def test_the_server_asset_cap_refuses_new_assets_with_the_number(tmp_path: Path) -> None:
    s = _serve(tmp_path, configured=("gb1",), admission=AdmissionConfig(3, 3))
    try:
        held = []
        for asset in ("a1", "a2"):  # reserved by open streams: they count
            held.append(s.stream(asset))
            held[-1].hello(asset)
        extra = s.stream("a3")
        error = _hello_fails(extra, "a3")
        assert error.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "limit of 3 assets" in str(error.details())
        assert s.refused(StreamRefusal.TOO_MANY_ASSETS) == 1.0
        again = s.stream("gb1")  # an existing asset always gets in
        again.hello("gb1")
        # A reservation that created nothing is given back when its stream ends.
        held.pop().close()
        for _ in range(100):
            retry = s.stream("a3")
            try:
                retry.hello("a3")
                break
            except grpc.RpcError as err:
                assert err.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
            finally:
                retry.close()
            threading.Event().wait(0.05)
        else:
            pytest.fail("the freed reservation was never given to another asset")
        for stream in [*held, again, extra]:
            stream.close()
    finally:
        _stop(s)


def test_an_identity_with_a_pattern_grant_creates_at_most_its_cap(tmp_path: Path) -> None:
    s = _serve(tmp_path, admission=AdmissionConfig(1000, 2), grants={"line2": ("line-2-*",)})
    try:
        streams = []
        for i in range(2):
            stream = s.stream(f"line-2-{i}", token="line2")
            stream.hello(f"line-2-{i}")
            assert not stream.batch(frame(0, f"line-2-{i}")).rejections  # created
            streams.append(stream)
            stream.close()
        extra = s.stream("line-2-99", token="line2")
        error = _hello_fails(extra, "line-2-99")
        assert error.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "at most 2 assets" in str(error.details())
        assert s.refused(StreamRefusal.IDENTITY_ASSET_LIMIT) == 1.0
        assert "line-2-99" not in s.exposed_assets()
        extra.close()
    finally:
        _stop(s)


# -- #13.6: one live stream per asset -----------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_two_streams_for_one_asset_every_ack_applied_once(served: Served, seed: int) -> None:
    rng = random.Random(seed)
    first, second = served.stream("gb1"), served.stream("gb1")
    first.hello("gb1")
    error = _hello_fails(second, "gb1")
    assert error.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "already has a live stream" in str(error.details())
    assert served.refused(StreamRefusal.ASSET_STREAMING) == 1.0
    second.close()
    acked = -1
    sequence = 0
    for _ in range(rng.randint(2, 6)):
        size = rng.randint(1, 5)
        ack = first.batch(*(frame(sequence + i, "gb1") for i in range(size)))
        sequence += size
        acked = max([acked, *(p.committed_sequence for p in ack.committed)])
    first.close()
    # The other agent gets in once the first stream is over, told the committed position.
    for _ in range(100):
        third = served.stream("gb1")
        try:
            welcome = third.hello("gb1")
            break
        except grpc.RpcError as err:
            assert err.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
            third.close()
        threading.Event().wait(0.05)
    else:
        pytest.fail("the asset was never released")
    assert welcome.positions[0].committed_sequence == acked
    third.close()
    (row,) = [r for r in served.ingest.status() if r.asset == "gb1"]
    assert row.committed_sequence == acked
    assert row.revolutions == sequence == acked + 1  # every acknowledged one applied, once


# -- #13.9: rejections under the caller; a bounded Ack ---------------------------------------


def test_a_token_for_mine_cannot_raise_another_assets_rejections(tmp_path: Path) -> None:
    s = _serve(tmp_path, configured=("mine", "gb1"), grants={"edge": ("mine",)})
    try:
        stream = s.stream("mine", token="edge")
        stream.hello("mine")
        ack = stream.batch(*(frame(i, "gb1") for i in range(50)))
        assert {r.reason for r in ack.rejections} == {ingest_pb2.Rejection.ASSET_NOT_IN_HELLO}
        stream.close()
        gb1 = s.sample("gearwatch_frames_rejected_total", asset="gb1", reason="asset_not_in_hello")
        mine = s.sample(
            "gearwatch_frames_rejected_total", asset="mine", reason="asset_not_in_hello"
        )
        assert (gb1, mine) == (0.0, 50.0)
    finally:
        _stop(s)


def _tiny_frames(count: int, start: int) -> list[ingest_pb2.Frame]:
    """Frames rejected with a long message each (a clock before 2000), a few bytes on the wire."""
    return [ingest_pb2.Frame(asset="gb1", sequence=start + i) for i in range(count)]


@pytest.mark.parametrize("count", [200, 600, 1_100])
def test_the_ack_of_a_batch_of_rejections_always_fits_the_limit(tmp_path: Path, count: int) -> None:
    limit = 16 * 1024
    s = _serve(tmp_path, configured=("gb1",), max_message_bytes=limit)
    try:
        stream = s.stream("gb1")
        stream.hello("gb1")
        good = frame(count + 1, "gb1")
        batch = ingest_pb2.FrameBatch(frames=[*_tiny_frames(count, 0), good])
        assert batch.ByteSize() < limit
        stream.send(ingest_pb2.AgentMessage(batch=batch))
        reply = stream.recv()
        assert reply.ByteSize() <= limit
        assert len(reply.ack.rejections) == count  # every rejected frame is named
        assert [p.committed_sequence for p in reply.ack.committed] == [count + 1]
        stream.close()
    finally:
        _stop(s)


def test_a_batch_whose_ack_cannot_fit_is_refused_before_anything_applies(tmp_path: Path) -> None:
    limit = 16 * 1024
    s = _serve(tmp_path, configured=("gb1",), max_message_bytes=limit)
    try:
        stream = s.stream("gb1")
        stream.hello("gb1")
        # Empty frames: 2 bytes each on the wire, 4 as bare rejections.
        frames = [ingest_pb2.Frame() for _ in range(7_000)]
        batch = ingest_pb2.FrameBatch(frames=[frame(0, "gb1"), *frames])
        assert batch.ByteSize() < limit
        stream.send(ingest_pb2.AgentMessage(batch=batch))
        error = stream.status()
        assert error.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert "could need an Ack" in str(error.details())
        stream.close()
        (row,) = [r for r in s.ingest.status() if r.asset == "gb1"]
        assert row.committed_sequence is None  # the valid frame of it was not applied
    finally:
        _stop(s)

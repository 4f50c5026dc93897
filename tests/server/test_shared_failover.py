"""Two servers on one PostgreSQL database: an asset's stream moves, its state follows, fenced.

Real parts throughout: a throwaway PostgreSQL cluster
(`tests.server.postgres_cluster`; skipped without PostgreSQL, a failure
under ``CI=true``), two `ServerApp` replicas on the same database, real
gRPC streams over loopback, ``/metrics`` scraped over HTTP.

An asset learns on replica A; its stream then moves to B while A's is still
open (what HAProxy does when A is marked down but A is not dead). B acquires
the asset and continues from A's committed state: the same S_d, the same
learned counts, no learning again. A's next commit is refused by the fence
(``ownership_lost``): its stream ends ``UNAVAILABLE``, the refusal is
counted, and A drops the asset, exporting only its flat life revolutions
(no last-revolution time, S_d or C_dd of an asset it no longer serves). At
the end every revolution sent was committed exactly once.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.plugins.detector import Phase
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store_select import open_store
from gearwatch.v1 import ingest_pb2
from tests.server.postgres_cluster import postgres_cluster, postgres_url
from tests.server.running import Samples, scrape
from tests.server.test_grpc_service import RawStream

__all__ = ["postgres_cluster", "postgres_url"]  # fixtures

LEARN = 20
PIPELINE = PipelineConfig(
    (
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("kurtosis", "kurtosis"),
    ),
    learn_revolutions=LEARN,
)
BATCH = 8
ASSET = "gb"


class Revolutions:
    """A gearbox's revolutions as frames, numbered from 0 (one seed, one recording)."""

    def __init__(self, seed: int, count: int) -> None:
        model = GearboxModel(spall_onset_day=None)
        self.rows = GearboxSimulator(model, seed=seed).revolutions(count, 1.0)
        self.spr = self.rows.shape[1]

    def frames(self, first: int, count: int) -> list[ingest_pb2.Frame]:
        return [
            ingest_pb2.Frame(
                asset=ASSET,
                sequence=seq,
                samples_per_rev=self.spr,
                speed_rpm=1000.0,
                timestamp_unix_nano=1_700_000_000_000_000_000 + seq * 60_000_000,
                samples=self.rows[seq].astype("<f4").tobytes(),
            )
            for seq in range(first, first + count)
        ]


def _replica(url: str) -> ServerApp:
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": url}
    )
    config = dataclasses.replace(config, default_pipeline=PIPELINE)
    return ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False))


@pytest.fixture
def replicas(
    postgres_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[ServerApp, ServerApp, str]]:
    """Replicas A and B on one fresh database (their audit trails in the test's folder)."""
    monkeypatch.chdir(tmp_path)
    a, b = _replica(postgres_url).start(), _replica(postgres_url).start()
    try:
        yield a, b, postgres_url
    finally:
        a.stop(grace=0.0)
        b.stop(grace=0.0)


def _stream(app: ServerApp) -> RawStream:
    return RawStream(f"127.0.0.1:{app.grpc_port}", ((ASSET_METADATA_KEY, ASSET),))


def _position(message: ingest_pb2.Welcome | ingest_pb2.Ack) -> int | None:
    """The asset's committed position in a Welcome or an Ack."""
    listed = message.positions if isinstance(message, ingest_pb2.Welcome) else message.committed
    (position,) = [p for p in listed if p.asset == ASSET]
    return position.committed_sequence if position.has_committed else None


def _send(stream: RawStream, revolutions: Revolutions, first: int, count: int) -> int | None:
    """Send ``count`` revolutions from ``first`` in batches; the last committed position."""
    position = None
    for start in range(first, first + count, BATCH):
        ack = stream.batch(*revolutions.frames(start, min(BATCH, first + count - start)))
        assert not ack.rejections, ack.rejections
        position = _position(ack)
    return position


def _detectors(app: ServerApp) -> dict[str, tuple[str, float]]:
    """The asset's detectors on ``app``: phase and S_d (its status; empty if not served)."""
    assert app.ingest is not None
    rows = [r for r in app.ingest.status() if r.asset == ASSET]
    return {d.name: (d.phase, d.threshold) for row in rows for d in row.detectors}


def _learned(url: str) -> dict[str, tuple[Phase, int]]:
    """Each detector's committed phase and learned count, read from the database."""
    with closing(open_store(url, exclusive=False)) as store:
        record = store.load(ASSET)
    assert record is not None and record.state is not None
    return {s.name: (s.phase, s.learned) for s in record.state.slots}


def _of_asset(samples: Samples) -> dict[str, float]:
    """The scrape's samples of the asset, by family and labels."""
    return {
        f"{name}{dict(labels)}": value
        for (name, labels), value in samples.items()
        if dict(labels).get("asset") == ASSET
    }


@pytest.mark.parametrize("seed", [3, 11, 29])
def test_a_moved_stream_continues_from_the_committed_state_and_the_old_owner_is_fenced(
    replicas: tuple[ServerApp, ServerApp, str], seed: int
) -> None:
    a, b, url = replicas
    rng = np.random.default_rng(seed)
    on_a = int(rng.integers(2 * LEARN, 4 * LEARN))  # learned, monitoring
    revolutions = Revolutions(seed, on_a + 3 * BATCH + 40)
    stream_a = _stream(a)
    stream_b: RawStream | None = None
    try:
        assert _position(stream_a.hello(ASSET)) is None
        assert _send(stream_a, revolutions, 0, on_a) == on_a - 1
        on_a_detectors = _detectors(a)
        assert {phase for phase, _ in on_a_detectors.values()} == {Phase.MONITORING.value}
        learned_on_a = _learned(url)

        # The stream moves to B while A's is still open: B acquires and loads what A committed.
        stream_b = _stream(b)
        assert _position(stream_b.hello(ASSET)) == on_a - 1
        assert _detectors(b) == on_a_detectors  # S_d identical, before B processed anything

        # A's next batch is refused by the fence: UNAVAILABLE with the reason, counted, dropped.
        stream_a.send(
            ingest_pb2.AgentMessage(
                batch=ingest_pb2.FrameBatch(frames=revolutions.frames(on_a, BATCH))
            )
        )
        ended = stream_a.status()
        assert ended.code() is grpc.StatusCode.UNAVAILABLE
        assert "ownership_lost" in (ended.details() or "")
        samples_a = scrape(a)
        assert samples_a[("gearwatch_store_errors_total", (("reason", "ownership_lost"),))] == 1
        assert _detectors(a) == {}
        # Nothing stale of the asset on A: its life revolutions only, flat at what A committed.
        assert _of_asset(samples_a) == {f"gearwatch_revolutions_total{{'asset': '{ASSET}'}}": on_a}

        # B continues: the same S_d after its own revolutions, learning not repeated.
        more = int(rng.integers(2, 6)) * BATCH
        assert _send(stream_b, revolutions, on_a, more) == on_a + more - 1
        assert _detectors(b) == on_a_detectors
        learned_on_b = _learned(url)
        assert learned_on_b == learned_on_a
        samples_b = scrape(b)
        assert samples_b[("gearwatch_store_errors_total", (("reason", "ownership_lost"),))] == 0
        assert samples_b[("gearwatch_revolutions_total", (("asset", ASSET),))] == on_a + more
        # A still shows only the flat counter, not B's progress nor any time of its own.
        assert _of_asset(scrape(a)) == {f"gearwatch_revolutions_total{{'asset': '{ASSET}'}}": on_a}
    finally:
        stream_a.close()
        if stream_b is not None:
            stream_b.close()
    with closing(open_store(url, exclusive=False)) as store:
        record = store.load(ASSET)
    assert record is not None
    # Every revolution sent and acknowledged was committed once: none of A's refused batch.
    assert (record.last_sequence, record.revolutions) == (on_a + more - 1, on_a + more)


@pytest.mark.parametrize("seed", [5, 17])
def test_an_ended_stream_lets_the_asset_go_and_its_next_stream_loads_it_fresh(
    replicas: tuple[ServerApp, ServerApp, str], seed: int
) -> None:
    a, b, url = replicas
    rng = np.random.default_rng(seed)
    first = int(rng.integers(LEARN + 1, 3 * LEARN))
    second = int(rng.integers(1, 4)) * BATCH
    revolutions = Revolutions(seed, first + second + BATCH)
    stream = _stream(a)
    stream.hello(ASSET)
    _send(stream, revolutions, 0, first)
    stream.close()
    _wait_for(lambda: not _detectors(a), "A lets the asset go when its stream ends")
    assert _of_asset(scrape(a)) == {f"gearwatch_revolutions_total{{'asset': '{ASSET}'}}": first}

    stream = _stream(b)  # B takes it, adds revolutions, ends
    assert _position(stream.hello(ASSET)) == first - 1
    _send(stream, revolutions, first, second)
    stream.close()
    _wait_for(lambda: not _detectors(b), "B lets the asset go when its stream ends")

    stream = _stream(a)  # back on A: what B committed, not what A knew
    try:
        assert _position(stream.hello(ASSET)) == first + second - 1
        assert _send(stream, revolutions, first + second, BATCH) == first + second + BATCH - 1
        samples = scrape(a)
        assert samples[("gearwatch_revolutions_total", (("asset", ASSET),))] == (
            first + second + BATCH
        )
        assert ("gearwatch_last_revolution_timestamp_seconds", (("asset", ASSET),)) in samples
    finally:
        stream.close()
    with closing(open_store(url, exclusive=False)) as store:
        record = store.load(ASSET)
    assert record is not None
    assert (record.last_sequence, record.revolutions) == (
        first + second + BATCH - 1,
        first + second + BATCH,
    )


def test_a_replica_preloads_nothing_and_serves_only_what_it_streams(
    replicas: tuple[ServerApp, ServerApp, str],
) -> None:
    a, b, url = replicas
    revolutions = Revolutions(1, BATCH)
    stream = _stream(a)
    stream.hello(ASSET)
    _send(stream, revolutions, 0, BATCH)
    try:
        fresh = _replica(url).start()  # a replica started now: nothing of the fleet in it
        try:
            assert fresh.ingest is not None and fresh.ingest.status() == []
            assert _of_asset(scrape(fresh)) == {}
        finally:
            fresh.stop(grace=0.0)
        assert _of_asset(scrape(b)) == {}
    finally:
        stream.close()


def _wait_for(condition: Callable[[], bool], what: str, timeout: float = 10.0) -> None:
    """Poll ``condition`` (a stream's end is handled on the server's pool, after the call)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.02)

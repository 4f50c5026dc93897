"""The evidence ring: its bounds, the TSA detectors' evidence, and Admin.Evidence over real gRPC."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.plugins.gear import SynchronousAverager
from gearwatch.plugins.gear_detectors import GearHealthDetector
from gearwatch.plugins.gear_detectors.indicators import Fm4Detector, Na4Detector
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.evidence import EvidenceStore, decode_records, encode_record, plain
from gearwatch.server.pipeline import DetectorSlot, Scored
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.test_grpc_service import RawStream, frame

TIMEOUT = 10.0

# -- the ring's bounds, on a stand-in pipeline ------------------------------------------------


class Flagging:
    """A detector stand-in whose evidence is ``size`` floats (or raises, if ``size`` < 0)."""

    phase = Phase.MONITORING

    def __init__(self, size: int = 100) -> None:
        self.size = size
        self.calls = 0

    def evidence(self) -> dict[str, Any]:
        self.calls += 1
        if self.size < 0:
            raise RuntimeError("no evidence today")
        return {"kind": "test", "values": np.linspace(0.0, 1.0, self.size)}


def _pipeline(detector: object, revolutions: int) -> Any:
    slot = DetectorSlot("d", "fake", detector, 1)  # type: ignore[arg-type]
    return SimpleNamespace(slots=[slot], revolutions=revolutions)


def _results(rows: int, *, cdd: int = 1, phase: Phase = Phase.MONITORING) -> DetectorResults:
    score = np.linspace(2.0, 3.0, rows)
    return DetectorResults(
        phase=phase,
        score=score,
        threshold=1.5,
        cdd=np.full(rows, cdd, dtype=np.int8),
        extras={"x": score * 10},
        severity=score / 1.5,
    )


def _feed(store: EvidenceStore, detector: object, blocks: int, rows: int = 1) -> None:
    for b in range(blocks):
        scored = [Scored("d", b * rows, _results(rows))]
        store.observe("gb", _pipeline(detector, (b + 1) * rows), scored)


def _decoded(store: EvidenceStore) -> tuple[dict[str, Any], list[dict[str, Any]], list[Any]]:
    records = decode_records(store.records("gb"))
    flags = [r for r in records if r["type"] == "flag"]
    trends = [r for r in records if r["type"] == "trend"]
    assert records[0]["type"] == "summary"
    return records[0], flags, trends


def test_the_ring_keeps_at_most_max_records_the_most_recent() -> None:
    store = EvidenceStore(capture_every=1, max_records=5)
    _feed(store, Flagging(), 40)
    summary, flags, _ = _decoded(store)
    assert [f["revolution"] for f in flags] == [35, 36, 37, 38, 39]
    assert summary["records"] == 5 and summary["captured"] == 40 and summary["evicted"] == 35


def test_the_ring_keeps_at_most_max_bytes_and_counts_them() -> None:
    store = EvidenceStore(capture_every=1, max_bytes=20_000, max_record_bytes=8_000)
    _feed(store, Flagging(size=400), 30)  # about 3-4 kB a record
    summary, flags, _ = _decoded(store)
    kept = [r for r in store.records("gb") if json.loads(r)["type"] == "flag"]
    assert sum(map(len, kept)) == summary["bytes"] <= 20_000
    assert 2 <= len(flags) < 30 and summary["evicted"] == 30 - len(flags)
    assert flags[-1]["revolution"] == 29 and flags[-1]["evidence"]["kind"] == "test"


def test_a_record_over_the_record_limit_keeps_its_header_without_the_payload() -> None:
    store = EvidenceStore(capture_every=1, max_record_bytes=4_000)
    _feed(store, Flagging(size=5_000), 3)
    summary, flags, _ = _decoded(store)
    assert summary["reduced"] == 3 and len(flags) == 3
    assert all(f["evidence"] is None and "record limit" in f["evidence_omitted"] for f in flags)
    assert flags[0]["score"] == 2.0 and flags[0]["threshold"] == 1.5
    assert all(len(r) <= 4_000 for r in store.records("gb")[1:4])


def test_rate_limit_one_record_per_capture_every_revolutions() -> None:
    detector = Flagging()
    store = EvidenceStore(capture_every=10)
    _feed(store, detector, 100)  # every revolution flagged, one per block
    summary, flags, _ = _decoded(store)
    assert [f["revolution"] for f in flags] == list(range(0, 100, 10))
    assert detector.calls == 10  # evidence() is not even asked for the others
    assert summary["flagged"] == 100 and summary["rate_limited"] == 90


def test_within_a_block_the_last_flagged_revolution_is_kept() -> None:
    store = EvidenceStore(capture_every=100)
    _feed(store, Flagging(), 1, rows=16)
    _, flags, _ = _decoded(store)
    assert [f["revolution"] for f in flags] == [15]
    assert flags[0]["evidence_revolution"] == 15 and flags[0]["extras"]["x"] == 30.0


def test_learning_and_unflagged_rows_are_not_captured_but_trended() -> None:
    store = EvidenceStore(capture_every=1, trend_every=4)
    pipeline = _pipeline(Flagging(), 40)
    store.observe(
        "gb",
        pipeline,
        [
            Scored("d", 0, _results(20, cdd=0, phase=Phase.LEARNING)),
            Scored("d", 20, _results(20, cdd=0)),
        ],
    )
    summary, flags, trends = _decoded(store)
    assert flags == [] and summary["flagged"] == 0
    (trend,) = trends
    assert trend["revolution"] == list(range(0, 40, 4))
    assert trend["learning"] == [True] * 5 + [False] * 5
    assert trend["threshold"] == [1.5] * 10 and set(trend["extras"]) == {"x"}


def test_the_trend_is_bounded_and_spans_everything_seen() -> None:
    store = EvidenceStore(capture_every=1000, trend_every=1, trend_points=16)
    _feed(store, Flagging(), 50, rows=20)  # 1,000 revolutions
    _, _, (trend,) = _decoded(store)
    assert len(trend["revolution"]) <= 16
    assert trend["revolution"][0] == 0 and trend["revolution"][-1] >= 1000 - trend["every"]
    assert trend["every"] == 64  # 1 → 2 → … doubled at each halving
    assert np.all(np.diff(trend["revolution"]) == trend["every"])


def test_a_failing_evidence_is_counted_and_the_header_kept() -> None:
    store = EvidenceStore(capture_every=1)
    _feed(store, Flagging(size=-1), 2)
    summary, flags, _ = _decoded(store)
    assert summary["failed"] == 2 and len(flags) == 2
    assert flags[0]["evidence"] is None and "RuntimeError" in flags[0]["evidence_omitted"]


def test_a_detector_without_evidence_gives_the_score_alone() -> None:
    store = EvidenceStore(capture_every=1)
    _feed(store, SimpleNamespace(phase=Phase.MONITORING), 1)
    summary, (flag,), _ = _decoded(store)
    assert flag["evidence"] is None and flag["evidence_omitted"] is None
    assert flag["severity"] == pytest.approx(2.0 / 1.5) and summary["failed"] == 0


def test_sequences_and_timestamps_map_to_the_block_frames() -> None:
    store = EvidenceStore(capture_every=1)
    frames = [SimpleNamespace(sequence=100 + i, timestamp=1.7e9 + i) for i in range(4)]
    store.observe("gb", _pipeline(Flagging(), 14), [Scored("d", 10, _results(4))], frames)
    _, (flag,), _ = _decoded(store)
    assert (flag["revolution"], flag["sequence"], flag["timestamp"]) == (13, 103, 1.7e9 + 3)


def test_an_unknown_asset_has_an_empty_summary() -> None:
    records = decode_records(EvidenceStore().records("nobody"))
    assert [r["type"] for r in records] == ["summary"] and records[0]["records"] == 0


def test_plain_rounds_arrays_and_refuses_what_json_cannot_hold() -> None:
    out = plain({"a": np.array([1.0, 1e-9, np.inf]), "n": [1, 2], "f": (0.5, np.float32(2))})
    assert out == {"a": [1.0, 0.0, None], "n": [1, 2], "f": [0.5, 2.0]}
    encode_record(out)
    with pytest.raises(TypeError):
        plain({"x": object()})


_PARTS = {
    "gearwatch.server.evidence_json": (
        "SIGNIFICANT_DIGITS",
        "decode_records",
        "encode_record",
        "plain",
    ),
    "gearwatch.server.evidence_records": (
        "FLEET_BYTES",
        "MAX_BYTES",
        "MAX_RECORDS",
        "MAX_RECORD_BYTES",
    ),
    "gearwatch.server.evidence_trend": (
        "FIRST_TREND_POINTS",
        "FLEET_TREND_BYTES",
        "MAX_TREND_EXTRAS",
        "MIN_TREND_POINTS",
        "TREND_EVERY",
        "TREND_POINTS",
    ),
}
"""Each part of the store, and the names `gearwatch.server.evidence` keeps exporting for it."""


@pytest.mark.parametrize("part", sorted(_PARTS))
def test_each_part_of_the_store_imports_alone_and_keeps_its_old_names(part: str) -> None:
    """A fresh interpreter imports the part first (no cycle with the store); the names are one.

    The offline collector, the status page, ``gearwatch inspect`` and the
    benchmarks import these names from `gearwatch.server.evidence`.
    """
    code = (
        f"import {part} as part\n"
        "import gearwatch.server.evidence as evidence\n"
        f"names = {_PARTS[part]!r}\n"
        "assert all(getattr(evidence, n) is getattr(part, n) for n in names)\n"
        "assert set(names) <= set(evidence.__all__) and set(names) <= set(part.__all__)\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert (done.returncode, done.stdout.strip()) == (0, "ok"), done.stderr


# -- the TSA detectors' evidence ------------------------------------------------------------


def _revolutions(count: int, day: float, seed: int = 0) -> np.ndarray:
    return GearboxSimulator(GearboxModel(), seed=seed).revolutions(count, day)


@pytest.mark.parametrize(
    "make",
    [lambda: GearHealthDetector(teeth=20), lambda: Fm4Detector(teeth=20), Na4Detector],
    ids=["gear_health", "fm4", "na4"],
)
def test_the_evidence_tsa_is_the_averagers(make: Any) -> None:
    detector = make()
    data = _revolutions(100, 7.0)
    averager = SynchronousAverager(window=detector.window, samples_per_rev=1200)
    detector.learn(data[:60])
    detector.finish_learning()
    for block in (data[60:67], data[67:100]):
        detector.score(block)
    # In monitoring (hop = window = 16) the stream averages in blocks and keeps only the TSA of
    # its last computation point, the one the indicator values were computed on: revolution 96
    # (points at 16, 32, ...), not the sliding TSA at revolution 100. It is bit for bit the
    # sliding averager's TSA there, as the step is a multiple of the window.
    last_point = detector.window + (100 - detector.window) // detector.hop * detector.hop
    expected = averager.update(data[:last_point])[-1]
    evidence = detector.evidence()
    np.testing.assert_array_equal(evidence["tsa"], expected)
    assert evidence["kind"] == "tsa" and evidence["revolutions_averaged"] == detector.window
    assert len(evidence["orders"]) == 601 and evidence["decimation"] == 1
    encode_record(plain(evidence))  # JSON as it stands
    # Evidence is memory-only: the TSA it shows is not committed with every batch, so a
    # restored detector has none until its next computation point, and then the same one.
    restored = make()
    restored.restore_state(json.loads(json.dumps(detector.save_state())))
    assert restored.evidence() is None
    more = _revolutions(120, 7.0)[100:]
    detector.score(more)
    restored.score(more)
    averager.update(data[last_point:100])
    following = averager.update(more[: last_point + detector.hop - 100])[-1]
    np.testing.assert_array_equal(restored.evidence()["tsa"], following)
    np.testing.assert_array_equal(restored.evidence()["tsa"], detector.evidence()["tsa"])


def test_gear_health_evidence_says_which_indicator_moved() -> None:
    detector = GearHealthDetector(teeth=20)
    detector.learn(_revolutions(60, 1.0))
    detector.finish_learning()
    detector.score(_revolutions(40, 10.0, seed=3))
    evidence = detector.evidence()
    assert evidence["mesh_orders"][:3] == [20, 40, 60]
    assert evidence["sideband_orders"][:4] == [19, 21, 39, 41]
    assert set(evidence["z"]) == set(detector.indicators) == set(evidence["healthy"])
    moved = max(evidence["z"], key=lambda n: abs(evidence["z"][n]))
    assert moved in {"fm4", "m6a", "residual_kurtosis", "energy_ratio"}


def test_no_evidence_before_the_first_revolution() -> None:
    assert GearHealthDetector(teeth=20).evidence() is None


# -- a real server over real gRPC -------------------------------------------------------------

FAULTY = "gearbox-faulty"


def _config(state: Path) -> Any:
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    pipeline = PipelineConfig(
        detectors=(
            DetectorSpec("gear_health", "gear_health", {"teeth": 20}),
            DetectorSpec("fm4", "fm4", {"teeth": 20}),
        ),
        learn_revolutions=50,
    )
    return dataclasses.replace(config, default_pipeline=pipeline)


@contextmanager
def faulty_server(state: Path, *, days: int = 12, per_day: int = 50) -> Iterator[ServerApp]:
    """A running server that has taken a simulated gearbox's life, spalled from day 6."""
    app = ServerApp(_config(state), registry=CollectorRegistry(), host=PluginHost(autoload=False))
    with app:
        stream = RawStream(f"127.0.0.1:{app.grpc_port}")
        try:
            stream.hello(FAULTY)
            sim = GearboxSimulator(GearboxModel(), seed=0)
            seq = 0
            for day in range(1, days + 1):
                revolutions = sim.revolutions(per_day, float(day))
                for start in range(0, per_day, 10):
                    frames = [frame(seq + i, FAULTY, revolutions[start + i]) for i in range(10)]
                    assert not stream.batch(*frames).rejections
                    seq += 10
        finally:
            stream.close()
        yield app


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    with faulty_server(tmp_path_factory.mktemp("evidence") / "state.sqlite") as app:
        yield app


def _evidence(app: ServerApp, asset: str) -> ingest_pb2.EvidenceResponse:
    options = [("grpc.max_receive_message_length", 64 * 1024 * 1024)]
    with grpc.insecure_channel(f"127.0.0.1:{app.grpc_port}", options=options) as channel:
        stub = ingest_pb2_grpc.AdminStub(channel)
        return stub.Evidence(ingest_pb2.EvidenceRequest(asset=asset), timeout=TIMEOUT)


@pytest.mark.integration
def test_evidence_of_a_faulty_gearbox_over_grpc(server: ServerApp) -> None:
    records = decode_records(list(_evidence(server, FAULTY).records))
    summary = records[0]
    flags = [r for r in records if r["type"] == "flag"]
    trends = {r["detector"]: r for r in records if r["type"] == "trend"}
    assert summary["type"] == "summary" and summary["asset"] == FAULTY
    assert summary["flagged"] >= 250 and summary["records"] == len(flags) >= 2
    assert summary["rate_limited"] == summary["flagged"] - summary["captured"]
    assert {f["detector"] for f in flags} == {"gear_health", "fm4"}
    for f in flags:
        assert f["asset"] == FAULTY and f["revolution"] >= 250  # the spall starts on day 6
        assert f["sequence"] == f["revolution"] and f["timestamp"] > 1.6e9
        assert f["score"] >= f["threshold"] and f["severity"] >= 1.0
        evidence = f["evidence"]
        assert evidence["kind"] == "tsa" and len(evidence["tsa"]) == 1200
        assert evidence["teeth"] == 20 and 20 in evidence["mesh_orders"]
    assert set(trends) == {"gear_health", "fm4"}
    assert trends["fm4"]["revolution"][0] == 0 and trends["fm4"]["revolution"][-1] >= 580
    assert any(trends["gear_health"]["cdd"]) and any(trends["gear_health"]["learning"])


@pytest.mark.integration
def test_evidence_of_an_unknown_asset_is_not_found(server: ServerApp) -> None:
    with pytest.raises(grpc.RpcError) as caught:
        _evidence(server, "no-such-gearbox")
    assert caught.value.code() is grpc.StatusCode.NOT_FOUND
    with pytest.raises(grpc.RpcError) as bad:
        _evidence(server, "")
    assert bad.value.code() is grpc.StatusCode.INVALID_ARGUMENT

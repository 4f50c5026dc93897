"""Sensor-faulty revolutions in the pipeline: kept out of learning, never raise C_dd, counted.

The reference in each test is the same pipeline without the check, fed only the
healthy revolutions: with the check, the faulty ones must make no difference at all.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.framing import Framing
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.offline.replay import ReplaySummary, replay
from gearwatch.plugins.detector import Phase
from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import AssetPipeline, Scored
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore

SPR = 1200
LEARN = 50
CONFIG = replace(DEFAULT_PIPELINE, learn_revolutions=LEARN)
UNCHECKED = replace(CONFIG, sensor_faults=None)
HOST = PluginHost(autoload=False)


def railed(rows: np.ndarray) -> np.ndarray:
    """A sensor overdriven into its rails: ten times the signal, cut at three times its peak."""
    rail = 3.0 * np.abs(rows).max(axis=1, keepdims=True)
    return np.clip(10.0 * rows, -rail, rail)


@pytest.fixture(scope="module")
def healthy() -> np.ndarray:
    return GearboxSimulator(GearboxModel(spall_onset_day=None), seed=5).revolutions(200, 1.0)


def spoil(block: np.ndarray, rows: list[int]) -> np.ndarray:
    """``block`` with ``rows`` replaced by alternating railed and flat revolutions."""
    out = block.copy()
    for n, i in enumerate(rows):
        out[i] = railed(block[i : i + 1])[0] if n % 2 == 0 else 0.0
    return out


def detector_states(pipeline: AssetPipeline) -> dict[str, object]:
    return {s.name: s.detector.save_state() for s in pipeline.slots}


def rows_of(scored: list[Scored], detector: str) -> list[int]:
    """Life revolutions a detector returned results for."""
    out: list[int] = []
    for s in scored:
        if s.detector == detector:
            n = len(s.results)
            out += (s.first + np.arange(n)).tolist() if s.index is None else s.index.tolist()
    return out


def test_faulty_revolutions_are_not_learned_on(healthy: np.ndarray) -> None:
    block = healthy[:80]
    bad = [3, 10, 11, 30, 49, 52, 70]
    checked = AssetPipeline("gb", CONFIG, HOST)
    reference = AssetPipeline("gb", UNCHECKED, HOST)
    scored = [
        *checked.process(spoil(block[:40], bad[:4])),
        *checked.process(spoil(block, bad)[40:]),
    ]
    good = np.setdiff1d(np.arange(80), bad)
    reference.process(block[good[good < 40]])
    reference.process(block[good[good >= 40]])
    assert detector_states(checked) == detector_states(reference)
    assert checked.revolutions == 80 and reference.revolutions == len(good)
    # the learning results are labelled with the revolutions actually learned on
    learning = next(
        s for s in scored if s.detector == "optimal_filter" and s.results.phase is Phase.LEARNING
    )
    assert learning.index is not None and learning.index.tolist() == good[:LEARN].tolist()
    assert rows_of(scored, "optimal_filter") == good.tolist()
    assert checked.last_faults is not None and checked.last_faults.counts()["flat_line"] == 1


def test_faulty_revolutions_cannot_raise_cdd(healthy: np.ndarray) -> None:
    checked = AssetPipeline("gb", CONFIG, HOST)
    unchecked = AssetPipeline("gb", UNCHECKED, HOST)
    for pipeline in (checked, unchecked):
        pipeline.process(healthy[:LEARN])
    monitored = spoil(healthy[LEARN : LEARN + 32], [5, 6, 20])
    without = unchecked.process(monitored)
    # a railed revolution would be a gear fault for the optimal filter: what the check is for
    cdd = next(s.results.cdd for s in without if s.detector == "optimal_filter")
    assert cdd[5] == 1 and cdd[20] == 1
    before = detector_states(checked)
    with_check = checked.process(monitored)
    for s in with_check:
        assert s.index is not None and 5 not in s.index and 20 not in s.index
        assert not s.results.cdd.any()
    reference = AssetPipeline("gb", UNCHECKED, HOST)
    reference.process(healthy[:LEARN])
    reference.process(np.delete(monitored, [5, 6, 20], axis=0))
    assert detector_states(checked) == detector_states(reference) != before


def test_a_block_of_only_faults_reaches_no_detector(healthy: np.ndarray) -> None:
    pipeline = AssetPipeline("gb", CONFIG, HOST)
    assert pipeline.process(np.zeros((5, SPR))) == []
    assert all(s.learned == 0 and s.errors == 0 for s in pipeline.slots)
    assert pipeline.revolutions == 5
    assert pipeline.last_faults is not None and pipeline.last_faults.faulty == 5


def test_the_check_state_is_saved_with_the_pipeline(healthy: np.ndarray) -> None:
    pipeline = AssetPipeline("gb", CONFIG, HOST)
    pipeline.process(healthy[:70])
    state = pipeline.save_state()
    assert state["sensor_faults"]["missed_pulse"]["enabled"] is True
    restored = AssetPipeline("gb", CONFIG, HOST)
    restored.restore_state(state)
    assert restored.save_state() == state
    assert AssetPipeline("gb", UNCHECKED, HOST).save_state()["sensor_faults"] is None


def test_replay_has_no_rows_for_faulty_revolutions(tmp_path: Path, healthy: np.ndarray) -> None:
    first, second = healthy[:60].copy(), healthy[60:120].copy()
    first[[7, 55]] = 0.0  # flat lines: one while learning, one after
    second[[2]] = railed(second[[2]])
    files = [tmp_path / "a.npy", tmp_path / "b.npy"]
    np.save(files[0], first.ravel())
    np.save(files[1], second.ravel())
    summary = ReplaySummary()
    rows = list(
        replay(
            files, framing=Framing(samples_per_rev=SPR), pipeline=CONFIG, host=HOST, summary=summary
        )
    )
    seen = {(Path(r.file).name, r.revolution) for r in rows if r.detector == "optimal_filter"}
    everything = {("a.npy", i) for i in range(60)} | {("b.npy", i) for i in range(60)}
    assert seen == everything - {("a.npy", 7), ("a.npy", 55), ("b.npy", 2)}
    assert summary.sensor_faults == {"flat_line": 2, "clipping": 1, "missed_pulse": 0}
    assert [f.sensor_faults for f in summary.files] == [2, 1]
    assert not any(r.cdd for r in rows)


def _frames(rows: np.ndarray, first: int) -> list[ValidFrame]:
    return [
        ValidFrame("gb", first + i, 1.7e9 + first + i, 1000.0, row)
        for i, row in enumerate(rows.astype(np.float32).astype(np.float64))
    ]


def test_ingest_counts_sensor_faults_per_kind(tmp_path: Path, healthy: np.ndarray) -> None:
    config = ServerConfig(default_pipeline=CONFIG)
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    with SqliteStateStore(tmp_path / "state.sqlite") as store:
        ingest = Ingest(config, store, metrics, HOST)
        ingest.open_assets(["gb"])
        assert (
            metrics.registry.get_sample_value(
                "gearwatch_sensor_faults_total", {"asset": "gb", "kind": "clipping"}
            )
            == 0
        )
        ingest.apply("gb", _frames(healthy[:LEARN], 0))
        ingest.apply("gb", _frames(spoil(healthy[LEARN : LEARN + 16], [1, 2, 4]), LEARN))
    counts = {
        kind: metrics.registry.get_sample_value(
            "gearwatch_sensor_faults_total", {"asset": "gb", "kind": kind}
        )
        for kind in ("clipping", "flat_line", "missed_pulse")
    }
    assert counts == {"clipping": 2, "flat_line": 1, "missed_pulse": 0}
    cdd = metrics.registry.get_sample_value(
        "gearwatch_cdd", {"asset": "gb", "detector": "optimal_filter"}
    )
    assert cdd == 0
    assert (
        metrics.registry.get_sample_value("gearwatch_revolutions_total", {"asset": "gb"})
        == LEARN + 16
    )


def test_pipeline_config_turns_the_check_off_or_tunes_it() -> None:
    assert AssetPipeline("gb", UNCHECKED, HOST).faults is None
    tuned = PipelineConfig(
        CONFIG.detectors, LEARN, replace(CONFIG.sensor_faults, clip_fraction=0.5)
    )
    pipeline = AssetPipeline("gb", tuned, HOST)
    assert pipeline.faults is not None and pipeline.faults.config.clip_fraction == 0.5

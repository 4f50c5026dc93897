"""A case through the replay: traces per record, each detector's policy, settings changed exactly.

f_m (for the detectors under the paper's max · f_m) and pfa (for those under
``false_alarm``) are changed after the fact from the learning scores; these
tests hold that to a real replay with the changed setting.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.framing import Framing
from gearwatch.agent.simulator import GearboxModel
from gearwatch.offline.bench import write_run
from gearwatch.offline.evaluation.datasets import (
    DETECTORS,
    NEED_TEETH,
    SIM_VARIANTS,
    Case,
    Condition,
    Record,
    compared_detectors,
    simulated,
)
from gearwatch.offline.evaluation.period import hunting_period
from gearwatch.offline.evaluation.runner import CaseResult, run_case
from gearwatch.offline.evaluation.scoring import decisions, decisions_at_pfa, derived_fm, refit
from gearwatch.server.pipeline_config import DetectorSpec
from gearwatch.server.plugin_host import PluginHost

REVOLUTIONS = 20
FALSE_ALARM = {"gear_health", "gear_health_default"}
"""The detectors under the ``false_alarm`` policy by default (``gear_health``, twice)."""
LEARN = 2 * REVOLUTIONS + 5
"""Enough for the TSA detectors: a 16-revolution window leaves 30 learning windows."""


def _case(tmp_path: Path, detectors: tuple[DetectorSpec, ...]) -> Case:
    model = GearboxModel(spall_onset_day=3.0)
    paths = write_run(tmp_path / "run", model, days=5, revolutions=REVOLUTIONS, seed=4)
    framing = Framing(samples_per_rev=model.samples_per_rev)
    records = tuple(
        Record(f"day {d}", p, framing, Condition.FAULTY if d >= 3 else Condition.HEALTHY)
        for d, p in enumerate(paths, start=1)
    )
    return Case("small", records, LEARN, detectors)


def _run(tmp_path: Path, detectors: tuple[DetectorSpec, ...], name: str) -> CaseResult:
    case = _case(tmp_path, detectors)
    return run_case(case, tmp_path / name, host=PluginHost(autoload=False))


@pytest.fixture
def result(tmp_path: Path) -> CaseResult:
    return _run(tmp_path, compared_detectors(pinion_teeth=20, wheel_teeth=21), "work")


def test_traces_split_learning_and_monitored_revolutions_by_record(result: CaseResult) -> None:
    assert result.revolutions.tolist() == [REVOLUTIONS] * 5
    assert result.learning_records == 3  # 45 learning revolutions: days 1, 2 and 5 of day 3
    assert not result.errors
    for trace in result.traces.values():
        assert trace.learning_scores.size == LEARN
        assert [s.size for s in trace.scores] == [0, 0, 15, 20, 20]
        assert [c.size for c in trace.cdd] == [0, 0, 15, 20, 20]
    assert result.rms.shape == (5,) and np.all(result.rms > 0)


def test_every_detector_runs_with_teeth_and_the_mesh_ones_only_with_them() -> None:
    with_teeth = [d.name for d in compared_detectors(pinion_teeth=20, wheel_teeth=21)]
    without = [d.name for d in compared_detectors()]
    assert with_teeth == list(DETECTORS)
    assert set(with_teeth) - set(without) == NEED_TEETH | {"cepstrum"}
    teeth = {d.name: d.params.get("teeth") for d in compared_detectors(pinion_teeth=32)}
    assert teeth["gear_health"] == teeth["fm4"] == teeth["optimal_filter_residual"] == 32
    assert teeth["optimal_filter"] is None and teeth["rms"] is None
    # on a bearing rig gear_health is told there is no gear; its default twin is told nothing
    bearing = {d.name: d.params for d in compared_detectors()}
    assert bearing["gear_health"] == {"teeth": None}
    assert bearing["gear_health_default"] == {} and "teeth" not in bearing["fm4"]


def test_each_trace_records_the_policy_it_ran_under(result: CaseResult) -> None:
    policies = {name: t.policy_name for name, t in result.traces.items()}
    for name in FALSE_ALARM:
        assert policies.pop(name) == "false_alarm"
        assert result.traces[name].policy["pfa"] == pytest.approx(1e-3)
    assert set(policies.values()) == {"max_mean"}


def test_own_decisions_are_the_policy_refitted_on_the_learning_scores(result: CaseResult) -> None:
    for trace in result.traces.values():
        threshold = refit(trace)
        assert threshold.threshold_ == pytest.approx(trace.threshold, rel=1e-12)
        for scores, theirs in zip(trace.scores, decisions(trace, None), strict=True):
            np.testing.assert_array_equal(threshold.decide(scores), theirs)
        if trace.policy_name == "max_mean":
            assert derived_fm(trace) >= 1.0


def test_a_false_alarm_detector_has_no_fm_to_change(result: CaseResult) -> None:
    trace = result.traces["gear_health"]
    with pytest.raises(ValueError, match="no f_m"):
        decisions(trace, 1.21)
    with pytest.raises(ValueError, match="no f_m"):
        derived_fm(trace)
    with pytest.raises(ValueError, match="no pfa"):
        decisions_at_pfa(result.traces["optimal_filter"], 1e-2)


def _max_mean(specs: tuple[DetectorSpec, ...]) -> tuple[DetectorSpec, ...]:
    return tuple(s for s in specs if s.plugin != "gear_health")


@pytest.mark.parametrize("fm", [1.0, 1.21, 1.5])
def test_decisions_at_another_fm_equal_a_replay_with_that_fm(
    tmp_path: Path, result: CaseResult, fm: float
) -> None:
    fixed = tuple(
        DetectorSpec(s.name, s.plugin, {**s.params, "fm": fm})
        for s in _max_mean(compared_detectors(pinion_teeth=20, wheel_teeth=21))
    )
    rerun = _run(tmp_path, fixed, f"fixed-{fm}")
    assert set(rerun.traces) == set(result.traces) - FALSE_ALARM
    for name, trace in rerun.traces.items():
        mine = decisions(result.traces[name], fm)
        for a, b in zip(mine, trace.cdd, strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("pfa", [1e-2, 1e-4])
def test_decisions_at_another_pfa_equal_a_replay_with_that_pfa(
    tmp_path: Path, result: CaseResult, pfa: float
) -> None:
    spec = DetectorSpec(
        "gear_health", "gear_health", {"teeth": 20}, {"policy": "false_alarm", "pfa": pfa}
    )
    rerun = _run(tmp_path, (spec,), f"pfa-{pfa}")
    mine = decisions_at_pfa(result.traces["gear_health"], pfa)
    for a, b in zip(mine, rerun.traces["gear_health"].cdd, strict=True):
        np.testing.assert_array_equal(a, b)
    assert rerun.traces["gear_health"].policy["pfa"] == pfa


def test_records_with_different_framings_share_one_replay(tmp_path: Path) -> None:
    # two "time-sampled" records at different speeds, framed to the same revolution size
    rng = np.random.default_rng(0)
    spr = 64
    paths = []
    for i, rev_len in enumerate((100.0, 110.0)):
        path = tmp_path / f"r{i}.npy"
        np.save(path, rng.standard_normal(int(rev_len * 40)))
        paths.append((path, Framing(samples_per_rev=spr, fs=rev_len, rpm=60.0)))
    records = tuple(Record(p.stem, p, f, Condition.HEALTHY) for p, f in paths)
    case = Case("two speeds", records, 20, compared_detectors())
    result = run_case(case, tmp_path / "work", host=PluginHost(autoload=False))
    assert result.revolutions.tolist() == [39, 39]
    assert sum(s.size for s in result.traces["kurtosis"].scores) == 78 - 20


def test_simulated_data_set_has_every_variant_per_seed(tmp_path: Path) -> None:
    data = simulated(tmp_path, seeds=(3, 4))
    assert [c.group for c in data.cases] == list(SIM_VARIANTS) * 2
    assert [c.name for c in data.cases][:2] == ["spall from day 6, seed 3", "healthy twin, seed 3"]
    faulty, twin, up, down = data.cases[:4]
    assert [r.condition for r in faulty.records[4:7]] == [
        Condition.HEALTHY,
        Condition.FAULTY,
        Condition.FAULTY,
    ]
    for case in (twin, up, down):
        assert {r.condition for r in case.records} == {Condition.HEALTHY}
    assert faulty.learn_revolutions == 50
    assert [d.name for d in faulty.detectors] == list(DETECTORS)
    # the drifting twins differ from the steady one by their gain alone
    gains = [SIM_VARIANTS[c.group].gain(12.0) for c in (twin, up, down)]
    assert gains[1] > gains[0] > 1.0 > gains[2]
    assert abs(gains[1] - 1.0) <= 0.02 and abs(gains[2] - 1.0) <= 0.02
    steady, moved = (np.load(c.records[-1].path) for c in (twin, up))
    np.testing.assert_allclose(moved / steady, gains[1] / gains[0], rtol=1e-5)


def test_hunting_period_finds_a_fractional_period() -> None:
    period = 2151.4
    n = np.arange(12 * 2200)
    harmonics = sum(np.cos(2 * np.pi * k * n / period + k) for k in range(1, 60))
    noisy = harmonics + 0.5 * np.random.default_rng(1).standard_normal(n.size)
    assert hunting_period(noisy) == pytest.approx(period, abs=0.3)

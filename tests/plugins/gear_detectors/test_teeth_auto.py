"""``gear_health`` with ``teeth: auto`` learns and scores exactly as with the count it finds."""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import StateError
from gearwatch.plugins.gear_detectors import GearHealthDetector

SEEDS = range(5)
LEARN = 64


def _run(detector: GearHealthDetector, learn: np.ndarray, monitor: np.ndarray, cut: int) -> list:
    """Learn in pieces of ``cut`` revolutions, then score; return every result row."""
    rows = []
    for start in range(0, learn.shape[0], cut):
        detector.learn(learn[start : start + cut])
    rows += list(detector.finish_learning().rows())
    rows += list(detector.score(monitor).rows())
    return rows


def _sim(seed: int, *, spall: float | None) -> tuple[np.ndarray, np.ndarray]:
    healthy = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
    faulty = GearboxSimulator(GearboxModel(spall_onset_day=spall), seed=seed + 100)
    return healthy.revolutions(LEARN, 1.0), faulty.revolutions(48, 8.0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cut", [1, 7, LEARN])
def test_auto_finds_the_simulated_pinion_and_matches_the_given_count(seed: int, cut: int) -> None:
    learn, monitor = _sim(seed, spall=6.0)
    auto = GearHealthDetector(teeth="auto")
    given = GearHealthDetector(teeth=GearboxModel().pinion_teeth)
    got, want = _run(auto, learn, monitor, cut), _run(given, learn, monitor, LEARN)
    assert auto.teeth_ == GearboxModel().pinion_teeth
    assert auto.indicators == given.indicators
    assert [r.cdd for r in got] == [r.cdd for r in want]
    np.testing.assert_allclose([r.score for r in got], [r.score for r in want], rtol=1e-9)
    assert auto.params()["teeth"] == "auto"  # the configured value, not the resolved one


@pytest.mark.parametrize("seed", SEEDS)
def test_auto_without_a_mesh_runs_the_teeth_free_set(seed: int) -> None:
    rng = np.random.default_rng(seed)
    learn, monitor = rng.standard_normal((LEARN, 240)), rng.standard_normal((32, 240))
    auto, none = GearHealthDetector(teeth="auto"), GearHealthDetector()
    got, want = _run(auto, learn, monitor, 5), _run(none, learn, monitor, LEARN)
    assert auto.teeth_ is None and auto.indicators == none.indicators
    np.testing.assert_allclose([r.score for r in got], [r.score for r in want], rtol=1e-9)


@pytest.mark.parametrize("stop", [3, 16, 40])
def test_state_saved_before_during_and_after_the_probe_restores_exactly(stop: int) -> None:
    learn, monitor = _sim(0, spall=6.0)
    straight = GearHealthDetector(teeth="auto")
    want = _run(straight, learn, monitor, LEARN)
    first = GearHealthDetector(teeth="auto")
    first.learn(learn[:stop])
    second = GearHealthDetector(teeth="auto")
    second.restore_state(first.save_state())
    second.learn(learn[stop:])
    got = list(second.finish_learning().rows()) + list(second.score(monitor).rows())
    # the first `stop` learning rows were returned by `first`'s learn, not this one's fit
    np.testing.assert_allclose(
        [r.score for r in got][-len(monitor) :], [r.score for r in want][-len(monitor) :]
    )
    assert second.teeth_ == 20


def test_a_fixed_count_state_is_refused_by_auto_and_back() -> None:
    learn, _ = _sim(0, spall=None)
    fixed = GearHealthDetector(teeth=20)
    fixed.learn(learn)
    fixed.finish_learning()
    with pytest.raises(StateError):
        GearHealthDetector(teeth="auto").restore_state(fixed.save_state())
    auto = GearHealthDetector(teeth="auto")
    auto.learn(learn)
    auto.finish_learning()
    with pytest.raises(StateError):
        GearHealthDetector(teeth=20).restore_state(auto.save_state())


def test_an_explicit_indicator_set_is_computed_as_chosen_and_a_misspelt_value_refused() -> None:
    chosen = GearHealthDetector(indicators=["fm4", "tsa_crest"])
    assert chosen.teeth is None and chosen.teeth_ is None
    assert chosen.params()["indicators"] == ["fm4", "tsa_crest"]
    with pytest.raises(ValueError, match="set teeth"):
        GearHealthDetector(teeth="auto", indicators=["fm4", "fm0"])
    with pytest.raises(ValueError, match="'auto'"):
        GearHealthDetector(teeth="automatic")

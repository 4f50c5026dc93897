"""gear_health and FM4 on the simulated gearbox, seeds 0–9, held to measured, physical bounds.

The bench: 20/21 teeth, 50 revolutions a day, day 1 learned, a spall from
day 6. Measured (gear_health with teeth=20, default window 16, hop 16, pfa
1e-3): first alarm on day 6 for every seed (90–100 % of day 6 flagged); the
healthy twins flagged 64 of 5,500 revolutions (4 computed windows of 16
revolutions, seeds 1, 3 and 6). Because one computed value stands for ``hop``
revolutions, false alarms come in bursts of 16: the bound is on bursts.
"""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.gear import fm4
from gearwatch.plugins.gear_detectors import GearHealthDetector, IndicatorStream

SEEDS = range(10)
PER_DAY = 50


def _days(model: GearboxModel, seed: int, **params: object) -> tuple[list[float], int]:
    """Flagged fraction per day 2–12 and the number of flagged revolutions."""
    simulator = GearboxSimulator(model, seed=seed)
    detector = GearHealthDetector(**params)  # type: ignore[arg-type]
    detector.learn(simulator.revolutions(PER_DAY, 1.0))
    detector.finish_learning()
    fractions, flagged = [], 0
    for day in range(2, 13):
        cdd = detector.score(simulator.revolutions(PER_DAY, float(day))).cdd
        fractions.append(float(cdd.mean()))
        flagged += int(cdd.sum())
    return fractions, flagged


@pytest.fixture(scope="module")
def healthy() -> list[int]:
    return [_days(GearboxModel(spall_onset_day=None), s, teeth=20)[1] for s in SEEDS]


def test_healthy_twins_rarely_flagged(healthy: list[int]) -> None:
    # 10 × 550 revolutions = 10 × 34 computed windows; at pfa 1e-3 a window
    # flags with p ≈ 1e-3 if S_d were exact. S_d rests on ~3 independent
    # learning windows, so allow what the measurement showed, with margin:
    # at most 8 bursts (128 revolutions, 2.3 %) over the ten, 3 in one seed.
    assert sum(healthy) <= 8 * 16, healthy
    assert max(healthy) <= 3 * 16, healthy


def test_spall_alarms_by_day_7_and_not_before_day_6() -> None:
    for seed in SEEDS:
        fractions, _ = _days(GearboxModel(), seed, teeth=20)
        first = next((day for day, f in enumerate(fractions, start=2) if f >= 0.5), None)
        assert first is not None and 6 <= first <= 7, (seed, fractions)


def test_the_default_finds_the_pinion_and_alarms_as_with_its_count() -> None:
    """``teeth`` defaults to ``auto``: on the simulator it reads 20 and decides as teeth 20."""
    for seed in (0, 5):
        assert _days(GearboxModel(), seed) == _days(GearboxModel(), seed, teeth=20)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_slow_gain_drift_changes_nothing(sign: float) -> None:
    """Every default indicator is a ratio: a ±2 % drift gives the same decisions as none."""
    drifting = GearboxModel(
        spall_onset_day=None, drift_per_day=sign * 0.004, drift_limit=sign * 0.02
    )
    steady = GearboxModel(spall_onset_day=None, drift_per_day=1e-12, drift_limit=1e-9)
    for seed in (0, 3):
        a, _ = _days(drifting, seed, teeth=20)
        b, _ = _days(steady, seed, teeth=20)
        assert a == b, (seed, a, b)


def test_no_teeth_runs_and_reports_its_indicators(caplog: pytest.LogCaptureFixture) -> None:
    simulator = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=0)
    detector = GearHealthDetector(teeth=None)
    detector.learn(simulator.revolutions(PER_DAY, 1.0))
    with caplog.at_level("INFO"):
        learned = detector.finish_learning()
    used = ["fm4", "m6a", "tsa_crest", "tsa_kurtosis"]
    assert detector.params()["indicators"] == used
    assert set(learned.extras) == set(used)
    assert "fm4, m6a, tsa_crest, tsa_kurtosis" in caplog.text
    results = detector.score(simulator.revolutions(32, 2.0))
    assert np.isfinite(results.score).all() and set(results.extras) == set(used)
    assert results.severity is not None
    np.testing.assert_allclose(
        results.severity, np.minimum(results.score / results.threshold, np.nextafter(1.0, 0.0))
    )


def test_fm4_rises_with_a_localised_impulse() -> None:
    rng = np.random.default_rng(0)
    theta = 2 * np.pi * np.arange(1200) / 1200
    tsa = np.cos(20 * theta) + 0.05 * rng.standard_normal((8, 1200))
    stream = IndicatorStream(["fm4"], window=1, hop=1, teeth=20)
    healthy = stream.compute(tsa)[:, 0]
    hit = tsa.copy()
    hit[:, 100:106] += 0.5
    faulty = stream.compute(hit)[:, 0]
    assert np.all(np.abs(healthy - 3.0) < 0.3)
    assert np.all(faulty > 2 * healthy)
    np.testing.assert_allclose(faulty, fm4(_difference(hit)), rtol=1e-9)


def _difference(tsa: np.ndarray) -> np.ndarray:
    from gearwatch.plugins.gear import gear_signals

    return gear_signals(tsa, teeth=20).difference

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.plugins.cepstrum import CepstrumDetector, real_cepstrum
from gearwatch.plugins.kurtosis import KurtosisDetector, kurtosis_per_row
from gearwatch.plugins.testing import synthetic_revolutions


def test_kurtosis_of_known_signals() -> None:
    rng = np.random.default_rng(0)
    gaussian = rng.standard_normal((1, 400_000))
    sine = np.sin(2 * np.pi * np.arange(12_000) / 120)[None, :]
    assert kurtosis_per_row(gaussian)[0] == pytest.approx(3.0, abs=0.05)
    assert kurtosis_per_row(sine)[0] == pytest.approx(1.5, abs=1e-6)
    assert kurtosis_per_row(np.ones((1, 10)))[0] == 0.0


def test_kurtosis_detector_learns_and_decides() -> None:
    detector = KurtosisDetector()
    detector.learn(synthetic_revolutions(50, seed=1))
    detector.finish_learning()
    assert detector.score(synthetic_revolutions(5, seed=2, impact=12.0)).cdd.all()


def _periodic(spr: int, revs: int, period: float, rng: np.random.Generator) -> np.ndarray:
    n = spr * revs
    signal = 0.05 * rng.standard_normal(n)
    for start in np.arange(0, n - 30, period):
        k = np.arange(30)
        signal[int(start) : int(start) + 30] += np.exp(-k / 4) * np.sin(k)
    return signal


def test_cepstrum_peak_sits_at_the_period() -> None:
    rng = np.random.default_rng(0)
    c = real_cepstrum(_periodic(400, 4, 420.0, rng)[None, :])[0]
    assert 418 <= int(np.argmax(c[300:800])) + 300 <= 422


def test_cepstrum_separates_pinion_from_wheel_periodicity() -> None:
    rng = np.random.default_rng(1)
    spr, teeth = 400, (20, 21)
    detector = CepstrumDetector(pinion_teeth=teeth[0], wheel_teeth=teeth[1])
    wheel_only = _periodic(spr, 60, spr * 21 / 20, rng).reshape(60, spr)
    detector.learn(wheel_only[:40])
    learned = detector.finish_learning()
    assert np.isnan(learned.score[:3]).all() and np.isfinite(learned.score[3:]).all()
    both = wheel_only[40:] + _periodic(spr, 20, spr, rng).reshape(20, spr)
    scored = detector.score(both)
    assert (
        np.nanmean(scored.extras["pinion_peak"]) > np.nanmean(learned.extras["pinion_peak"]) + 0.05
    )


def test_cepstrum_window_must_cover_the_wheel() -> None:
    with pytest.raises(ValueError, match="window_revolutions"):
        CepstrumDetector(pinion_teeth=10, wheel_teeth=31, window_revolutions=3)

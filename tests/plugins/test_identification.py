from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_toeplitz
from scipy.signal import lfilter

from gearwatch.plugins.optimal_filter import autocorrelation, identify_ar, levinson_durbin


def _ar_process(a: list[float], n: int, seed: int, sigma: float = 1.0) -> np.ndarray:
    v = sigma * np.random.default_rng(seed).standard_normal(n)
    return lfilter([1.0], [1.0, *a], v)


@pytest.mark.parametrize(
    ("a", "sigma"),
    [([-1.6, 0.9], 1.0), ([-0.5, 0.3], 0.2), ([-2.2, 2.0, -0.9, 0.2], 3.0)],
)
def test_recovers_known_ar_coefficients(a: list[float], sigma: float) -> None:
    y = _ar_process(a, 400_000, seed=7, sigma=sigma) + 5.0  # a DC offset is removed first
    model = identify_ar(y, len(a))
    np.testing.assert_allclose(model.a, a, atol=0.01)
    assert model.sigma_v2 == pytest.approx(sigma**2, rel=0.01)
    assert model.mean == pytest.approx(5.0, abs=0.05 * sigma * 10)


def test_order_two_includes_the_levinson_update_of_a1() -> None:
    # With the paper's eq. (6) alone a1 would stay -R1/R0; the true a1 differs clearly.
    y = _ar_process([-1.6, 0.9], 200_000, seed=1)
    r = autocorrelation(y - y.mean(), 2)
    model = identify_ar(y, 2)
    assert abs(model.a[0] - (-r[1] / r[0])) > 0.5
    assert model.a[0] == pytest.approx(-1.6, abs=0.01)


def test_levinson_matches_toeplitz_solve() -> None:
    y = _ar_process([-1.2, 0.5, -0.1], 50_000, seed=3)
    r = autocorrelation(y, 6)
    a, error = levinson_durbin(r)
    np.testing.assert_allclose(a, -solve_toeplitz(r[:-1], r[1:]), rtol=1e-10)
    assert error == pytest.approx(r[0] + np.dot(a, r[1:]), rel=1e-10)


def test_autocorrelation_is_unbiased() -> None:
    y = np.random.default_rng(0).standard_normal(100)
    r = autocorrelation(y, 3)
    for k in range(4):
        assert r[k] == pytest.approx(sum(y[i + k] * y[i] for i in range(100 - k)) / (100 - k))


def test_constant_signal_is_refused() -> None:
    with pytest.raises(ValueError, match="constant"):
        identify_ar(np.full(1000, 3.0), 2)


def test_too_few_samples_are_refused() -> None:
    with pytest.raises(ValueError, match="too few"):
        identify_ar(np.arange(4.0), 2)

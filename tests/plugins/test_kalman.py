from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from gearwatch.plugins.optimal_filter import (
    ResidualFilterDesign,
    SteadyStateResidualFilter,
    companion_form,
    exact_residuals,
    identify_ar,
    steady_state_gain,
)


def test_companion_form_reproduces_the_ar_recursion() -> None:
    a = np.array([-1.5, 0.8, -0.2])
    ss = companion_form(a, sigma_v2=1.0, measurement_noise=0.1)
    v = np.random.default_rng(0).standard_normal(500)
    x = np.zeros(3)
    y_state = np.empty(500)
    for k, vk in enumerate(v):
        x = ss.A @ x + np.array([vk, 0.0, 0.0])
        y_state[k] = (ss.C @ x)[0]
    np.testing.assert_allclose(y_state, lfilter([1.0], [1.0, *a], v), atol=1e-10)


@pytest.fixture
def signal_and_model() -> tuple[np.ndarray, object]:
    rng = np.random.default_rng(4)
    y = lfilter([1.0], [1.0, -1.7, 0.95], rng.standard_normal(6000))
    y = y + 0.5 * rng.standard_normal(6000)
    model = identify_ar(y, 2)
    ss = companion_form(model.a, model.sigma_v2, measurement_noise=0.25)
    return y - model.mean, ss


def test_steady_state_filter_agrees_with_exact_recursion_after_convergence(
    signal_and_model: tuple[np.ndarray, object],
) -> None:
    y, ss = signal_and_model
    exact = exact_residuals(y, ss)  # type: ignore[arg-type]
    fast = SteadyStateResidualFilter(ss)(y)  # type: ignore[arg-type]
    # While the gain converges the two differ (the test would be vacuous otherwise) ...
    assert np.abs(exact[:3] - fast[:3]).max() > 1e-4
    # ... and once it has converged they are the same linear filter of y.
    np.testing.assert_allclose(fast[500:], exact[500:], rtol=0, atol=1e-9 * np.abs(exact).max())


def test_filter_state_carries_across_blocks(signal_and_model: tuple[np.ndarray, object]) -> None:
    y, ss = signal_and_model
    whole = SteadyStateResidualFilter(ss)(y)  # type: ignore[arg-type]
    split = SteadyStateResidualFilter(ss)  # type: ignore[arg-type]
    pieces = np.concatenate([split(y[:1234]), split(y[1234:4000]), split(y[4000:])])
    np.testing.assert_allclose(pieces, whole, atol=1e-12)


def test_residual_is_near_white_on_the_identified_process() -> None:
    rng = np.random.default_rng(9)
    y = lfilter([1.0], [1.0, -1.7, 0.95], rng.standard_normal(50_000))
    model = identify_ar(y, 2)
    ss = companion_form(model.a, model.sigma_v2, measurement_noise=0.01 * model.sigma_v2)
    r = SteadyStateResidualFilter(ss)(y - model.mean)
    lag1 = np.corrcoef(r[1:], r[:-1])[0, 1]
    assert abs(lag1) < 0.05
    assert r.var() < 0.05 * y.var()


def test_a_filter_from_a_saved_design_is_the_filter_designed_afresh(
    signal_and_model: tuple[np.ndarray, object],
) -> None:
    y, ss = signal_and_model
    designed = SteadyStateResidualFilter(ss)  # type: ignore[arg-type]
    design = designed.design
    saved = ResidualFilterDesign(
        gain=np.array(design.gain.tolist()),
        numerator=np.array(design.numerator.tolist()),
        denominator=np.array(design.denominator.tolist()),
    )
    np.testing.assert_array_equal(SteadyStateResidualFilter(saved)(y), designed(y))
    np.testing.assert_array_equal(design.gain, steady_state_gain(ss))  # type: ignore[arg-type]

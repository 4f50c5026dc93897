from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from gearwatch.plugins import Phase
from gearwatch.plugins.optimal_filter import (
    OptimalFilterDetector,
    companion_form,
    exact_residuals,
)
from gearwatch.plugins.optimal_filter.detector import row_variance
from gearwatch.plugins.testing import synthetic_revolutions


def _learned(**params: object) -> OptimalFilterDetector:
    detector = OptimalFilterDetector(**params)  # type: ignore[arg-type]
    detector.learn(synthetic_revolutions(50, seed=1))
    detector.finish_learning()
    return detector


def test_threshold_is_max_times_data_derived_fm() -> None:
    detector = OptimalFilterDetector()
    detector.learn(synthetic_revolutions(50, seed=1))
    learned = detector.finish_learning()
    t = detector.threshold
    assert t is not None
    scores = learned.score
    assert t.max_ == pytest.approx(scores.max())
    assert t.fm_ == pytest.approx(scores.max() / scores.mean())
    assert t.threshold_ == pytest.approx(scores.max() ** 2 / scores.mean())
    assert learned.phase is Phase.LEARNING and not learned.cdd.any()


def test_fixed_fm_is_used() -> None:
    detector = _learned(fm=1.21)
    assert detector.threshold is not None
    assert detector.threshold.threshold_ == pytest.approx(1.21 * detector.threshold.max_)


def test_score_is_the_variance_of_the_exact_kalman_residual_per_revolution() -> None:
    detector = _learned(measurement_noise_ratio=0.5)
    block = synthetic_revolutions(30, seed=5)
    fast = detector.score(block)
    model = detector.model_
    assert model is not None
    ss = companion_form(model.a, model.sigma_v2, 0.5 * model.sigma_v2)
    exact = exact_residuals(block.ravel() - model.mean, ss).reshape(block.shape)
    # the exact recursion starts from its prior; compare once it has converged
    np.testing.assert_allclose(fast.score[5:], exact.var(axis=1)[5:], rtol=1e-6)
    np.testing.assert_array_equal(fast.extras["residual_variance"], fast.score)


def test_relative_score_is_insensitive_to_gain_while_absolute_is_not() -> None:
    absolute, relative = _learned(), _learned(relative=True)
    block = synthetic_revolutions(20, seed=6)
    gained = 1.3 * block
    abs_ratio = absolute.score(gained).score.mean() / _learned().score(block).score.mean()
    rel_ratio = (
        relative.score(gained).score.mean() / _learned(relative=True).score(block).score.mean()
    )
    assert abs_ratio == pytest.approx(1.69, rel=0.02)
    assert rel_ratio == pytest.approx(1.0, abs=0.02)


def test_impacts_raise_cdd() -> None:
    detector = _learned()
    healthy = detector.score(synthetic_revolutions(20, seed=7))
    faulty = detector.score(synthetic_revolutions(20, seed=8, impact=6.0))
    assert healthy.cdd.sum() <= 1
    assert faulty.cdd.all()


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"order": 0}, "order"),
        ({"order": 2.5}, "order"),
        ({"measurement_noise": -1.0}, "measurement_noise"),
        ({"measurement_noise_ratio": 0.0}, "measurement_noise_ratio"),
        ({"relative": "yes"}, "relative"),
        ({"fm": 0.9}, "fm"),
    ],
)
def test_bad_parameters_are_refused_with_their_name(
    params: dict[str, object], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        OptimalFilterDetector(**params)  # type: ignore[arg-type]


def test_restored_state_of_another_order_is_refused() -> None:
    from gearwatch.plugins import StateError

    state = _learned(order=2).save_state()
    with pytest.raises(StateError, match="order"):
        OptimalFilterDetector(order=3).restore_state(state)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("relative", [False, True])
def test_the_scores_are_numpys_variance_of_the_filtered_residual_bit_for_bit(
    seed: int, relative: bool
) -> None:
    # σ_r² is computed in place (`row_variance`); the old path was the residual's .var(axis=1)
    rng = np.random.default_rng(seed)
    detector = _learned(relative=relative)
    model, design = detector.model_, detector._filter
    assert model is not None and design is not None
    block = synthetic_revolutions(int(rng.integers(1, 40)), seed=seed + 10)
    zi = design.zi.copy()
    fast = detector.score(block)
    centred = block - model.mean
    residual, _ = scipy.signal.lfilter(design.b, design.a, centred.ravel(), zi=zi)
    variance = residual.reshape(block.shape).var(axis=1)
    np.testing.assert_array_equal(fast.extras["residual_variance"], variance)
    if relative:
        with np.errstate(divide="ignore", invalid="ignore"):
            expected = variance / centred.var(axis=1)
        np.testing.assert_array_equal(fast.score, expected)


@pytest.mark.parametrize("seed", range(6))
def test_row_variance_is_numpys_var_and_takes_the_rows_it_is_given(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = rng.standard_normal((int(rng.integers(1, 20)), int(rng.integers(1, 3000))))
    rows *= 10.0 ** rng.integers(-20, 20)
    expected = rows.var(axis=1)
    np.testing.assert_array_equal(row_variance(rows.copy()), expected)

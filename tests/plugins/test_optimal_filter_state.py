"""The optimal filter's saved design: reused only when it fits, bit for bit as recomputed."""

from __future__ import annotations

import copy
import json
import logging
import math
from typing import Any

import numpy as np
import pytest

from gearwatch.plugins.optimal_filter import (
    DesignInputs,
    OptimalFilterDetector,
    companion_form,
    design_residual_filter,
)
from gearwatch.plugins.optimal_filter import design_cache as design_cache_module
from gearwatch.plugins.optimal_filter import detector as detector_module
from gearwatch.plugins.testing import synthetic_revolutions

LOGGER = design_cache_module.__name__


def _learned(**params: Any) -> OptimalFilterDetector:
    detector = OptimalFilterDetector(**params)
    detector.learn(synthetic_revolutions(50, seed=1))
    detector.finish_learning()
    detector.score(synthetic_revolutions(7, seed=2))  # a filter memory that is not zero
    return detector


def _through_json(state: dict[str, Any]) -> dict[str, Any]:
    """The state as the server stores it: strict JSON, no NaN or Inf."""
    result: dict[str, Any] = json.loads(json.dumps(state, allow_nan=False))
    return result


def _without_design(state: dict[str, Any]) -> dict[str, Any]:
    old = copy.deepcopy(state)
    del old["model"]["design"]
    return old


class _DesignCalls:
    """Counts the designs (DARE solves) the detector asks for."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.count = 0
        monkeypatch.setattr(detector_module, "design_residual_filter", self)

    def __call__(self, ss: Any) -> Any:
        self.count += 1
        return design_residual_filter(ss)


@pytest.fixture
def designs(monkeypatch: pytest.MonkeyPatch) -> _DesignCalls:
    return _DesignCalls(monkeypatch)


def _restored(state: dict[str, Any], **params: Any) -> OptimalFilterDetector:
    detector = OptimalFilterDetector(**params)
    detector.restore_state(state)
    return detector


@pytest.mark.parametrize("params", [{}, {"order": 6, "relative": True}, {"measurement_noise": 0.3}])
def test_stored_and_recomputed_designs_score_bit_for_bit_as_an_uninterrupted_run(
    params: dict[str, Any], designs: _DesignCalls
) -> None:
    uninterrupted = _learned(**params)
    state = _through_json(uninterrupted.save_state())
    designs.count = 0
    stored = _restored(state, **params)
    assert designs.count == 0  # no DARE on restore
    recomputed = _restored(_without_design(state), **params)
    assert designs.count == 1
    for block_seed in (3, 4):
        block = synthetic_revolutions(9, seed=block_seed, impact=2.0 * (block_seed - 3))
        expected = uninterrupted.score(block)
        for other in (stored, recomputed):
            got = other.score(block)
            np.testing.assert_array_equal(got.score, expected.score)
            np.testing.assert_array_equal(got.cdd, expected.cdd)
            np.testing.assert_array_equal(
                got.extras["residual_variance"], expected.extras["residual_variance"]
            )
    assert stored.save_state() == recomputed.save_state() == uninterrupted.save_state()


def test_a_state_saved_before_designs_were_kept_restores_and_gains_one(
    designs: _DesignCalls, caplog: pytest.LogCaptureFixture
) -> None:
    state = _through_json(_learned().save_state())
    designs.count = 0
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        restored = _restored(_without_design(state))
    assert designs.count == 1
    assert "holds none" in caplog.text
    assert _through_json(restored.save_state()) == state


def _edit_ar(state: dict[str, Any]) -> None:
    a = state["model"]["ar_coefficients"]
    a[0] = math.nextafter(a[0], 0.0)  # one ulp: another model


def _edit_sigma(state: dict[str, Any]) -> None:
    state["model"]["innovation_variance"] *= 1.0 + 1e-15


def _old_version(state: dict[str, Any]) -> None:
    state["model"]["design"]["version"] = 0


def _short_gain(state: dict[str, Any]) -> None:
    state["model"]["design"]["gain"] = state["model"]["design"]["gain"][:-1]


def _text_in_numerator(state: dict[str, Any]) -> None:
    state["model"]["design"]["numerator"][1] = "NaN"


def _no_inputs(state: dict[str, Any]) -> None:
    del state["model"]["design"]["inputs"]


def _not_a_mapping(state: dict[str, Any]) -> None:
    state["model"]["design"] = [1.0, 2.0]


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (_edit_ar, "another model"),
        (_edit_sigma, "another model"),
        (_old_version, "derivation version 0"),
        (_short_gain, "malformed"),
        (_text_in_numerator, "malformed"),
        (_no_inputs, "malformed"),
        (_not_a_mapping, "malformed"),
    ],
)
def test_a_design_that_does_not_belong_to_the_model_is_recomputed_and_logged(
    edit: Any, reason: str, designs: _DesignCalls, caplog: pytest.LogCaptureFixture
) -> None:
    state = _through_json(_learned().save_state())
    designs.count = 0
    edit(state)
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        restored = _restored(state)
    assert designs.count == 1
    assert reason in caplog.text and "recomputing" in caplog.text
    _assert_designed_from_its_model(restored)


def test_a_design_of_another_measurement_noise_is_recomputed(designs: _DesignCalls) -> None:
    # A state saved before contract v2 holds no parameters, so the envelope
    # cannot refuse a changed R: the design's own inputs must.
    state = _through_json(_learned().save_state())
    del state["params"]
    designs.count = 0
    restored = _restored(state, measurement_noise_ratio=0.5)
    assert designs.count == 1
    _assert_designed_from_its_model(restored)


def test_a_bumped_derivation_version_recomputes_every_saved_design(
    designs: _DesignCalls, monkeypatch: pytest.MonkeyPatch
) -> None:
    state = _through_json(_learned().save_state())
    monkeypatch.setattr(design_cache_module, "DESIGN_VERSION", 2)
    designs.count = 0
    _restored(state)
    assert designs.count == 1


def _assert_designed_from_its_model(detector: OptimalFilterDetector) -> None:
    model, filt = detector.model_, detector._filter
    assert model is not None and filt is not None
    noise = detector.measurement_noise_ratio * model.sigma_v2
    fresh = design_residual_filter(companion_form(model.a, model.sigma_v2, noise))
    np.testing.assert_array_equal(filt.gain, fresh.gain)
    np.testing.assert_array_equal(filt.b, fresh.numerator)
    np.testing.assert_array_equal(filt.a, fresh.denominator)


def _plain_finite(value: Any, where: str = "state") -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            assert isinstance(key, str), where
            _plain_finite(item, f"{where}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _plain_finite(item, f"{where}[{i}]")
    elif isinstance(value, float):
        assert math.isfinite(value), where
    else:
        assert value is None or type(value) in (str, int, bool), f"{where}: {type(value)}"


@pytest.mark.parametrize("params", [{}, {"order": 12, "measurement_noise": 2.0}])
def test_the_state_with_its_design_is_plain_finite_json(params: dict[str, Any]) -> None:
    state = _learned(**params).save_state()
    _plain_finite(state)
    assert _through_json(state) == state
    design = state["model"]["design"]
    order = state["model"]["order"]
    assert len(design["gain"]) == order
    assert len(design["numerator"]) == len(design["denominator"]) == order + 1
    assert design["inputs"]["ar_coefficients"] == state["model"]["ar_coefficients"]


def test_design_inputs_compare_by_bits() -> None:
    plus = DesignInputs(np.array([0.0, 0.5]), 1.0, 0.1)
    minus = DesignInputs(np.array([-0.0, 0.5]), 1.0, 0.1)
    assert plus.bits() != minus.bits()
    assert plus.bits() == DesignInputs(np.array([0.0, 0.5]), 1.0, 0.1).bits()

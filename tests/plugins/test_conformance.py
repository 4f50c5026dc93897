from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from gearwatch.plugins import Detector, DirectScoreDetector, Scores
from gearwatch.plugins.cepstrum import CepstrumDetector
from gearwatch.plugins.kurtosis import KurtosisDetector
from gearwatch.plugins.optimal_filter import OptimalFilterDetector
from gearwatch.plugins.testing import CHECKS, check_detector

FACTORIES: dict[str, Callable[[], Detector]] = {
    "optimal_filter": OptimalFilterDetector,
    "optimal_filter_relative": lambda: OptimalFilterDetector(relative=True),
    "optimal_filter_ar4": lambda: OptimalFilterDetector(order=4, fm=1.21),
    "kurtosis": KurtosisDetector,
    "cepstrum": lambda: CepstrumDetector(pinion_teeth=16, wheel_teeth=17),
}


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_builtin_detectors_conform(name: str, check: Callable[..., None]) -> None:
    check(FACTORIES[name])


class _ForgetfulDetector(DirectScoreDetector):
    """Broken on purpose: its saved state drops the learning scores."""

    kind = "forgetful"

    def _score(self, block: np.ndarray) -> Scores:
        return block.std(axis=1), {}

    def _save_model(self) -> dict[str, Any]:
        return {"learning_scores": [], "learning_extras": {}, "scorer": {}}


class _MutatingDetector(DirectScoreDetector):
    """Broken on purpose: it modifies the block it is given."""

    kind = "mutating"

    def _score(self, block: np.ndarray) -> Scores:
        scores = block.std(axis=1)
        return scores, {}

    def learn(self, block: np.ndarray) -> None:
        block *= 1.0001
        super().learn(block)


@pytest.mark.parametrize(
    ("factory", "message"),
    [(_ForgetfulDetector, "learning did not survive"), (_MutatingDetector, "modified its input")],
)
def test_kit_catches_broken_detectors(factory: Callable[[], Detector], message: str) -> None:
    with pytest.raises(AssertionError, match=message):
        check_detector(factory)

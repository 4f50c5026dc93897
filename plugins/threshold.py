"""The learning rule shared by every built-in detector: S_d = max · f_m.

The paper sets the threshold from the healthy learning period: the largest
score seen, times a "mechanical adaptation coefficient" f_m that absorbs the
slow rise of a healthy machine (lubricant warming). By default f_m is derived
from the same data as max/mean (the paper found 1.21 on its bench); a fixed
value can be configured. Applying one rule to every detector is what makes the
comparison between them fair.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError

__all__ = ["MaxMeanThreshold", "Threshold"]


@dataclass(frozen=True)
class Threshold:
    """A fitted threshold: the learning statistics and S_d derived from them."""

    max_: float
    mean_: float
    fm_: float
    threshold_: float
    count_: int

    def decide(self, scores: NDArray[np.float64]) -> NDArray[np.int8]:
        """C_dd per score: 1 where score ≥ S_d, else 0 (NaN scores decide 0)."""
        with np.errstate(invalid="ignore"):
            return (scores >= self.threshold_).astype(np.int8)

    def to_state(self) -> dict[str, Any]:
        """Plain data for a detector's saved state (built directly: this runs every commit)."""
        return {
            "max_": self.max_,
            "mean_": self.mean_,
            "fm_": self.fm_,
            "threshold_": self.threshold_,
            "count_": self.count_,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Threshold:
        """Rebuild from `to_state` output; raises `StateError` on missing keys."""
        try:
            return cls(
                max_=float(state["max_"]),
                mean_=float(state["mean_"]),
                fm_=float(state["fm_"]),
                threshold_=float(state["threshold_"]),
                count_=int(state["count_"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"threshold state is incomplete: {exc}") from exc


class MaxMeanThreshold:
    """Fit S_d = max · f_m on healthy scores, f_m = max/mean unless fixed.

    Parameters
    ----------
    fm : float or None
        Fixed mechanical adaptation coefficient (≥ 1). ``None`` derives it from
        the learning scores as max/mean.

    Examples
    --------
    >>> import numpy as np
    >>> t = MaxMeanThreshold().fit(np.array([1.0, 2.0, 3.0]))
    >>> round(t.fm_, 3), round(t.threshold_, 3)
    (1.5, 4.5)
    """

    def __init__(self, fm: float | None = None) -> None:
        if fm is not None and not (math.isfinite(fm) and fm >= 1.0):
            raise ValueError(f"fm must be a finite number >= 1 (or None for max/mean), got {fm!r}")
        self.fm = fm

    def fit(self, scores: NDArray[np.float64]) -> Threshold:
        """Fit on the finite learning scores; raises `ValueError` if there are none."""
        finite = scores[np.isfinite(scores)]
        if finite.size == 0:
            raise ValueError("no finite learning score: learn on more revolutions")
        max_ = float(finite.max())
        mean_ = float(finite.mean())
        if mean_ <= 0.0:
            raise ValueError(
                f"learning scores must be positive for a max/mean threshold (mean {mean_:g})"
            )
        fm = self.fm if self.fm is not None else max_ / mean_
        return Threshold(
            max_=max_, mean_=mean_, fm_=fm, threshold_=max_ * fm, count_=int(finite.size)
        )

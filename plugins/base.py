"""A base class that gives a detector the phases, the S_d rule and the state envelope.

A detector written on it supplies only what is its own: how to take in a
learning block, how to fit its model once learning ends (returning the
learning revolutions' scores), how to score a block, and its model state.
Everything the pipeline relies on (call order, block validation, the shared
threshold rule, the versioned state envelope) lives here once, so built-in and
third-party detectors behave alike. Using it is optional: the contract is
`gearwatch.plugins.detector.Detector`.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, DetectorResults, Phase, StateError
from gearwatch.plugins.threshold import MaxMeanThreshold, Threshold

__all__ = ["Scores", "ThresholdedDetector"]

Scores = tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]
"""Per-revolution scores and named extra values, as returned by the subclass hooks."""


class ThresholdedDetector(abc.ABC):
    """Learn, then score against S_d = max · f_m; subclasses implement the hooks.

    Parameters
    ----------
    fm : float or None
        Fixed f_m (≥ 1), or ``None`` to derive it as max/mean of the learning scores.
    """

    kind: ClassVar[str]
    """The detector's registered name, recorded in its state."""
    state_version: ClassVar[int] = 1
    """Bump when the model state layout changes; restore refuses other versions."""

    def __init__(self, *, fm: float | None = None) -> None:
        self._rule = MaxMeanThreshold(fm)
        self._phase = Phase.LEARNING
        self._threshold: Threshold | None = None
        self._samples_per_rev: int | None = None
        self._learned = 0

    # -- the Detector contract -------------------------------------------------

    @property
    def phase(self) -> Phase:
        """The current phase."""
        return self._phase

    @property
    def threshold(self) -> Threshold | None:
        """The fitted threshold, once learning has finished."""
        return self._threshold

    def learn(self, block: Block) -> None:
        """Take in healthy revolutions for the baseline."""
        if self._phase is not Phase.LEARNING:
            raise RuntimeError(f"{self.kind}: learning has finished; re-learn with a new detector")
        block = self._check_block(block)
        self._learn(block)
        self._learned += block.shape[0]

    def finish_learning(self) -> DetectorResults:
        """Fit the model and S_d; return the learning revolutions' scores."""
        if self._phase is not Phase.LEARNING:
            raise RuntimeError(f"{self.kind}: learning has already finished")
        if self._learned == 0:
            raise ValueError(f"{self.kind}: no revolution was learned")
        scores, extras = self._fit()
        self._threshold = self._rule.fit(scores)
        self._phase = Phase.MONITORING
        return DetectorResults(
            phase=Phase.LEARNING,
            score=scores,
            threshold=self._threshold.threshold_,
            cdd=np.zeros(scores.shape[0], dtype=np.int8),
            extras=extras,
        )

    def score(self, block: Block) -> DetectorResults:
        """Score monitored revolutions against S_d."""
        if self._threshold is None:
            raise RuntimeError(f"{self.kind}: score() called before finish_learning()")
        block = self._check_block(block)
        scores, extras = self._score(block)
        return DetectorResults(
            phase=Phase.MONITORING,
            score=scores,
            threshold=self._threshold.threshold_,
            cdd=self._threshold.decide(scores),
            extras=extras,
        )

    def save_state(self) -> dict[str, Any]:
        """The versioned state envelope around the subclass's model state."""
        return {
            "detector": self.kind,
            "version": self.state_version,
            "phase": self._phase.value,
            "samples_per_rev": self._samples_per_rev,
            "learned": self._learned,
            "threshold": None if self._threshold is None else self._threshold.to_state(),
            "model": self._save_model(),
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore a state saved by the same detector kind and version."""
        if state.get("detector") != self.kind:
            raise StateError(f"state belongs to {state.get('detector')!r}, not {self.kind!r}")
        if state.get("version") != self.state_version:
            raise StateError(
                f"{self.kind}: state version {state.get('version')!r} is not the supported "
                f"version {self.state_version}"
            )
        try:
            phase = Phase(state["phase"])
            spr = state["samples_per_rev"]
            learned = int(state["learned"])
            threshold = state["threshold"]
            model = state["model"]
        except (KeyError, ValueError, TypeError) as exc:
            raise StateError(f"{self.kind}: state is incomplete: {exc}") from exc
        if phase is Phase.MONITORING and threshold is None:
            raise StateError(f"{self.kind}: a monitoring state must hold a threshold")
        self._restore_model(model)
        self._phase = phase
        self._samples_per_rev = None if spr is None else int(spr)
        self._learned = learned
        self._threshold = None if threshold is None else Threshold.from_state(threshold)

    # -- hooks for subclasses ----------------------------------------------------

    @abc.abstractmethod
    def _learn(self, block: Block) -> None:
        """Take in a validated learning block."""

    @abc.abstractmethod
    def _fit(self) -> Scores:
        """Fit the model on what was learned; return the learning revolutions' scores."""

    @abc.abstractmethod
    def _score(self, block: Block) -> Scores:
        """Score a validated block with the fitted model."""

    @abc.abstractmethod
    def _save_model(self) -> dict[str, Any]:
        """The model (and learning buffers) as JSON-compatible data."""

    @abc.abstractmethod
    def _restore_model(self, model: Mapping[str, Any]) -> None:
        """Restore `_save_model` output; raise `StateError` if it does not fit."""

    # -- shared helpers ------------------------------------------------------------

    @property
    def samples_per_rev(self) -> int | None:
        """Row length fixed by the first block seen (``None`` before any)."""
        return self._samples_per_rev

    def _check_block(self, block: Block) -> Block:
        arr = np.asarray(block, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ValueError(
                f"{self.kind}: expected a 2-D block of revolutions, got shape {arr.shape}"
            )
        if self._samples_per_rev is None:
            self._samples_per_rev = int(arr.shape[1])
        elif arr.shape[1] != self._samples_per_rev:
            raise ValueError(
                f"{self.kind}: revolution has {arr.shape[1]} samples, this detector "
                f"was started on {self._samples_per_rev}"
            )
        return arr


class DirectScoreDetector(ThresholdedDetector):
    """A detector whose score needs no fitted model (kurtosis, cepstrum).

    Learning scores each block at once and keeps only the scores, so its
    memory is a few floats per learned revolution rather than the samples.
    Subclasses implement `_score`, and `_save_scorer`/`_restore_scorer` for any
    memory the score itself carries (a window of past revolutions).
    """

    def __init__(self, *, fm: float | None = None) -> None:
        super().__init__(fm=fm)
        self._learning_scores: list[float] = []
        self._learning_extras: dict[str, list[float]] = {}

    def _learn(self, block: Block) -> None:
        scores, extras = self._score(block)
        self._learning_scores.extend(scores.tolist())
        for name, values in extras.items():
            self._learning_extras.setdefault(name, []).extend(values.tolist())

    def _fit(self) -> Scores:
        scores = np.array(self._learning_scores, dtype=np.float64)
        extras = {k: np.array(v, dtype=np.float64) for k, v in self._learning_extras.items()}
        self._learning_scores, self._learning_extras = [], {}
        return scores, extras

    def _save_model(self) -> dict[str, Any]:
        return {
            # NaN (a score not yet computable) is stored as null: strict JSON everywhere
            "learning_scores": [s if np.isfinite(s) else None for s in self._learning_scores],
            "learning_extras": {
                k: [x if np.isfinite(x) else None for x in v]
                for k, v in self._learning_extras.items()
            },
            "scorer": self._save_scorer(),
        }

    def _restore_model(self, model: Mapping[str, Any]) -> None:
        try:
            scores = [float("nan") if s is None else float(s) for s in model["learning_scores"]]
            extras = {
                str(k): [float("nan") if x is None else float(x) for x in v]
                for k, v in model["learning_extras"].items()
            }
            scorer = model["scorer"]
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateError(f"{self.kind}: model state is incomplete: {exc}") from exc
        self._restore_scorer(scorer)
        self._learning_scores, self._learning_extras = scores, extras

    def _save_scorer(self) -> dict[str, Any]:
        """Memory the score carries between blocks; none by default."""
        return {}

    def _restore_scorer(self, scorer: Mapping[str, Any]) -> None:
        """Restore `_save_scorer` output; nothing by default."""

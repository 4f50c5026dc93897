"""The base classes of contract v2: phases, policy, severity and state, around a scorer.

A detector written on them supplies only what is its own, as public methods:
how to take in a learning block (`~ThresholdedDetector.learn_block`), how to
fit its model once learning ends and score the learning revolutions
(`~ThresholdedDetector.fit_model`), how to score a block
(`~ThresholdedDetector.score_block`), and its model state
(`~ThresholdedDetector.model_state` / `~ThresholdedDetector.restore_model`).
Everything the pipeline relies on (call order, block validation, the
threshold policy, C_dd, the severity, the versioned state envelope with the
parameters it was learned with) lives here once, so built-in and third-party
detectors behave alike. The detector never sees its threshold policy.
Using these classes is optional: the contract is
`gearwatch.plugins.detector.Detector`.

One more method is optional, for diagnostics: `~ThresholdedDetector.evidence`
returns JSON data describing the detector's current state (for a TSA
detector: the TSA, its residual and difference signals, the order spectrum
and the orders it names, the latest indicator values), which the server keeps
for flagged revolutions and ``gearwatch inspect`` plots
(``docs/diagnostics.md``). The default returns ``None``: the server then
records only the score, S_d and severity of the flagged revolution. A
detector implementing the protocol directly may define it too; the server
looks for the method.
"""

from __future__ import annotations

import abc
import inspect
import json
from collections.abc import Mapping
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, DetectorResults, Phase, StateError
from gearwatch.plugins.spec import API_VERSION, V1_RENAMES, check_api_version
from gearwatch.plugins.threshold import (
    MaxMeanPolicy,
    Threshold,
    ThresholdPolicy,
    policy_from_config,
    severity_of,
)

__all__ = ["DirectScoreDetector", "Scores", "ThresholdedDetector", "apply_threshold_config"]

Scores = tuple[NDArray[np.float64], dict[str, NDArray[np.float64]]]
"""Per-revolution scores and named extra values (each one float per revolution)."""

_THRESHOLD_KEY = "threshold"
"""The key of `ThresholdedDetector.params` that holds the threshold policy's configuration."""


def _plain(value: Any) -> Any:
    """``value`` as JSON would give it back (tuples become lists), for comparing parameters."""
    return json.loads(json.dumps(value))


def _legacy_hooks(cls: type) -> list[str]:
    """The v1 hooks ``cls`` defines without the v2 method that replaces them."""
    mine = [k for k in cls.__mro__ if k.__module__ != __name__ and k is not object]
    return [
        old
        for old, new in V1_RENAMES.items()
        if any(old in vars(k) for k in mine) and not any(new in vars(k) for k in mine)
    ]


class ThresholdedDetector(abc.ABC):
    """Learn, fit, then score against the S_d of a threshold policy.

    Subclasses implement `learn_block`, `fit_model`, `score_block`,
    `model_state` and `restore_model`, and store each keyword argument of
    their ``__init__`` as an attribute of the same name (`params` reads them).

    Parameters
    ----------
    fm : float or None
        The paper's rule with a fixed f_m (≥ 1); ``None`` derives f_m as
        max/mean of the learning scores. Another policy is set with
        `set_threshold_policy` (the pipeline's ``threshold:`` key).
    """

    kind: ClassVar[str]
    """The name the detector is registered under, recorded in its state."""
    api_version: ClassVar[int] = API_VERSION
    """The contract version this class implements (`gearwatch.plugins.spec.API_VERSION`)."""
    state_version: ClassVar[int] = 1
    """Bump when the model state layout changes; restore refuses other versions."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if _legacy_hooks(cls) and "api_version" not in vars(cls):
            cls.api_version = 1  # refused, with the renames, when instantiated

    def __new__(cls, *args: Any, **kwargs: Any) -> Self:
        """Refuse a subclass written for another contract version before anything else."""
        check_api_version(cls)
        return super().__new__(cls)

    def __init__(self, *, fm: float | None = None) -> None:
        self.fm = fm
        self._policy: ThresholdPolicy = MaxMeanPolicy(fm)
        self._policy_set = False
        self._params: dict[str, Any] | None = None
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

    @property
    def threshold_policy(self) -> ThresholdPolicy:
        """The policy that fits S_d when learning ends."""
        return self._policy

    def set_threshold_policy(self, policy: ThresholdPolicy) -> None:
        """Use ``policy`` instead of the paper's rule; only before learning ends.

        Raises `ValueError` if ``fm`` was given too (it is the ``max_mean``
        policy's parameter: give it there) and `RuntimeError` once learning
        has finished.
        """
        if self._threshold is not None:
            raise RuntimeError(f"{self.kind}: the threshold is fitted; re-learn to change policy")
        if self.fm is not None:
            raise ValueError(
                f"{self.kind}: fm={self.fm} is the max_mean policy's parameter; with a "
                "threshold policy configured, give it there "
                "(threshold: {policy: max_mean, fm: ...}) and drop it from params"
            )
        self._policy = policy
        self._policy_set = True
        self._params = None

    def params(self) -> dict[str, Any]:
        """The resolved parameters: each ``__init__`` keyword, read back, and the policy.

        They are stored in the state; `restore_state` refuses a state learned
        with other parameters. Override only if an argument is not kept under
        its own name; the result must be JSON-compatible and must not change
        after construction.
        """
        if self._params is None:
            params: dict[str, Any] = {}
            for name, p in inspect.signature(type(self).__init__).parameters.items():
                if name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                    continue
                if not hasattr(self, name):
                    raise TypeError(
                        f"{type(self).__qualname__}: params() reads each __init__ argument "
                        f"from the attribute of the same name: store self.{name}, or "
                        "override params()"
                    )
                params[name] = getattr(self, name)
            params[_THRESHOLD_KEY] = self._policy.config()
            self._params = _plain(params)
        return dict(self._params)

    def learn(self, block: Block) -> None:
        """Take in healthy revolutions for the baseline."""
        if self._phase is not Phase.LEARNING:
            raise RuntimeError(f"{self.kind}: learning has finished; re-learn with a new detector")
        block = self._check_block(block)
        self.learn_block(block)
        self._learned += block.shape[0]

    def finish_learning(self) -> DetectorResults:
        """Fit the model, then S_d by the policy; return the learning revolutions' results."""
        if self._phase is not Phase.LEARNING:
            raise RuntimeError(f"{self.kind}: learning has already finished")
        if self._learned == 0:
            raise ValueError(f"{self.kind}: no revolution was learned")
        scores, extras = self._checked(self.fit_model(), None, "fit_model")
        threshold = self._policy.fit(scores)
        self._threshold = threshold
        self._phase = Phase.MONITORING
        return DetectorResults(
            phase=Phase.LEARNING,
            score=scores,
            threshold=threshold.threshold_,
            cdd=np.zeros(scores.shape[0], dtype=np.int8),
            extras=extras,
            severity=self.severity_block(scores, threshold.decide(scores)),
        )

    def score(self, block: Block) -> DetectorResults:
        """Score monitored revolutions against S_d."""
        if self._threshold is None:
            raise RuntimeError(f"{self.kind}: score() called before finish_learning()")
        block = self._check_block(block)
        scores, extras = self._checked(self.score_block(block), block.shape[0], "score_block")
        cdd = self._threshold.decide(scores)
        return DetectorResults(
            phase=Phase.MONITORING,
            score=scores,
            threshold=self._threshold.threshold_,
            cdd=cdd,
            extras=extras,
            severity=self.severity_block(scores, cdd),
        )

    def save_state(self) -> dict[str, Any]:
        """The versioned state envelope around the subclass's model state."""
        return {
            "detector": self.kind,
            "api_version": self.api_version,
            "version": self.state_version,
            "params": self.params(),
            "phase": self._phase.value,
            "samples_per_rev": self._samples_per_rev,
            "learned": self._learned,
            "threshold": None if self._threshold is None else self._threshold.to_state(),
            "model": self.model_state(),
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore a state saved by the same kind, version and parameters.

        A state saved before contract v2 carries no parameters; it is
        accepted if its threshold came from the policy configured now.
        """
        if state.get("detector") != self.kind:
            raise StateError(f"state belongs to {state.get('detector')!r}, not {self.kind!r}")
        if state.get("version") != self.state_version:
            raise StateError(
                f"{self.kind}: state version {state.get('version')!r} is not the supported "
                f"version {self.state_version}"
            )
        if "params" in state:
            self._check_params(state["params"])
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
        fitted = None if threshold is None else Threshold.from_state(threshold)
        policy = self._policy.config()["policy"]
        if fitted is not None and fitted.policy_ != policy:
            raise StateError(
                f"{self.kind}: the saved threshold came from policy {fitted.policy_!r}, "
                f"configured is {policy!r}: re-learn the asset to change it"
            )
        self.restore_model(model)
        self._phase = phase
        self._samples_per_rev = None if spr is None else int(spr)
        self._learned = learned
        self._threshold = fitted

    def _check_params(self, saved: Any) -> None:
        if not isinstance(saved, Mapping):
            raise StateError(f"{self.kind}: state params are not a mapping: {saved!r}")
        mine = self.params()
        differ = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
        if differ:
            detail = "; ".join(
                f"{k}: saved {saved.get(k, '(none)')!r}, configured {mine.get(k, '(none)')!r}"
                for k in differ
            )
            raise StateError(
                f"{self.kind}: the state was learned with other parameters ({detail}); "
                "re-learn the asset to use the new ones"
            )

    # -- the extension points (contract v2) ----------------------------------------

    @abc.abstractmethod
    def learn_block(self, block: Block) -> None:
        """Take in a validated learning block (keep what `fit_model` needs)."""

    @abc.abstractmethod
    def fit_model(self) -> Scores:
        """Fit the model on what was learned; return the learning revolutions' scores.

        Called once, when learning ends. The scores may be NaN for revolutions
        that cannot be scored yet (a window not yet full); the rest must be
        finite.
        """

    @abc.abstractmethod
    def score_block(self, block: Block) -> Scores:
        """Score a validated block with the fitted model: one finite score per row."""

    @abc.abstractmethod
    def model_state(self) -> dict[str, Any]:
        """The model (or the learning buffer, mid-learning) as JSON-compatible data."""

    @abc.abstractmethod
    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output; raise `StateError` if it does not fit."""

    def evidence(self) -> Mapping[str, Any] | None:
        """What an analyst needs to read the current state when the detector alarms; none here.

        Optional. The server calls it after a block in which the detector
        flagged a revolution (at most once per asset and detector every few
        hundred revolutions), so it describes the state after the block's
        last revolution and must not change it. Return a mapping of JSON data
        (str keys; lists, str, int, float, bool, None; numpy arrays and
        scalars are accepted; NaN becomes null), tens of kilobytes at most: the
        server keeps at most 512 KiB encoded per record and drops a larger
        payload (the record then keeps only the score). A ``kind`` key names
        the layout; ``"tsa"``, the layout of the gear detectors'
        ``IndicatorStream.evidence``, is what ``gearwatch inspect`` plots.
        """
        return None

    def severity_block(
        self, scores: NDArray[np.float64], cdd: NDArray[np.int8]
    ) -> NDArray[np.float64] | None:
        """The severity of each scored revolution; the health index of `severity_of` by default.

        Override to report another index (or ``None`` for none). Whatever the
        mapping, it must reach 1.0 exactly where ``cdd`` is 1 and stay below
        it elsewhere: 1.0 is the alarm on every detector's scale, 0.75 the
        warning.
        """
        assert self._threshold is not None
        return severity_of(scores, self._threshold, cdd)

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

    def _checked(self, result: Any, rows: int | None, hook: str) -> Scores:
        """``result`` as `Scores`, or a `TypeError` saying what the hook returned wrong."""
        try:
            raw_scores, raw_extras = result
            scores = np.asarray(raw_scores, dtype=np.float64)
            extras = {str(k): np.asarray(v, dtype=np.float64) for k, v in raw_extras.items()}
        except (TypeError, ValueError, AttributeError) as exc:
            raise TypeError(
                f"{self.kind}.{hook}() must return (scores, extras): a float array and a "
                f"dict of float arrays ({exc})"
            ) from exc
        count = scores.shape[0] if rows is None and scores.ndim == 1 else rows
        if scores.ndim != 1 or scores.shape[0] != count:
            raise TypeError(
                f"{self.kind}.{hook}() returned scores of shape {scores.shape}, expected ({count},)"
            )
        for name, values in extras.items():
            if values.shape != scores.shape:
                raise TypeError(
                    f"{self.kind}.{hook}() returned extra {name!r} of shape {values.shape}, "
                    f"expected {scores.shape}"
                )
        return scores, extras


class DirectScoreDetector(ThresholdedDetector):
    """A detector whose score needs no fitted model (kurtosis, cepstrum, RMS).

    Learning scores each block at once and keeps only the scores, so its
    memory is a few floats per learned revolution rather than the samples.
    Subclasses implement `score_block`, and `scorer_state` / `restore_scorer`
    for any memory the score itself carries from block to block (a window of
    past revolutions).
    """

    def __init__(self, *, fm: float | None = None) -> None:
        super().__init__(fm=fm)
        self._learning_scores: list[float] = []
        self._learning_extras: dict[str, list[float]] = {}

    def learn_block(self, block: Block) -> None:
        """Score the learning block now and keep only its scores."""
        scores, extras = self._checked(self.score_block(block), block.shape[0], "score_block")
        self._learning_scores.extend(scores.tolist())
        for name, values in extras.items():
            self._learning_extras.setdefault(name, []).extend(values.tolist())

    def fit_model(self) -> Scores:
        """The scores kept while learning (there is no model to fit)."""
        scores = np.array(self._learning_scores, dtype=np.float64)
        extras = {k: np.array(v, dtype=np.float64) for k, v in self._learning_extras.items()}
        self._learning_scores, self._learning_extras = [], {}
        return scores, extras

    def model_state(self) -> dict[str, Any]:
        """The learning scores (NaN as null: strict JSON) and the scorer's memory."""
        return {
            "learning_scores": [s if np.isfinite(s) else None for s in self._learning_scores],
            "learning_extras": {
                k: [x if np.isfinite(x) else None for x in v]
                for k, v in self._learning_extras.items()
            },
            "scorer": self.scorer_state(),
        }

    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output."""
        try:
            scores = [float("nan") if s is None else float(s) for s in state["learning_scores"]]
            extras = {
                str(k): [float("nan") if x is None else float(x) for x in v]
                for k, v in state["learning_extras"].items()
            }
            scorer = state["scorer"]
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateError(f"{self.kind}: model state is incomplete: {exc}") from exc
        self.restore_scorer(scorer)
        self._learning_scores, self._learning_extras = scores, extras

    def scorer_state(self) -> dict[str, Any]:
        """Memory the score carries between blocks, as JSON-compatible data; none by default."""
        return {}

    def restore_scorer(self, state: Mapping[str, Any]) -> None:
        """Restore `scorer_state` output; raise `StateError` if it does not fit."""


def apply_threshold_config(detector: Any, config: Mapping[str, Any] | None) -> None:
    """Set the policy of ``config`` (a pipeline's ``threshold:`` mapping) on ``detector``.

    Raises `ValueError` if the configuration is wrong or the detector takes
    no policy (it is not built on `ThresholdedDetector` and has no
    ``set_threshold_policy``).
    """
    if config is None:
        return
    policy = policy_from_config(config)
    setter = getattr(detector, "set_threshold_policy", None)
    if setter is None:
        raise ValueError(
            f"detector {getattr(detector, 'kind', type(detector).__name__)!r} takes no "
            "threshold policy (it has no set_threshold_policy; build it on "
            "gearwatch.plugins.ThresholdedDetector)"
        )
    setter(policy)

"""``gear_health``: one fused health score over scale-free gear indicators.

The detector keeps the sliding TSA (`~gearwatch.plugins.gear_detectors.stream`)
and computes a set of indicators on it every ``hop`` revolutions. On the
healthy learning period it learns where each indicator sits and how they vary
together; a revolution's score is how far its indicator vector is from that
healthy cloud:

1. each indicator is taken in logs (they are positive ratios with right-skewed
   healthy spreads; in logs a relative change weighs the same at any level);
2. robust standardisation: ``z = (log x − median) / max(1.4826·MAD, floor)``,
   ``floor`` = 0.01 (a 1 % change): an indicator that barely moves on the
   healthy machine is not given unbounded weight;
3. a Mahalanobis distance with a Ledoit–Wolf shrinkage covariance of the
   learning z (shrunk towards a scaled identity by the Ledoit–Wolf 2004
   estimate of the optimal weight, so ~50 learning windows give a
   well-conditioned matrix for 4–8 indicators);
4. score = d² / k, k indicators: ≈ 1 on healthy windows (χ²_k / k if the
   z were Gaussian).

S_d comes from the ``false_alarm`` policy by default (pfa = 1e-3 per
revolution, its fit checked on the learning scores; see
`~gearwatch.plugins.false_alarm.FalseAlarmPolicy`); a pipeline's ``threshold:``
overrides it. Severity is score / S_d (0.75 warning, 1.0 alarm).

**Why these indicators by default.** Every default indicator is a ratio of
the TSA with itself, so a change of sensor gain or a proportional change of
load cancels in it: a ±2 % gain drift moves RMS by ±2 % (and NA4* by ±8 %)
but none of these. Raw RMS, TSA RMS and NA4* are therefore not in the default
set (they can be named in ``indicators``). Without ``teeth``: ``fm4`` and
``m6a`` of the difference signal (which then is the TSA without shaft
orders), ``tsa_crest`` and ``tsa_kurtosis``. With ``teeth``, ``fm4`` and
``m6a`` see the difference signal proper, and ``residual_kurtosis`` (NA4's
numerator over its own variance: scale-free), ``energy_ratio``,
``sideband_level`` and ``fm0`` join.

**Why ``teeth: auto`` by default.** Without the mesh order the difference
signal still holds the mesh, which dominates every indicator, and detection
is weak (on the simulator: first alarm day 7–12 or never over seeds 0–9,
against day 6 on every seed with the count). The count is often unknown
where the sensor is installed, while every gear writes its mesh comb into
the TSA; `~gearwatch.plugins.gear_detectors.teeth_probe` reads it from the
first learning window and falls back to the set without teeth when the comb
is not clear (`~gearwatch.plugins.gear.mesh_estimate` answers only then).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.base import Scores, ThresholdedDetector
from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.false_alarm import FalseAlarmPolicy
from gearwatch.plugins.gear_detectors.indicators import DEFAULT_HOP, DEFAULT_WINDOW
from gearwatch.plugins.gear_detectors.stream import NEED_TEETH, IndicatorStream, check_int
from gearwatch.plugins.gear_detectors.teeth_probe import AUTO, TeethProbe
from gearwatch.plugins.state_codec import decode_vector
from gearwatch.plugins.threshold import Threshold

__all__ = [
    "DEFAULT_PFA",
    "FUSABLE",
    "GearHealthDetector",
    "default_indicators",
    "ledoit_wolf",
]

_log = logging.getLogger(__name__)

DEFAULT_PFA = 1e-3
"""False-alarm probability per healthy revolution the default threshold is set for."""

CV_FOLDS = 5
"""Contiguous folds of the learning windows for the out-of-sample learning scores."""

SCALE_FLOOR = 0.01
"""Smallest robust scale of a log indicator (a 1 % change is one unit of z)."""

FUSABLE = (
    "fm4",
    "m6a",
    "m8a",
    "tsa_crest",
    "tsa_kurtosis",
    "residual_kurtosis",
    "energy_ratio",
    "sideband_level",
    "fm0",
    "tsa_rms",
    "na4",
)
"""Indicators ``gear_health`` can fuse (``na4`` is NA4*, normalised by the learning variance)."""

_NO_TEETH = ("fm4", "m6a", "tsa_crest", "tsa_kurtosis")
_WITH_TEETH = (
    "fm4",
    "m6a",
    "tsa_crest",
    "residual_kurtosis",
    "energy_ratio",
    "sideband_level",
    "fm0",
)


def default_indicators(teeth: int | None) -> tuple[str, ...]:
    """The default set: scale-free indicators, the mesh-dependent ones only with ``teeth``.

    Examples
    --------
    >>> default_indicators(None)
    ('fm4', 'm6a', 'tsa_crest', 'tsa_kurtosis')
    >>> len(default_indicators(20))
    7
    """
    return _WITH_TEETH if teeth is not None else _NO_TEETH


def ledoit_wolf(
    z: NDArray[np.float64], *, effective: float | None = None
) -> tuple[NDArray[np.float64], float]:
    """Ledoit–Wolf shrinkage covariance of the rows of ``z`` (n samples × k) and its weight.

    ``Σ = (1 − δ)·S + δ·μI`` with S the sample covariance (1/n), μ = tr(S)/k
    and δ the estimate of Ledoit and Wolf, "A well-conditioned estimator for
    large-dimensional covariance matrices", J. Multivariate Anal. 88, 2004.
    Their δ assumes independent rows; ``effective`` is the number of
    independent rows the n are worth (sliding-window values overlap), and
    scales the estimated error of S by n / ``effective``.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> cov, weight = ledoit_wolf(rng.standard_normal((50, 4)))
    >>> cov.shape, 0.0 <= weight <= 1.0
    ((4, 4), True)
    """
    n, k = z.shape
    centred = z - z.mean(axis=0)
    sample = centred.T @ centred / n
    mu = float(np.trace(sample)) / k
    target = mu * np.eye(k)
    d2 = float(np.sum((sample - target) ** 2))
    outer = np.einsum("ni,nj->nij", centred, centred)
    b2 = float(np.sum((outer - sample) ** 2)) / (n * n)
    if effective is not None:
        b2 *= n / max(min(effective, n), 1.0)
    weight = 1.0 if d2 <= 0 else min(b2, d2) / d2
    return (1.0 - weight) * sample + weight * target, weight


class GearHealthDetector(ThresholdedDetector):
    """Fused gear health: Mahalanobis distance² / k of robust-standardised log indicators.

    Parameters
    ----------
    indicators : sequence of str or None
        Indicators to fuse, from `FUSABLE`; ``None`` for `default_indicators`.
        Those in `~gearwatch.plugins.gear_detectors.stream.NEED_TEETH` need ``teeth``.
    window : int
        Revolutions in the TSA.
    hop : int
        Compute the indicators every ``hop`` revolutions (the ones between
        repeat the last score); learning computes at every revolution once
        the window is full (the first ``window − 1`` are pending).
    teeth : int, ``"auto"`` or None
        Tooth count of the gear on the monitored shaft. ``"auto"`` (the
        default: a sound first choice on an unknown gearbox) reads it
        from the TSA of the first ``window`` learning revolutions
        (`~gearwatch.plugins.gear_detectors.teeth_probe`; with ``indicators``
        given it means None): the mesh-dependent
        indicators join when the TSA shows a clear mesh comb, else the set is
        that of None; `teeth_` and the info log say which. None runs the
        indicators that need no tooth count (recordings that are already
        synchronous averages or residuals, a TSA whose mesh is not the
        concern).
    shaft_harmonics, sidebands : int
        As in `~gearwatch.plugins.gear.gear_signals`.

    The threshold policy is ``false_alarm`` with ``pfa`` = `DEFAULT_PFA` unless
    the pipeline configures another (``threshold: {policy: false_alarm, pfa:
    1e-4}``, say).
    """

    kind = "gear_health"
    state_version = 1

    def __init__(
        self,
        *,
        indicators: Sequence[str] | None = None,
        window: int = DEFAULT_WINDOW,
        hop: int = DEFAULT_HOP,
        teeth: int | str | None = AUTO,
        shaft_harmonics: int = 10,
        sidebands: int = 1,
    ) -> None:
        super().__init__()
        if teeth == AUTO and indicators is not None:
            teeth = None  # a chosen set is computed as chosen: give teeth for the mesh ones
        self.window, self.hop, self.teeth = window, hop, teeth
        self.shaft_harmonics, self.sidebands = shaft_harmonics, sidebands
        self.indicators: list[str] = []
        self._stream: IndicatorStream | None = None
        self._probe: TeethProbe | None = None
        if teeth == AUTO:
            check_int("window", window, minimum=1)
            check_int("shaft_harmonics", shaft_harmonics, minimum=0)
            self._probe = TeethProbe(window=window, shaft_harmonics=shaft_harmonics)
        else:
            if isinstance(teeth, str):
                raise ValueError(
                    f"gear_health: teeth must be an integer, null or 'auto', got {teeth!r}"
                )
            self._build(indicators, teeth)
        self.set_threshold_policy(FalseAlarmPolicy(pfa=DEFAULT_PFA))
        self._learning: list[list[float]] = []
        self.na4_variance_: float | None = None
        self.location_: NDArray[np.float64] | None = None
        self.scale_: NDArray[np.float64] | None = None
        self.precision_: NDArray[np.float64] | None = None
        self.shrinkage_: float | None = None

    def params(self) -> dict[str, Any]:
        """As the base class; with ``teeth: auto`` the indicator set is not a parameter.

        It is what the probe found (state, not configuration), so the
        parameters say ``indicators: None``, as configured, before and after.
        """
        params = super().params()
        return {**params, "indicators": None} if self.teeth == AUTO else params

    @property
    def teeth_(self) -> int | None:
        """The tooth count in use: the configured one, or what ``teeth: auto`` found (or None)."""
        return None if self._stream is None else self._stream.teeth

    def _build(self, indicators: Sequence[str] | None, teeth: int | None) -> None:
        """Check the indicator set for ``teeth`` and build the stream that computes it."""
        chosen = default_indicators(teeth) if indicators is None else tuple(indicators)
        if isinstance(indicators, str) or not chosen or len(set(chosen)) != len(chosen):
            raise ValueError(
                f"gear_health: indicators must be a list of distinct names, got {indicators!r}"
            )
        unknown = sorted(set(chosen) - set(FUSABLE))
        if unknown:
            raise ValueError(
                f"gear_health: unknown indicators {unknown} (known: {', '.join(FUSABLE)})"
            )
        needing = sorted(set(chosen) & NEED_TEETH)
        if teeth is None and needing:
            raise ValueError(
                f"gear_health: {', '.join(needing)} need the tooth count of the "
                "monitored gear: set teeth, or leave them out of indicators"
            )
        raw = [n for n in chosen if n != "na4"]
        if "na4" in chosen:
            raw += ["residual_m2", "residual_m4"]
        try:
            self._stream = IndicatorStream(
                dict.fromkeys(raw),
                window=self.window,
                hop=self.hop,
                teeth=teeth,
                shaft_harmonics=self.shaft_harmonics,
                sidebands=self.sidebands,
            )
        except ValueError as exc:
            raise ValueError(f"gear_health: {exc}") from None
        self.indicators = list(chosen)

    def _ready(self) -> IndicatorStream:
        """The stream; before ``teeth: auto`` has resolved there is none to score with."""
        if self._stream is None:
            raise ValueError(
                f"gear_health: teeth auto: the first {self.window} revolutions are not in yet"
            )
        return self._stream

    def _vectors(self, values: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
        """The indicator vectors (rows × k) in ``indicators`` order, NA4* from its moments."""
        columns = []
        for name in self.indicators:
            if name == "na4":
                v = self.na4_variance_ or 0.0
                m4 = values["residual_m4"]
                columns.append(m4 / (v * v) if v > 0 else np.zeros_like(m4))
            else:
                columns.append(values[name])
        return np.stack(columns, axis=1)

    def _z(self, vectors: NDArray[np.float64]) -> NDArray[np.float64]:
        assert self.location_ is not None and self.scale_ is not None
        logs = np.log(np.maximum(vectors, 1e-12))
        return (logs - self.location_) / self.scale_

    def _distance(self, vectors: NDArray[np.float64]) -> NDArray[np.float64]:
        assert self.precision_ is not None
        z = self._z(vectors)
        score: NDArray[np.float64] = np.einsum("ni,ij,nj->n", z, self.precision_, z)
        return score / len(self.indicators)

    # -- the contract ------------------------------------------------------------------

    def learn_block(self, block: Block) -> None:
        """Update the TSA; keep the raw indicator values of every learning revolution.

        With ``teeth: auto`` the first ``window`` revolutions are held until
        their TSA names the mesh order, then learned on as if it had been given.
        """
        if self._probe is not None and not self._probe.resolved:
            window, block = self._probe.take(np.asarray(block, dtype=np.float64))
            if window is None:
                return
            self._build(None, self._probe.teeth)
            self._learn_rows(window)
        if block.shape[0]:
            self._learn_rows(block)

    def _learn_rows(self, block: NDArray[np.float64]) -> None:
        stream = self._ready()
        values, _ = stream.update(block, hop=1)
        self._learning.extend(np.stack([values[n] for n in stream.names], axis=1).tolist())

    def _fit(self, vectors: NDArray[np.float64], revolutions: int) -> None:
        """Standardisation and shrinkage covariance from finite learning vectors."""
        logs = np.log(np.maximum(vectors, 1e-12))
        self.location_ = np.median(logs, axis=0)
        mad = 1.4826 * np.median(np.abs(logs - self.location_), axis=0)
        self.scale_ = np.maximum(mad, SCALE_FLOOR)
        # windows computed at every learning revolution overlap: only about
        # one in `window` is independent of the others
        effective = max(revolutions / self.window, 1.0)
        cov, self.shrinkage_ = ledoit_wolf(self._z(vectors), effective=effective)
        self.precision_ = np.asarray(np.linalg.inv(cov), dtype=np.float64)

    def fit_model(self) -> Scores:
        """Fit on every learning window; score each by a model fitted without its fold.

        The learning scores the threshold policy sees are out of sample: the
        finite learning windows are cut into `CV_FOLDS` contiguous folds and
        each fold is scored by the standardisation and covariance fitted on
        the others (scored in sample, a model fitted on a few overlapping
        windows finds them closer than it will find the next healthy ones,
        and S_d comes out low). The model kept is fitted on all of them.
        """
        names = self._ready().names
        raw = np.array(self._learning, dtype=np.float64).reshape(-1, len(names))
        values = {n: raw[:, i] for i, n in enumerate(names)}
        finite = np.isfinite(raw).all(axis=1)
        count = int(finite.sum())
        if count < 2 * CV_FOLDS:
            raise ValueError(
                f"gear_health: learning needs at least window - 1 + {2 * CV_FOLDS} = "
                f"{self.window - 1 + 2 * CV_FOLDS} revolutions (got {raw.shape[0]})"
            )
        if "na4" in self.indicators:
            self.na4_variance_ = float(np.mean(values["residual_m2"][finite]))
        vectors = self._vectors(values)
        usable = vectors[finite]
        held_out = np.empty(count)
        folds = np.array_split(np.arange(count), CV_FOLDS)
        for fold in folds:
            rest = np.setdiff1d(np.arange(count), fold)
            self._fit(usable[rest], rest.size)
            held_out[fold] = self._distance(usable[fold])
        self._fit(usable, count)
        self._learning = []
        scores = np.full(raw.shape[0], np.nan)
        scores[finite] = held_out
        _log.info(
            "gear_health: fused %s (teeth %s) over %d learning windows, shrinkage %.2f",
            ", ".join(self.indicators),
            self.teeth_ if self.teeth != AUTO else f"auto: {self.teeth_}",
            count,
            self.shrinkage_,
        )
        return scores, {n: vectors[:, i] for i, n in enumerate(self.indicators)}

    def score_block(self, block: Block) -> Scores:
        """d²/k per revolution, each indicator's value as an extra."""
        stream = self._ready()
        if stream.names == tuple(self.indicators):  # no NA4*: the stream's values are the vectors
            vectors, _ = stream.update_rows(block)
        else:
            vectors = self._vectors(stream.update(block)[0])
        extras = {n: vectors[:, i] for i, n in enumerate(self.indicators)}
        return self._distance(vectors), extras

    def severity_block(
        self, scores: NDArray[np.float64], cdd: NDArray[np.int8]
    ) -> NDArray[np.float64] | None:
        """Severity = score / S_d: 1.0 at the threshold, 0.75 a warning (exact at the alarm)."""
        threshold: Threshold | None = self.threshold
        if threshold is None or not threshold.threshold_ > 0:
            return super().severity_block(scores, cdd)
        with np.errstate(invalid="ignore"):
            ratio = np.maximum(scores / threshold.threshold_, 0.0)
            below = float(np.nextafter(1.0, 0.0))
            return np.where(cdd == 1, np.maximum(ratio, 1.0), np.minimum(ratio, below))

    def evidence(self) -> dict[str, Any] | None:
        """The stream's TSA evidence, with the fused indicators and where each stands.

        `~gearwatch.plugins.gear_detectors.stream.IndicatorStream.evidence`,
        its ``indicators`` replaced by the fused ones (NA4* included), and once
        fitted ``healthy`` (each indicator's learning median, back from logs)
        and ``z`` (its robust z of step 2): the indicator with the largest
        |z| is the one that moved the score, which the score alone does not say.
        """
        if self._stream is None:
            return None
        evidence = self._stream.evidence()
        if evidence is None:
            return None
        raw = self._stream.last_values()
        vector = self._vectors({n: np.array([v]) for n, v in raw.items()})
        evidence["indicators"] = dict(zip(self.indicators, vector[0].tolist(), strict=True))
        if self.location_ is not None:
            z = self._z(vector)[0]
            healthy = np.exp(self.location_)
            evidence["healthy"] = dict(zip(self.indicators, healthy.tolist(), strict=True))
            evidence["z"] = dict(zip(self.indicators, z.tolist(), strict=True))
        return evidence

    def model_state(self) -> dict[str, Any]:
        """The stream, the learning values (mid-learning) or the fitted standardisation."""
        fitted = None
        if self.precision_ is not None:
            assert self.location_ is not None and self.scale_ is not None
            fitted = {
                "location": self.location_.tolist(),
                "scale": self.scale_.tolist(),
                "precision": self.precision_.tolist(),
                "shrinkage": self.shrinkage_,
                "na4_variance": self.na4_variance_,
            }
        return {
            "teeth_probe": None if self._probe is None else self._probe.state_dict(),
            "indicators": list(self.indicators),
            "stream": None if self._stream is None else self._stream.state_dict(),
            "learning": [[v if np.isfinite(v) else None for v in row] for row in self._learning],
            "fitted": fitted,
        }

    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output; another indicator set is refused."""
        self._restore_probe(state.get("teeth_probe"))
        k = len(self.indicators)
        try:
            if list(state["indicators"]) != self.indicators:
                raise StateError(
                    f"gear_health: state fuses {state['indicators']}, configured {self.indicators}"
                )
            learning = [
                [float("nan") if v is None else float(v) for v in row] for row in state["learning"]
            ]
            fitted = state["fitted"]
            if self._stream is not None:
                self._stream.restore(state["stream"])
            if fitted is None:
                self.location_ = self.scale_ = self.precision_ = None
                self.shrinkage_ = self.na4_variance_ = None
            else:
                self.location_ = decode_vector(fitted["location"], k)
                self.scale_ = decode_vector(fitted["scale"], k)
                precision = np.array(fitted["precision"], dtype=np.float64)
                if precision.shape != (k, k) or not np.isfinite(precision).all():
                    raise StateError(f"gear_health: precision matrix has shape {precision.shape}")
                self.precision_ = precision
                self.shrinkage_ = float(fitted["shrinkage"])
                v = fitted["na4_variance"]
                self.na4_variance_ = None if v is None else float(v)
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, StateError):
                raise
            raise StateError(f"gear_health: model state is incomplete: {exc}") from exc
        self._learning = learning

    def _restore_probe(self, probe: Any) -> None:
        """``teeth: auto``: the probe's state, and the stream for the teeth it resolved to."""
        if (probe is None) != (self._probe is None):
            raise StateError(
                "gear_health: the state was learned with "
                f"{'teeth: auto' if probe is not None else 'a fixed tooth count'}, "
                f"the detector has teeth {self.teeth!r}"
            )
        if self._probe is None:
            return
        self._probe.restore(probe)
        self._stream, self.indicators = None, []
        if self._probe.resolved:
            self._build(None, self._probe.teeth)

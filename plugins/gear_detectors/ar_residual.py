"""``optimal_filter_residual``: the paper's optimal filter on the synchronous residual.

The optimal filter (`~gearwatch.plugins.optimal_filter`) fits an AR(n) model
to the raw vibration. On a gearbox most of that signal is the deterministic
meshing pattern, which a low-order AR model cannot predict: σ_r² then measures
mostly how badly the model follows the mesh, and a fault must outgrow that.
This detector asks whether the paper's idea works once the deterministic part
is taken out. Each revolution y is replaced by its synchronous residual

    e = y − regular(TSA),

the TSA being the sliding synchronous average of the last ``window``
revolutions (`~gearwatch.plugins.gear.SynchronousAverager`) and ``regular``
its shaft orders, mesh harmonics and their sidebands
(`~gearwatch.plugins.gear.regular_signal`). On e the optimal filter runs as
it does on y: AR(n) identified by Yule–Walker / Levinson–Durbin on the
learning period, the converged Kalman filter, σ_r² per revolution, and S_d by
the pipeline's threshold policy (the paper's max · f_m unless ``threshold:``
says otherwise).

Only the regular signal is subtracted, not the whole TSA: a tooth fault
repeats every revolution, so a sliding TSA takes it in within ``window``
revolutions, and subtracting all of it would erase the fault it is meant to
reveal. What the regular signal takes of a localised impact is its part on the
few regular orders; the broadband rest stays in e.

Without ``teeth`` the regular signal is the shaft orders ``1..shaft_harmonics``
alone: the mesh then stays in e and the detector is close to the plain optimal
filter. Give ``teeth`` for the point of the detector.

Schedule (that of `~gearwatch.plugins.gear_detectors.stream.IndicatorStream`):
the regular signal is recomputed from the TSA ending at revolution c (counted
from 1 since the start) for c = ``window``, ``window + hop``, …, and
subtracted from revolutions c … c + hop − 1. Per revolution the cost is then
the averager's running sum, one vector subtraction and the optimal filter's
fixed linear filter; one rFFT/irFFT pair is spent every ``hop`` revolutions.
The points are counted from the first revolution, so how the stream is cut
into blocks changes nothing.

The first ``window − 1`` revolutions are pending. A TSA over k < ``window``
revolutions holds 1/k of each one's noise on the regular orders (at k = 1 it
*is* the revolution), so subtracting its regular signal would strip the
revolution of part of its own noise, and their σ_r² would sit below every
later one, biasing the identification and f_m. They get NaN scores, which the
threshold policy ignores, and are not identified on: learn on at least
``window`` revolutions, better many more. From then on the subtracted regular
signal carries σ²/``window`` of noise on its orders (about 1 % more noise in e
with a 20-tooth gear, 1,200 samples a revolution and the default window),
the same for learning and monitoring.

A sudden change of the deterministic part (a load step, a re-mounted sensor)
is followed, for up to ``window + hop − 1`` revolutions, by the regular signal
of before: σ_r² shows the difference until the TSA has caught up. A slow change
passes through.

With ``relative=True`` the score is σ_r² over the variance of the revolution
*as measured* (not of e): the mesh makes that denominator steady, so a gain
change cancels while a fault, which raises σ_r² far more than the revolution's
total variance, still shows. (Over e's own variance the ratio would barely move
for a white e: the filter cannot predict it, healthy or not.)
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.base import Scores, ThresholdedDetector
from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.gear import DEFAULT_SHAFT_HARMONICS, SynchronousAverager, regular_signal
from gearwatch.plugins.gear_detectors.indicators import DEFAULT_HOP, DEFAULT_WINDOW
from gearwatch.plugins.gear_detectors.stream import check_stream_params
from gearwatch.plugins.optimal_filter import ARModel, OptimalFilterDetector
from gearwatch.plugins.state_codec import decode_array, encode_array

__all__ = ["OptimalFilterResidualDetector", "SynchronousResidualStream"]


class SynchronousResidualStream:
    """Revolutions minus the regular signal of their sliding TSA, refreshed every ``hop``.

    Parameters
    ----------
    window : int
        Revolutions in the TSA, ≥ 1.
    hop : int
        Revolutions between two recomputations of the regular signal, ≥ 1.
    teeth : int or None
        Tooth count of the gear on the monitored shaft; ``None`` keeps the
        shaft orders only in the regular signal.
    shaft_harmonics, sidebands : int
        As in `~gearwatch.plugins.gear.regular_signal`.

    Examples
    --------
    >>> n = np.arange(64)
    >>> mesh = np.cos(2 * np.pi * 8 * n / 64)
    >>> s = SynchronousResidualStream(window=2, hop=1, teeth=8, shaft_harmonics=2)
    >>> residual, start = s.update(np.stack([mesh + 1.0, mesh + 1.0, mesh + 1.0]))
    >>> start, residual.shape, bool(np.allclose(residual, 1.0))
    (1, (2, 64), True)
    """

    def __init__(
        self,
        *,
        window: int,
        hop: int,
        teeth: int | None,
        shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
        sidebands: int = 1,
    ) -> None:
        check_stream_params(window, hop, teeth, shaft_harmonics, sidebands)
        self.window, self.hop, self.teeth = window, hop, teeth
        self.shaft_harmonics, self.sidebands = shaft_harmonics, sidebands
        self._averager: SynchronousAverager | None = None
        self._regular: NDArray[np.float64] | None = None

    @property
    def seen(self) -> int:
        """Revolutions taken in so far, pending ones included."""
        return 0 if self._averager is None else self._averager.seen

    def update(self, block: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
        """Take in revolutions; return the synchronous residual of the ready ones.

        Returns
        -------
        residual : ndarray, shape (rows − start, p)
            ``block[start:]`` minus the regular signal in force at each row.
        start : int
            Rows of the block that were still pending (the TSA not yet over a
            full window); always 0 once ``window`` revolutions have been seen.
        """
        rows, p = block.shape
        if self._averager is None:
            self._averager = SynchronousAverager(window=self.window, samples_per_rev=p)
        first = self._averager.seen + 1  # 1-based count of the block's first revolution
        tsa = self._averager.update(block)
        start = min(max(self.window - first, 0), rows)
        ready, ready_tsa = block[start:], tsa[start:]
        # ready row i has count first + start + i; refreshes where (count − window) % hop == 0
        offset = (first + start - self.window) % self.hop
        points = list(range((self.hop - offset) % self.hop, ready.shape[0], self.hop))
        regulars = self._regular_of(ready_tsa[points])
        residual = np.empty_like(ready)
        # rows before the first refresh keep the regular signal carried in (never
        # None then: the first ready row of all is a refresh point)
        edges = [0, *points, ready.shape[0]]
        for k, (begin, end) in enumerate(itertools.pairwise(edges)):
            if k:
                self._regular = regulars[k - 1].copy()
            if end > begin:
                assert self._regular is not None
                np.subtract(ready[begin:end], self._regular, out=residual[begin:end])
        return residual, start

    def _regular_of(self, tsa: NDArray[np.float64]) -> NDArray[np.float64]:
        """The regular signal of TSA rows (one batched rFFT/irFFT), shape (rows, p)."""
        if tsa.shape[0] == 0:
            return np.zeros((0, tsa.shape[1]))
        return regular_signal(
            tsa, teeth=self.teeth, shaft_harmonics=self.shaft_harmonics, sidebands=self.sidebands
        )

    def state_dict(self) -> dict[str, Any]:
        """The averager and the regular signal in force, JSON-compatible (exact)."""
        return {
            "averager": None if self._averager is None else self._averager.state_dict(),
            "regular": None if self._regular is None else encode_array(self._regular),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict` output; raises `StateError` if it does not fit."""
        try:
            averager, regular = state["averager"], state["regular"]
            restored = None if averager is None else SynchronousAverager.from_state(averager)
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"synchronous residual state is incomplete: {exc}") from exc
        vector = None if regular is None else decode_array(regular)
        if restored is not None and restored.window != self.window:
            raise StateError(f"averager window {restored.window}, configured {self.window}")
        self._check_regular(restored, vector)
        self._averager, self._regular = restored, vector

    def _check_regular(
        self, averager: SynchronousAverager | None, regular: NDArray[np.float64] | None
    ) -> None:
        """Refuse a regular signal the averager cannot have given (a tampered state)."""
        ready = averager is not None and averager.seen >= self.window
        if ready != (regular is not None) or (
            averager is not None
            and regular is not None
            and regular.shape != (averager.samples_per_rev,)
        ):
            raise StateError("the regular signal does not match the averager it came from")


class OptimalFilterResidualDetector(ThresholdedDetector):
    """σ_r² of the optimal filter run on the synchronous residual, against S_d.

    Parameters
    ----------
    order, measurement_noise, measurement_noise_ratio : int, float or None, float
        The optimal filter's, as in
        `~gearwatch.plugins.optimal_filter.OptimalFilterDetector`.
    relative : bool
        Score σ_r² over the variance of the revolution as measured (see the
        module docstring); σ_r² is always reported as ``residual_variance``.
    fm : float or None
        The max_mean policy's fixed f_m (≥ 1) or ``None`` for max/mean.
    teeth : int or None
        Tooth count of the gear on the monitored shaft. ``None`` subtracts
        the shaft orders only, so the mesh stays in the residual.
    window : int
        Revolutions in the sliding TSA; the first ``window − 1`` are pending.
    hop : int
        Revolutions between two recomputations of the subtracted regular signal.
    shaft_harmonics : int
        Shaft orders ``1..shaft_harmonics`` in the regular signal.
    sidebands : int
        Sidebands ``±1..sidebands`` about each mesh harmonic in the regular signal.
    """

    kind = "optimal_filter_residual"
    state_version = 1

    def __init__(
        self,
        *,
        order: int = 2,
        measurement_noise: float | None = None,
        measurement_noise_ratio: float = 0.1,
        relative: bool = False,
        fm: float | None = None,
        teeth: int | None = None,
        window: int = DEFAULT_WINDOW,
        hop: int = DEFAULT_HOP,
        shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
        sidebands: int = 1,
    ) -> None:
        super().__init__(fm=fm)
        if not isinstance(relative, bool):
            raise ValueError(f"{self.kind}: relative must be true or false, got {relative!r}")
        try:
            self._stream = SynchronousResidualStream(
                window=window,
                hop=hop,
                teeth=teeth,
                shaft_harmonics=shaft_harmonics,
                sidebands=sidebands,
            )
            # the paper's model code itself, fed e instead of y: its extension
            # points identify, filter and keep the model state; its phases and
            # threshold are never used
            self._optimal = OptimalFilterDetector(
                order=order,
                measurement_noise=measurement_noise,
                measurement_noise_ratio=measurement_noise_ratio,
            )
        except ValueError as exc:
            raise ValueError(f"{self.kind}: {exc}") from None
        self.order, self.relative = order, relative
        self.measurement_noise, self.measurement_noise_ratio = (
            measurement_noise,
            measurement_noise_ratio,
        )
        self.teeth, self.window, self.hop = teeth, window, hop
        self.shaft_harmonics, self.sidebands = shaft_harmonics, sidebands
        self._signal_variance: list[NDArray[np.float64]] = []

    @property
    def model_(self) -> ARModel | None:
        """The AR model identified on the learning period's synchronous residual."""
        return self._optimal.model_

    def _finish(
        self, residual_variance: NDArray[np.float64], signal_variance: NDArray[np.float64] | None
    ) -> Scores:
        """The score from σ_r² and, with ``relative``, the revolutions' own variance."""
        extras = {"residual_variance": residual_variance}
        if signal_variance is None:
            return residual_variance, extras
        with np.errstate(divide="ignore", invalid="ignore"):
            score = np.where(signal_variance > 0, residual_variance / signal_variance, 0.0)
        return score, extras

    # -- the contract ----------------------------------------------------------------

    def learn_block(self, block: Block) -> None:
        """Update the TSA; keep the ready revolutions' synchronous residual for identification."""
        residual, start = self._stream.update(block)
        if residual.shape[0]:
            self._optimal.learn_block(residual)
            if self.relative:
                self._signal_variance.append(block[start:].var(axis=1))

    def fit_model(self) -> Scores:
        """Identify the AR model on the learning residuals; NaN for the pending revolutions."""
        pending = min(self._stream.seen, self.window - 1)
        if self._stream.seen <= pending:
            raise ValueError(
                f"{self.kind}: learning needs at least window={self.window} revolutions "
                f"(got {self._stream.seen})"
            )
        residual_variance, _ = self._optimal.fit_model()
        signal_variance = np.concatenate([np.zeros(0), *self._signal_variance])
        self._signal_variance = []
        scores, extras = self._finish(residual_variance, signal_variance if self.relative else None)
        padding = np.full(pending, np.nan)
        return np.concatenate([padding, scores]), {
            k: np.concatenate([padding, v]) for k, v in extras.items()
        }

    def score_block(self, block: Block) -> Scores:
        """σ_r² per revolution of the synchronous residual, filter state carried."""
        residual, _ = self._stream.update(block)  # never pending once learning has ended
        residual_variance, _ = self._optimal.score_block(residual)
        signal_variance = block.var(axis=1) if self.relative else None
        return self._finish(residual_variance, signal_variance)

    def model_state(self) -> dict[str, Any]:
        """The TSA stream, the optimal filter's state and (with ``relative``) learning variances."""
        variance = np.concatenate([np.zeros(0), *self._signal_variance])
        return {
            "stream": self._stream.state_dict(),
            "filter": self._optimal.model_state(),
            "signal_variance": encode_array(variance),
        }

    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output; the optimal filter refuses another AR order."""
        try:
            stream, optimal = state["stream"], state["filter"]
            variance = decode_array(state["signal_variance"])
        except (KeyError, TypeError) as exc:
            raise StateError(f"{self.kind}: model state is incomplete: {exc}") from exc
        if not isinstance(optimal, Mapping):
            raise StateError(f"{self.kind}: the optimal filter's state is not a mapping")
        self._stream.restore(stream)
        self._optimal.restore_model(optimal)
        self._signal_variance = [variance] if variance.size else []

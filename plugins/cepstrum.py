"""The ``cepstrum`` baseline: synchronous cepstrum peaks of the two shafts.

The real cepstrum c = IFFT(log |FFT(y)|) of an angularly sampled signal shows a
peak at the quefrency of each shaft's rotation period: ``samples_per_rev`` for
the shaft carrying the encoder (the pinion), ``samples_per_rev · z_wheel /
z_pinion`` for the wheel. A tooth fault on one gear lifts that gear's peak; the
paper's cepstral residual is the difference of the two peak amplitudes.

The wheel's period is longer than one pinion revolution, so the cepstrum is
taken over a sliding window of the last ``window_revolutions`` revolutions;
each revolution is scored by the window that ends with it. The window's
history is part of the saved state.

*Precision.* The windows are transformed and their log-spectrum taken in
float32, the precision samples travel in (`scipy.fft`, which keeps float32;
numpy's FFT is slower in float32 than in float64); only the projection on the
few quefrencies read is summed in float64, so a revolution's score does not
depend on the block it came in. The peaks agree with the float64 cepstrum to
about 1e-6 of the cepstrum's scale, far below any threshold's margin, and
the transform costs about a third of the float64 one (the largest single
cost of the default pipeline before).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.fft
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from gearwatch.plugins.base import DirectScoreDetector, Scores
from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.state_codec import decode_array, encode_array

__all__ = ["CepstrumDetector", "real_cepstrum"]

_SEARCH = 2
"""Half-width (samples) of the search for a peak around its nominal quefrency."""


def real_cepstrum(windows: NDArray[np.float64]) -> NDArray[np.float64]:
    """Real cepstrum of each row: IFFT(log |FFT(row)|), with a floor against log(0)."""
    spectrum = np.abs(np.fft.rfft(windows, axis=1))
    floor = 1e-12 * np.maximum(spectrum.max(axis=1, keepdims=True), 1e-300)
    return np.fft.irfft(np.log(np.maximum(spectrum, floor)), n=windows.shape[1], axis=1)


def _searched(quefrency: float, n: int) -> NDArray[np.int64]:
    """The quefrencies searched for a peak: ``_SEARCH`` samples either side of the nominal one."""
    centre = round(quefrency)
    return np.arange(max(centre - _SEARCH, 1), min(centre + _SEARCH + 1, n // 2))


def _cosine_basis(n: int, quefrencies: NDArray[np.int64]) -> NDArray[np.float64]:
    """B with ``log|rfft(x)| @ B == irfft(log|rfft(x)|, n)[quefrencies]`` for real x of length n."""
    k = np.arange(n // 2 + 1)[:, None]
    weights = np.full((n // 2 + 1, 1), 2.0)
    weights[0] = 1.0
    if n % 2 == 0:
        weights[-1] = 1.0
    return np.asarray(weights * np.cos(2 * np.pi * k * quefrencies[None, :] / n) / n)


@functools.lru_cache(maxsize=16)
def _basis(
    n: int, spr: int, wheel_teeth: int, pinion_teeth: int
) -> tuple[NDArray[np.float64], int]:
    """The cosine basis of the pinion's and the wheel's searched quefrencies, and the split.

    Shared by every detector of the same geometry (it is ~190 kB for a
    4-revolution window of 1200 samples: per asset it would dominate memory).
    """
    pinion = _searched(spr, n)
    wheel = _searched(spr * wheel_teeth / pinion_teeth, n)
    basis = _cosine_basis(n, np.concatenate([pinion, wheel]))
    basis.flags.writeable = False
    return basis, len(pinion)


class CepstrumDetector(DirectScoreDetector):
    """|pinion peak − wheel peak| of the synchronous cepstrum against S_d.

    Parameters
    ----------
    pinion_teeth, wheel_teeth : int
        Teeth on the gear of the encoder shaft and on its mate (the paper's
        bench: 20 and 21).
    window_revolutions : int
        Revolutions per cepstrum window; must cover the wheel's period plus one
        revolution.
    fm : float or None
        Fixed f_m (≥ 1) or ``None`` for max/mean of the learning scores.
    """

    kind = "cepstrum"

    def __init__(
        self,
        *,
        pinion_teeth: int = 20,
        wheel_teeth: int = 21,
        window_revolutions: int = 4,
        fm: float | None = None,
    ) -> None:
        super().__init__(fm=fm)
        for name, value in (("pinion_teeth", pinion_teeth), ("wheel_teeth", wheel_teeth)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        needed = math.ceil(wheel_teeth / pinion_teeth) + 1
        if (
            isinstance(window_revolutions, bool)
            or not isinstance(window_revolutions, int)
            or window_revolutions < needed
        ):
            raise ValueError(
                f"window_revolutions must be an integer >= {needed} to hold the wheel's "
                f"period ({wheel_teeth}/{pinion_teeth} revolutions), got {window_revolutions!r}"
            )
        self.pinion_teeth = pinion_teeth
        self.wheel_teeth = wheel_teeth
        self.window_revolutions = window_revolutions
        self._history: NDArray[np.float32] | None = None

    def score_block(self, block: Block) -> Scores:
        """Score each revolution by the window ending with it (NaN until the window is full)."""
        rows, spr = block.shape
        # The window history is kept at the precision samples travel in (float32):
        # half the memory and state, and the same numbers a restart restores.
        incoming = block.astype(np.float32)
        history = self._history if self._history is not None else np.zeros((0, spr), np.float32)
        stacked = np.concatenate([history, incoming])
        w = self.window_revolutions
        scores = np.full(rows, np.nan)
        pinion = np.full(rows, np.nan)
        wheel = np.full(rows, np.nan)
        if stacked.shape[0] >= w:
            windows = sliding_window_view(stacked.ravel(), w * spr)[::spr]
            peaks = self._peaks(windows, spr)
            first = rows - windows.shape[0]
            pinion[first:], wheel[first:] = peaks
            scores[first:] = np.abs(pinion[first:] - wheel[first:])
        self._history = stacked[-(w - 1) :].copy()
        return scores, {"pinion_peak": pinion, "wheel_peak": wheel}

    def _peaks(
        self, windows: NDArray[np.float32], spr: int
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Pinion and wheel peak of each window's cepstrum, from the few quefrencies searched.

        Only ~10 cepstral values are read, so instead of a whole inverse FFT the
        log-spectrum is projected on their cosine basis (equal to `real_cepstrum`
        at those quefrencies, 2-3 times cheaper). In float32 (module notes).
        """
        n = windows.shape[1]
        basis, split = _basis(n, spr, self.wheel_teeth, self.pinion_teeth)
        spectrum = np.abs(scipy.fft.rfft(windows, axis=1))
        floor = np.float32(1e-12) * np.maximum(
            spectrum.max(axis=1, keepdims=True), np.finfo(np.float32).tiny
        )
        # The projection sums 2,400 terms: in float64, so the sum does not depend on how
        # BLAS blocks it for this block's shape (scores independent of the block size).
        values = np.log(np.maximum(spectrum, floor)).astype(np.float64) @ basis
        return values[:, :split].max(axis=1), values[:, split:].max(axis=1)

    def scorer_state(self) -> dict[str, Any]:
        """The last ``window_revolutions - 1`` revolutions (float32, base64)."""
        if self._history is None:
            return {}
        return {"history": encode_array(self._history, "float32")}

    def restore_scorer(self, state: Mapping[str, Any]) -> None:
        """Restore the window history."""
        scorer = state
        if "history" not in scorer:
            self._history = None
            return
        history = decode_array(scorer["history"])
        if history.ndim != 2 or history.shape[0] > self.window_revolutions - 1:
            raise StateError(f"cepstrum: window history has shape {history.shape}")
        self._history = history.astype(np.float32)

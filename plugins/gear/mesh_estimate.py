"""The mesh order of a gear from its synchronous average, when nobody gave the tooth count.

A gear on the monitored shaft with z teeth meshes z times a revolution, so its
TSA holds a comb of tones at orders z, 2z, 3z, … standing far above the
broadband floor; on a healthy gearbox that comb is the strongest thing in the
TSA above the shaft orders. `estimate_mesh_order` finds it:

1. the floor is the median amplitude over the orders above the shaft orders
   (a comb of a few tones moves a median of ≥ 100 orders by almost nothing);
2. a *tone* is an order whose amplitude stands at least ``prominence`` × the
   floor; a candidate z is a tone, or an order with at least three tones among
   its multiples (a comb whose fundamental is weak: a TSA may show 2z, 3z, 4z
   well above z);
3. a candidate's comb score is the sum, over the tones among its harmonics
   m·z, of ``log(A / floor)``: only tones count (summing floor-level bins too
   would let the noise of a long comb outweigh the tones), so a multiple 2z
   (which misses the odd harmonics) scores below z, and a sub-multiple z/2 the
   same as z;
4. the best comb wins, except that a multiple of it scoring within the factor
   ``margin`` of it is preferred (a sub-multiple z/2 passes through every
   harmonic of z and adds only floor, so it scores about as z does: the extra
   harmonics are not there);
5. it is the mesh order if its comb holds at least ``min_harmonics`` tones and
   it beats every unrelated candidate (neither a multiple nor a divisor of it,
   nor a family of its sidebands — every tone of the candidate's comb within
   ``sideband_span`` orders of one of its harmonics: another gear) by
   ``margin``; otherwise there is no clear mesh and the estimate is None.

The floor and prominence are relative, so the gain of the sensor and the level
of the vibration change nothing. The rules are generic (no data set's tooth
count was used to choose them); `tests/plugins/gear/test_mesh_estimate.py`
checks them on synthetic combs with known answers, including the ambiguous
cases (a missing fundamental, two gears, no gear at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gearwatch.plugins.gear.orders import DEFAULT_SHAFT_HARMONICS, order_spectrum

__all__ = [
    "DEFAULT_MARGIN",
    "DEFAULT_MIN_HARMONICS",
    "DEFAULT_PROMINENCE",
    "DEFAULT_SIDEBAND_SPAN",
    "MeshEstimate",
    "estimate_mesh_order",
]

DEFAULT_PROMINENCE = 8.0
"""A tone stands ≥ 8 × (18 dB above) the median floor of the TSA's orders.

A TSA of 16 revolutions has its random part 12 dB down already; the
amplitude of Gaussian noise at one order exceeds 8 × its median with
probability about exp(−(8/1.18)²/2)·… < 1e-9 per order (Rayleigh), so a
noise bin is never taken for a tone.
"""

DEFAULT_MIN_HARMONICS = 2
"""The comb must show at least two tones (z and one more harmonic, or 2z and 3z)."""

DEFAULT_MARGIN = 1.25
"""The winning comb must score 25 % above the runner-up, else the mesh is ambiguous."""

DEFAULT_SIDEBAND_SPAN = 3
"""Tones within ±3 orders of a mesh harmonic are its sidebands (modulation by the shaft)."""


@dataclass(frozen=True)
class MeshEstimate:
    """The estimated mesh order ``teeth`` and what it rests on (for the log and the evidence).

    ``harmonics`` are the comb's orders that stand above the floor by the
    prominence; ``score`` and ``runner_up`` the best two comb scores (natural
    log units), ``runner_up_order`` the second candidate (None if alone).
    """

    teeth: int
    harmonics: tuple[int, ...]
    score: float
    runner_up: float
    runner_up_order: int | None
    floor: float


def _log_ratios(
    amplitude: NDArray[np.float64], shaft_harmonics: int
) -> tuple[NDArray[np.float64], float]:
    """log(max(A, floor)/floor) per order, and the floor (median above the shaft orders)."""
    floor = float(np.median(amplitude[shaft_harmonics + 1 :]))
    if not floor > 0:
        return np.zeros_like(amplitude), floor
    return np.log(np.maximum(amplitude, floor) / floor), floor


def _comb_scores(
    ratios: NDArray[np.float64], tone: NDArray[np.bool_], candidates: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Σ of log(A/floor) over the tones among each candidate's harmonics (up to Nyquist)."""
    kept = np.where(tone, ratios, 0.0)
    return np.array([float(np.sum(kept[z::z])) for z in candidates], dtype=np.float64)


def estimate_mesh_order(
    tsa: ArrayLike,
    *,
    shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
    prominence: float = DEFAULT_PROMINENCE,
    min_harmonics: int = DEFAULT_MIN_HARMONICS,
    margin: float = DEFAULT_MARGIN,
    sideband_span: int = DEFAULT_SIDEBAND_SPAN,
) -> MeshEstimate | None:
    """The mesh order of the gear on the averaged shaft, or None if there is no clear one.

    Parameters
    ----------
    tsa : array_like, 1-D
        One synchronous average (a revolution of ``p`` samples).
    shaft_harmonics : int
        Orders ``1..shaft_harmonics`` are shaft orders, never a mesh.
    prominence, min_harmonics, margin, sideband_span : float, int, float, int
        See the module docstring.

    Examples
    --------
    >>> n = np.arange(1200)
    >>> rng = np.random.default_rng(0)
    >>> comb = sum(np.cos(2 * np.pi * m * 20 * n / 1200) / m for m in (1, 2, 3))
    >>> estimate_mesh_order(comb + 0.01 * rng.standard_normal(1200)).teeth
    20
    >>> print(estimate_mesh_order(rng.standard_normal(1200)))
    None
    """
    row = np.asarray(tsa, dtype=np.float64)
    if row.ndim != 1 or row.shape[0] < 4 * (shaft_harmonics + 2):
        raise ValueError(
            f"estimate_mesh_order: expected one revolution of at least "
            f"{4 * (shaft_harmonics + 2)} samples, got shape {row.shape}"
        )
    amplitude = order_spectrum(row - row.mean())
    ratios, floor = _log_ratios(amplitude, shaft_harmonics)
    if not floor > 0:
        return None
    tone = ratios >= np.log(prominence)
    candidates = _candidates(tone, shaft_harmonics)
    if candidates.size == 0:
        return None
    scores = dict(zip(candidates.tolist(), _comb_scores(ratios, tone, candidates), strict=True))
    best = _prefer_multiples(scores, margin)
    harmonics = tuple(int(k) for k in range(best, amplitude.shape[0], best) if tone[k])
    rivals = {
        z: v
        for z, v in scores.items()
        if z % best and best % z and not _sideband_family(z, best, tone, sideband_span)
    }
    runner_order = max(rivals, key=rivals.__getitem__) if rivals else None
    runner_up = rivals[runner_order] if runner_order is not None else 0.0
    if len(harmonics) < min_harmonics or not scores[best] > margin * max(runner_up, 0.0):
        return None
    return MeshEstimate(best, harmonics, scores[best], runner_up, runner_order, floor)


def _sideband_family(z: int, best: int, tone: NDArray[np.bool_], span: int) -> bool:
    """Whether every tone on ``z``'s comb lies within ``span`` orders of a harmonic of ``best``."""
    tones = np.flatnonzero(tone[z::z]) * z + z
    offsets = np.abs((tones + best // 2) % best - best // 2)
    return bool(np.all(offsets <= span))


def _candidates(tone: NDArray[np.bool_], shaft_harmonics: int) -> NDArray[np.int64]:
    """Orders above the shaft orders that are tones or have ≥ 3 tones among their multiples."""
    nyquist = tone.shape[0] - 1
    orders = np.arange(shaft_harmonics + 1, nyquist + 1)
    combs = np.array([int(np.count_nonzero(tone[z::z])) for z in orders])
    keep = tone[orders] | (combs >= 3)
    return orders[keep].astype(np.int64)


def _prefer_multiples(scores: dict[int, float], margin: float) -> int:
    """The best-scoring order, moved up to a multiple of it that scores within ``margin``."""
    best = max(scores, key=scores.__getitem__)
    while True:
        multiples = {
            z: v
            for z, v in scores.items()
            if z > best and z % best == 0 and v * margin >= scores[best]
        }
        if not multiples:
            return best
        best = max(multiples, key=multiples.__getitem__)

"""Band-limited evaluation of a sampled signal at fractional sample positions.

Computed order tracking re-samples vibration from equal *time* steps to equal
*angle* steps, so every output sample falls at a fractional input position.
Linear interpolation would be the easy answer, but it is a low-pass filter whose
response depends on the fractional offset: halfway between two samples it
attenuates a tone at 0.3 cycles/sample by 4.6 dB, at an integer position
not at all. When the offset drifts from one revolution to the next (it always
does: a revolution is rarely a whole number of samples), some revolutions are
smoothed more than others, and a detector comparing revolutions sees that as a
change in the machine. A Kaiser-windowed sinc has the same response at every
offset, so the project uses it and forbids linear interpolation.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

__all__ = ["full_support", "resample_at"]

_CHUNK_TAPS = 1 << 18
"""Kernel weights held in memory at once (positions per chunk × taps), ~2 MiB each array."""


def resample_at(
    x: ArrayLike,
    positions: ArrayLike,
    *,
    cutoff: float,
    half_width: int = 16,
    beta: float = 8.0,
) -> NDArray[np.float64]:
    """Evaluate uniformly sampled ``x`` at fractional sample positions.

    Each output is a weighted sum of the ``2·half_width`` input samples nearest
    to its position, weighted by a sinc low-pass of cut-off ``cutoff`` tapered
    by a Kaiser window. This is the band-limited interpolator: it reconstructs
    the continuous signal below ``cutoff`` and rejects everything above it, with
    the same frequency response at every fractional offset.

    Parameters
    ----------
    x : array_like, shape (n,)
        Uniform samples of a real signal.
    positions : array_like
        Where to evaluate, in input samples (position 2.5 lies halfway between
        ``x[2]`` and ``x[3]``); any shape, every value within ``[0, n − 1]``.
        Within ``half_width`` samples of either end the missing neighbours are
        taken as zero, so values there are less accurate (see `full_support`).
    cutoff : float
        Low-pass cut-off in cycles per *input* sample, ``0 < cutoff ≤ 0.5``
        (0.5 is the input Nyquist). When the positions are sparser than the
        input samples (down-sampling), pass the *output* Nyquist, scaled by the
        input/output spacing, so content the output cannot hold is removed
        instead of aliased.
    half_width : int, optional
        Taps either side of each position. The transition band is about
        ``2.6 / half_width`` cycles/sample wide at ``beta = 8`` (0.16 at the
        default 16), centred on ``cutoff``.
    beta : float, optional
        Kaiser window shape; 8 gives a stop-band about 80 dB down and a
        pass-band ripple near 1e-4.

    Returns
    -------
    numpy.ndarray
        float64 values with the shape of ``positions``.

    Raises
    ------
    ValueError
        If ``x`` is not 1-D and non-empty, a position is not finite or lies
        outside ``[0, n − 1]``, or ``cutoff``, ``half_width`` or ``beta`` is out
        of range.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.sin(2 * np.pi * 0.05 * np.arange(200))
    >>> y = resample_at(x, np.array([100.25]), cutoff=0.5)
    >>> bool(abs(y[0] - np.sin(2 * np.pi * 0.05 * 100.25)) < 1e-3)
    True
    """
    signal = _as_signal(x)
    where = np.asarray(positions, dtype=np.float64)
    _check_kernel(cutoff, half_width, beta)
    _check_positions(where, signal.size)
    flat = where.ravel()
    padded = np.concatenate([np.zeros(half_width), signal, np.zeros(half_width)])
    out = np.empty(flat.size)
    step = max(1, _CHUNK_TAPS // (2 * half_width))
    for start in range(0, flat.size, step):
        chunk = flat[start : start + step]
        out[start : start + step] = _evaluate(padded, chunk, cutoff, half_width, beta)
    return out.reshape(where.shape)


def full_support(n_samples: int, *, half_width: int = 16) -> tuple[int, int]:
    """The range of positions whose every tap falls on a real input sample.

    A position ``p`` with ``lo ≤ p < hi`` uses only samples ``0 … n − 1``;
    outside that range `resample_at` pads with zeros. Framing keeps whole
    revolutions inside it so no revolution is distorted by an edge.

    Parameters
    ----------
    n_samples : int
        Length of the input signal.
    half_width : int, optional
        The same ``half_width`` passed to `resample_at`.

    Returns
    -------
    tuple of int
        ``(lo, hi)``; empty (``hi ≤ lo``) when the signal is shorter than the
        kernel.

    Examples
    --------
    >>> full_support(100)
    (15, 84)
    """
    return half_width - 1, n_samples - half_width


def _as_signal(x: ArrayLike) -> NDArray[np.float64]:
    signal = np.asarray(x, dtype=np.float64)
    if signal.ndim != 1 or signal.size == 0:
        raise ValueError(f"x must be a non-empty 1-D array; got shape {signal.shape}")
    return signal


def _check_kernel(cutoff: float, half_width: int, beta: float) -> None:
    if not (math.isfinite(cutoff) and 0.0 < cutoff <= 0.5):
        raise ValueError(f"cutoff must be in (0, 0.5] cycles per input sample; got {cutoff}")
    if isinstance(half_width, bool) or not isinstance(half_width, int) or half_width < 1:
        raise ValueError(f"half_width must be an integer ≥ 1; got {half_width!r}")
    if not (math.isfinite(beta) and beta >= 0.0):
        raise ValueError(f"beta must be finite and ≥ 0; got {beta}")


def _check_positions(positions: NDArray[np.float64], n_samples: int) -> None:
    if positions.size == 0:
        return
    bad = ~np.isfinite(positions) | (positions < 0.0) | (positions > n_samples - 1)
    if bad.any():
        first = int(np.flatnonzero(bad.ravel())[0])
        raise ValueError(
            f"positions must be finite and within [0, {n_samples - 1}] (the samples of x); "
            f"{int(bad.sum())} are not, the first is {positions.ravel()[first]} at index {first}"
        )


def _evaluate(
    padded: NDArray[np.float64],
    positions: NDArray[np.float64],
    cutoff: float,
    half_width: int,
    beta: float,
) -> NDArray[np.float64]:
    """Weighted sum over the taps of each position (``padded``: ``half_width`` zeros each side)."""
    base = np.floor(positions)
    offsets = np.arange(-half_width + 1, half_width + 1)
    distance = (positions - base)[:, None] - offsets[None, :]
    weights = _kernel(distance, cutoff, half_width, beta)
    taps = base.astype(np.intp)[:, None] + offsets[None, :] + half_width
    result: NDArray[np.float64] = np.einsum("ij,ij->i", padded[taps], weights)
    return result


def _kernel(
    distance: NDArray[np.float64], cutoff: float, half_width: int, beta: float
) -> NDArray[np.float64]:
    """Kaiser-windowed sinc at ``distance`` input samples from the evaluation point."""
    ratio = np.clip(distance / half_width, -1.0, 1.0)
    window = special.i0(beta * np.sqrt(1.0 - ratio * ratio)) / float(special.i0(beta))
    result: NDArray[np.float64] = 2.0 * cutoff * np.sinc(2.0 * cutoff * distance) * window
    return result

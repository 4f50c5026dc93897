"""The encoder-slip check's learning sums: template and per-line noise without keeping rows.

Every sum runs row by row (``cumsum``), so the same revolutions give the same
bits whatever blocks they came in: a server fed in batches and a replay fed
file by file learn the same filter.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError
from gearwatch.plugins.state_codec import decode_array, encode_array

__all__ = ["LearningSums", "bin_weights", "round32", "running_sum"]

Complex = NDArray[np.complex128]

_STRONG_LINE = 0.1
"""Lines used for the lag: template amplitude at least this share of the strongest line's.

The dominant shaft-synchronous lines of a gear signal are its mesh harmonics,
which a developing fault modulates but does not move. Weaker lines, among them
the structural resonances that a fault's impacts excite, would pull the lag
towards wherever the impacts fall once the fault grows.
"""
_NOISE_FLOOR = 1e-12
"""Per-bin noise power floor, relative to the largest bin, so an empty bin cannot explode."""


def bin_weights(p: int) -> NDArray[np.float64]:
    """How often each one-sided bin counts in the two-sided sum: 0 (DC), 2, 1 (Nyquist)."""
    weights = np.full(p // 2 + 1, 2.0)
    weights[0] = 0.0
    if p % 2 == 0:
        weights[-1] = 1.0
    return weights


def running_sum(total: NDArray[Any], rows: NDArray[Any]) -> NDArray[Any]:
    """``total`` plus each row in turn: the same bits whatever blocks the rows came in."""
    return np.asarray(np.cumsum(np.concatenate([total[None], rows]), axis=0)[-1])


class LearningSums:
    """Running sums of spectra and their power: template and per-bin noise, without keeping rows."""

    def __init__(self, bins: int) -> None:
        self.count = 0
        self.sum = np.zeros(bins, dtype=np.complex128)
        self.power = np.zeros(bins, dtype=np.float64)

    def add(self, spectra: Complex) -> None:
        """Add rows one after the other (``cumsum``), so any cut into blocks sums the same."""
        self.count += spectra.shape[0]
        self.sum = running_sum(self.sum, spectra)
        self.power = running_sum(self.power, spectra.real**2 + spectra.imag**2)

    def matched(self, p: int) -> Complex:
        """Template over noise power per bin, weighted, rounded to float32 (as it is stored)."""
        template = self.sum / self.count
        noise = self.power / self.count - (template.real**2 + template.imag**2)
        noise = np.maximum(noise, _NOISE_FLOOR * max(float(noise.max()), 1e-300))
        power = template.real**2 + template.imag**2
        strong = power >= _STRONG_LINE**2 * float(power.max())
        # A degenerate learning period (a handful of near-identical revolutions)
        # leaves no usable noise estimate: such bins contribute nothing.
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            ratio = np.where(strong, template / noise, 0.0)
        matched = np.where(np.isfinite(ratio), ratio, 0.0) * bin_weights(p)
        return round32(np.asarray(matched, dtype=np.complex128))

    def to_state(self) -> dict[str, Any]:
        """Plain data: the count and both sums."""
        return {
            "count": self.count,
            "sum": encode_array(np.stack([self.sum.real, self.sum.imag])),
            "power": encode_array(self.power),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], bins: int) -> LearningSums:
        """Rebuild `to_state` output for ``bins`` bins; raises `StateError` if it does not fit."""
        acc = cls(bins)
        pair = decode_array(state["sum"])
        power = decode_array(state["power"])
        if pair.shape != (2, bins) or power.shape != (bins,):
            raise StateError(f"encoder-slip sums have shapes {pair.shape}, {power.shape}")
        acc.count = int(state["count"])
        acc.sum = pair[0] + 1j * pair[1]
        acc.power = power
        return acc


def round32(values: Complex) -> Complex:
    """``values`` as float32 pairs, so the in-memory filter equals the stored one bit for bit."""
    return values.real.astype(np.float32).astype(np.float64) + 1j * values.imag.astype(
        np.float32
    ).astype(np.float64)

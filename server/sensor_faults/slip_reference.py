"""The template the encoder-slip lag is measured against, following a slowly changing gearbox.

A fixed healthy template is right for a healthy gearbox, but a growing tooth
fault adds content to the very lines the lag is measured on: the simulated
spall of `gearwatch.agent.simulator` drags a fixed-template lag by half a
sample at day 200 and scatters it by 0.3 samples from one revolution to the
next (the spall's impact wanders by a few samples), so a fixed template calls
a fault a slip. This reference follows the gearbox instead: every `EPOCH`
tracked revolutions it moves its template (mean spectrum) and per-bin noise
(spectral covariance) a share `ALPHA` towards those of the epoch's
revolutions, aligned by the whole-sample slips found so far. Its drift
follows the fault.

The fault's noise is not independent from line to line: one impact a
revolution, wandering in size and angle, adds to every line the same two
patterns (its spectrum, and its spectrum's derivative in angle). So the
reference keeps the full covariance of the strong lines (real and imaginary
parts, ``2n × 2n``) and refines each revolution's lag by generalised least
squares (the Gauss-Newton step of the maximum-likelihood delay for a known
template in correlated Gaussian noise), which sees past those two patterns.
Measured on the simulated spall (seeds 0 and 2, template and covariance of
the same day): lag scatter at day 290 is 0.04 and 0.09 samples, against 0.11
and 0.28 with per-line noise weights and 0.46 with the fixed healthy filter.

A slip is a whole-sample phase step of every line: the aligned revolutions
after a found slip keep matching the template, and the revolutions with a lag
more than half a sample from the current offset (a slip not yet decided) are
left out of the update, so a slip never teaches the reference to expect it.

Updates happen at fixed counts of tracked revolutions and sum row by row
(``cumsum``), so the reference, like the lag, does not depend on how the
revolutions were cut into blocks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError
from gearwatch.plugins.state_codec import decode_array, encode_array
from gearwatch.server.sensor_faults.slip_sums import round32, running_sum

__all__ = ["ALPHA", "EPOCH", "SlipReference"]

EPOCH = 16
"""Tracked revolutions between updates: the server's usual block, and a noise estimate's worth."""

ALPHA = 0.25
"""Share of an epoch in the update: a memory of about 64 revolutions.

Long enough that the per-bin noise is estimated on dozens of revolutions,
short enough to follow the simulated spall of the demo (50 revolutions a
day, the impact growing by a quarter of its onset size a day) within a day.
"""

_RIDGE = 1e-9
"""Added to the covariance's diagonal, relative to its mean, so a degenerate one still solves."""
_NOISE_FLOOR = 1e-12
"""Per-bin noise floor relative to the largest, so a line that never varies cannot explode."""

Complex = NDArray[np.complex128]
Floats = NDArray[np.float64]


class SlipReference:
    """Template and line covariance on the strong lines, updated every `EPOCH` revolutions.

    Parameters
    ----------
    bins : ndarray of int
        The strong lines (rfft bins) the lag is measured on, chosen on the
        healthy learning revolutions and kept.
    samples_per_rev : int
        ``p``: fixes each line's angular frequency and two-sided weight.
    template, moment : ndarray or None
        Mean spectrum on ``bins`` (complex, ``n``) and mean outer product of
        the real vector ``[Re, Im]`` (``2n × 2n``); None to seed both from the
        first epoch tracked (a restored version-1 state, which kept neither).
    epochs : int
        Epochs already averaged: the update weight is
        ``max(ALPHA, 1 / (epochs + 1))``, a plain mean while seeding.
    """

    def __init__(
        self,
        bins: NDArray[np.int64],
        samples_per_rev: int,
        template: Complex | None,
        moment: Floats | None,
        epochs: int,
    ) -> None:
        self.bins = bins
        self._p = samples_per_rev
        self.omega = 2.0 * np.pi * bins / samples_per_rev
        """Angular frequency of each line, radians per sample."""
        self._template = template
        self._moment = moment
        self._epochs = epochs
        n = bins.shape[0]
        self._sum = np.zeros(2 * n, dtype=np.float64)
        self._outer = np.zeros((2 * n, 2 * n), dtype=np.float64)
        self._kept = 0
        self.rows = 0
        """Revolutions taken in the current epoch (kept or not)."""
        self._gain: Floats | None = None
        self._refresh()

    @classmethod
    def from_learning(
        cls, bins: NDArray[np.int64], samples_per_rev: int, mean: Complex, power: Floats
    ) -> SlipReference:
        """Start from the learning sums, which kept each line's power, not the cross terms.

        The covariance starts diagonal (a healthy gearbox's noise is nearly
        independent from line to line) and gains its cross terms epoch by epoch.
        """
        variance = np.maximum(power - (mean.real**2 + mean.imag**2), 0.0) / 2.0
        vector = _vector(mean)
        moment = np.diag(np.concatenate([variance, variance])) + np.outer(vector, vector)
        return cls(bins, samples_per_rev, mean, moment, epochs=int(np.ceil(1.0 / ALPHA)))

    @property
    def seeded(self) -> bool:
        """True once a template and covariance are known (always, but after a version-1 restore)."""
        return self._template is not None

    def _covariance(self) -> Floats:
        assert self._template is not None and self._moment is not None
        vector = _vector(self._template)
        return np.asarray(self._moment - np.outer(vector, vector), dtype=np.float64)

    def _refresh(self) -> None:
        """The least-squares gain ``C⁻¹g / gᵀC⁻¹g`` for the lag direction ``g = vec(iωT)``."""
        self._gain = None
        if self._template is None or self.bins.shape[0] == 0:
            return
        covariance = self._covariance()
        scale = max(float(np.trace(covariance)) / covariance.shape[0], 1e-300)
        covariance = covariance + _RIDGE * scale * np.eye(covariance.shape[0])
        direction = _vector(1j * self.omega * self._template)
        try:
            solved = np.linalg.solve(covariance, direction)
        except np.linalg.LinAlgError:
            return
        norm = float(direction @ solved)
        if np.isfinite(norm) and norm > 0 and np.all(np.isfinite(solved)):
            self._gain = solved / norm

    def matched(self, bins_total: int) -> Complex:
        """The per-line matched filter for the whole-sample search: template over line variance."""
        assert self._template is not None
        n = self.bins.shape[0]
        diagonal = np.diag(self._covariance())
        noise = diagonal[:n] + diagonal[n:]
        noise = np.maximum(noise, _NOISE_FLOOR * max(float(noise.max(initial=0.0)), 1e-300))
        out = np.zeros(bins_total, dtype=np.complex128)
        weights = np.where(2 * self.bins == self._p, 1.0, 2.0)
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            ratio = self._template / noise
        out[self.bins] = np.where(np.isfinite(ratio), ratio, 0.0) * weights
        return round32(out)

    def refine(self, lines: Complex, coarse: Floats) -> Floats:
        """Lags refined by two least-squares steps from ``coarse`` (unchanged while unseeded).

        ``lines`` are the rows' spectra on `bins`. Sums run per row over the
        last axis (no BLAS), so a row's lag does not depend on its block.
        """
        if self._gain is None or self._template is None:
            return coarse
        lag = coarse
        for _ in range(2):
            rotated = lines * np.exp(-1j * lag[:, None] * self.omega[None, :])
            step = (_vector(rotated - self._template) * self._gain[None, :]).sum(axis=1)
            lag = lag + np.clip(step, -1.0, 1.0)
        return np.asarray(lag, dtype=np.float64)

    def add(self, aligned: Complex, keep: NDArray[np.bool_]) -> bool:
        """Take in one epoch's next rows (spectra on `bins`, slips removed); True at its end.

        The caller cuts its rows at epoch ends (`rows` tells where): a row
        never straddles two epochs.
        """
        assert self.rows + aligned.shape[0] <= EPOCH
        vectors = np.where(keep[:, None], _vector(aligned), 0.0)
        self._sum = running_sum(self._sum, vectors)
        self._outer = running_sum(self._outer, vectors[:, :, None] * vectors[:, None, :])
        self._kept += int(keep.sum())
        self.rows += aligned.shape[0]
        if self.rows < EPOCH:
            return False
        self._update()
        return True

    def _update(self) -> None:
        """Move template and moment towards the epoch's means (skipped if no row was kept)."""
        if self._kept > 0:
            n = self.bins.shape[0]
            vector = self._sum / self._kept
            mean = vector[:n] + 1j * vector[n:]
            moment = self._outer / self._kept
            share = max(ALPHA, 1.0 / (self._epochs + 1))
            if self._template is None or self._moment is None:
                self._template, self._moment = mean, moment
            else:
                self._template = (1.0 - share) * self._template + share * mean
                self._moment = (1.0 - share) * self._moment + share * moment
            self._epochs += 1
            self._refresh()
        self._sum = np.zeros_like(self._sum)
        self._outer = np.zeros_like(self._outer)
        self._kept, self.rows = 0, 0

    # -- state -------------------------------------------------------------------

    def to_state(self) -> dict[str, Any]:
        """Plain data: the lines, template, moment and the epoch under way."""
        template = self._template
        return {
            "bins": [int(b) for b in self.bins],
            "template": None if template is None else encode_array(_vector(template)),
            "moment": None if self._moment is None else encode_array(self._moment),
            "epochs": self._epochs,
            "sum": encode_array(self._sum),
            "outer": encode_array(self._outer),
            "kept": self._kept,
            "rows": self.rows,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], samples_per_rev: int) -> SlipReference:
        """Rebuild `to_state` output; raises `StateError` if it does not fit."""
        bins = np.asarray([int(b) for b in state["bins"]], dtype=np.int64)
        if bins.size and (bins.min() < 1 or bins.max() > samples_per_rev // 2):
            raise StateError(f"encoder-slip reference lines {bins.tolist()} are out of range")
        n = bins.shape[0]

        def array(encoded: Mapping[str, Any], shape: tuple[int, ...]) -> Floats:
            values = decode_array(encoded)
            if values.shape != shape:
                raise StateError(f"encoder-slip reference has shape {values.shape}, not {shape}")
            return values

        vector = None if state["template"] is None else array(state["template"], (2 * n,))
        moment = None if state["moment"] is None else array(state["moment"], (2 * n, 2 * n))
        if (vector is None) != (moment is None):
            raise StateError("encoder-slip reference needs both template and moment, or neither")
        template = None if vector is None else vector[:n] + 1j * vector[n:]
        reference = cls(bins, samples_per_rev, template, moment, int(state["epochs"]))
        reference._sum = array(state["sum"], (2 * n,))
        reference._outer = array(state["outer"], (2 * n, 2 * n))
        reference._kept = int(state["kept"])
        reference.rows = int(state["rows"])
        if not 0 <= reference._kept <= reference.rows < EPOCH:
            raise StateError(f"encoder-slip epoch counts {reference._kept}/{reference.rows}")
        return reference


def _vector(values: Complex) -> Floats:
    """Complex lines as the real vector ``[Re, Im]`` along the last axis."""
    return np.concatenate([values.real, values.imag], axis=-1)

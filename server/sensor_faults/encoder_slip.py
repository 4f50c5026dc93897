"""Missed (or extra) encoder pulses, seen as a jump of a revolution's angular lag.

With angular sampling every encoder pulse triggers one sample and ``p``
samples make a revolution. When a pulse is missed, the sample that pulse
should have taken is never taken: every later sample sits one angle step
further round than its index says, in that revolution and in every one after
it (without an index channel nothing re-aligns the count). An extra pulse (a
spike on the encoder line) does the same with the opposite sign.

So the tracker estimates, per revolution, the lag (in samples, with a
sub-sample part) that best aligns the revolution with a *template*: the
synchronous average of the healthy learning revolutions. A revolution whose
lag, rounded to a whole sample, differs from the previous revolution's is
flagged. The lag that follows a slip stays at its new value, so one slip
flags one revolution: the slip revolution itself when the pulse was missed in
its first half (most of its samples are shifted), otherwise the next one.

The estimate is the maximum of the noise-weighted cross-correlation (the
maximum-likelihood delay estimator for a known template in coloured Gaussian
noise): bin ``k`` of the spectrum is weighted by ``T_k / N_k``, the template
over the noise power of that bin, both learned on the healthy revolutions.
Only the strong lines of the template take part (amplitude at least a tenth
of the strongest): for a gear those are the mesh harmonics, which a growing
tooth fault modulates but does not move, while the weak lines include the
structural resonances that the fault's impacts excite, and those would drag
the lag to wherever the impacts fall (the simulated spall of
`gearwatch.agent.simulator` moves an all-lines estimate by half a sample by
day 10; the strong lines keep it within 0.15). The search covers only a few
samples either side of the current lag: a gear signal is nearly periodic with
the tooth pitch (``p / z`` samples), and a wider search would jump between
teeth.

Calibration: the template is built from the first half of the learning
revolutions, and the lags of the second half against it measure the
estimator's noise. If its RMS is above ``max_noise`` (a signal with little
shaft-synchronous content, a very noisy sensor) a one-sample jump cannot be
told from noise and the check turns itself off for the asset, saying so in
the log; `EncoderSlipTracker.enabled` reports it.

What it cannot see: slips during the learning period (they are learned as
healthy), several slips of opposite sign inside one revolution (they cancel),
more than ``window`` samples of slip within one block (the search is centred
on the lag at the block's start) or a whole tooth pitch at once, anything on
an encoder with an index channel that re-aligns every revolution (then no lag
persists), and anything where it turned itself off: the bearing and gearbox
recordings of ``gearwatch evaluate`` (time-sampled, resampled to angle)
calibrate at 0.7 to 3 samples of lag noise, so it is off for them.

Time-sampled revolutions. A revolution resampled from time samples (a tacho,
or the nominal speed) has no encoder pulse to miss: its lag wanders with the
speed, and the check either turns itself off as too noisy or, on a steady
machine, calibrates and then calls a speed drift a slip. Told so
(``encoder_clocked=False``, which ``gearwatch replay`` of a time-sampled
recording sets), the tracker does not run: it ends its learning at once,
off, with the reason logged at INFO, no warning. Not told (a server whose
agents resample), a check that turns itself off for noise warns once per
asset, and the warning says what to do.

The sums and the correlation are computed so that a row's result does not
depend on the rows it came with (``cumsum`` and elementwise sums, no BLAS),
so a server fed in batches and a replay fed file by file hold the same state.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.state_codec import decode_array, encode_array

__all__ = ["MIN_SAMPLES_PER_REV", "EncoderSlipTracker", "lags"]

log = logging.getLogger(__name__)

MIN_SAMPLES_PER_REV = 16
"""Below this a one-sample lag is a large fraction of a tooth pitch: the check stays off."""

_STATE_VERSION = 1
_STRONG_LINE = 0.1
"""Lines used for the lag: template amplitude at least this share of the strongest line's.

The dominant shaft-synchronous lines of a gear signal are its mesh harmonics,
which a developing fault modulates but does not move. Weaker lines, among them
the structural resonances that a fault's impacts excite, would pull the lag
towards wherever the impacts fall once the fault grows.
"""
_NOISE_FLOOR = 1e-12
"""Per-bin noise power floor, relative to the largest bin, so an empty bin cannot explode."""

Complex = NDArray[np.complex128]

_TIME_SAMPLED = "the revolutions are resampled from time samples: no encoder pulse to miss"


def _spectra(rows: Block) -> Complex:
    """One-sided spectra of the rows without their mean (the DC bin is zero)."""
    spectra = np.fft.rfft(rows, axis=1)
    spectra[:, 0] = 0.0
    return spectra


def _bin_weights(p: int) -> NDArray[np.float64]:
    """How often each one-sided bin counts in the two-sided sum: 0 (DC), 2, 1 (Nyquist)."""
    weights = np.full(p // 2 + 1, 2.0)
    weights[0] = 0.0
    if p % 2 == 0:
        weights[-1] = 1.0
    return weights


def lags(
    spectra: Complex, matched: Complex, *, samples_per_rev: int, centre: int, window: int
) -> NDArray[np.float64]:
    """Sub-sample lag of each row against a template, searched in ``centre ± window``.

    Parameters
    ----------
    spectra : ndarray of complex, shape (n, p // 2 + 1)
        `numpy.fft.rfft` of the revolutions, DC bin zeroed.
    matched : ndarray of complex, shape (p // 2 + 1,)
        The matched filter: template spectrum over noise power per bin, with
        the bin weights of the two-sided sum applied.
    samples_per_rev : int
        ``p`` (an odd and the next even ``p`` have the same number of bins).
    centre, window : int
        Whole-sample lags searched: ``centre - window`` to ``centre + window``.

    Returns
    -------
    ndarray of float64, shape (n,)
        Lag ``τ`` such that row ``x[i] ≈ T[i + τ]``: +1 after a missed pulse.
        Sub-sample by a parabola through the correlation's peak and neighbours.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.sin(2 * np.pi * 3 * np.arange(64) / 64) + np.cos(2 * np.pi * 7 * np.arange(64) / 64)
    >>> g = np.fft.rfft(t) * 2.0
    >>> x = np.roll(t, -2)[None, :]  # x[i] = t[i + 2]
    >>> float(np.round(lags(np.fft.rfft(x), g, samples_per_rev=64, centre=0, window=3)[0], 6))
    2.0
    """
    grid = centre + np.arange(-window - 1, window + 2)
    bins = np.flatnonzero(matched)
    omega = 2.0 * np.pi * bins / samples_per_rev
    product = np.conj(spectra[:, bins]) * matched[bins]
    steer = np.exp(1j * np.outer(omega, grid))
    # an elementwise sum, not a matrix product: BLAS sums in an order that depends on
    # the block's row count, and a row's lag must not depend on what came with it
    corr = np.real(product[:, :, None] * steer[None, :, :]).sum(axis=1)
    peak = 1 + np.argmax(corr[:, 1:-1], axis=1)
    rows = np.arange(corr.shape[0])
    left, mid, right = corr[rows, peak - 1], corr[rows, peak], corr[rows, peak + 1]
    curvature = left - 2.0 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curvature < 0, 0.5 * (left - right) / curvature, 0.0)
    return np.asarray(grid[peak] + np.clip(delta, -0.5, 0.5), dtype=np.float64)


def _running_sum(total: NDArray[Any], rows: NDArray[Any]) -> NDArray[Any]:
    """``total`` plus each row in turn: the same bits whatever blocks the rows came in."""
    return np.asarray(np.cumsum(np.concatenate([total[None], rows]), axis=0)[-1])


class _Accumulator:
    """Running sums of spectra and their power: template and per-bin noise, without keeping rows."""

    def __init__(self, bins: int) -> None:
        self.count = 0
        self.sum = np.zeros(bins, dtype=np.complex128)
        self.power = np.zeros(bins, dtype=np.float64)

    def add(self, spectra: Complex) -> None:
        """Add rows one after the other (``cumsum``), so any cut into blocks sums the same."""
        self.count += spectra.shape[0]
        self.sum = _running_sum(self.sum, spectra)
        self.power = _running_sum(self.power, spectra.real**2 + spectra.imag**2)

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
        matched = np.where(np.isfinite(ratio), ratio, 0.0) * _bin_weights(p)
        return _round32(np.asarray(matched, dtype=np.complex128))

    def to_state(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "sum": encode_array(np.stack([self.sum.real, self.sum.imag])),
            "power": encode_array(self.power),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any], bins: int) -> _Accumulator:
        acc = cls(bins)
        pair = decode_array(state["sum"])
        power = decode_array(state["power"])
        if pair.shape != (2, bins) or power.shape != (bins,):
            raise StateError(f"encoder-slip sums have shapes {pair.shape}, {power.shape}")
        acc.count = int(state["count"])
        acc.sum = pair[0] + 1j * pair[1]
        acc.power = power
        return acc


def _round32(values: Complex) -> Complex:
    """``values`` as float32 pairs, so the in-memory filter equals the stored one bit for bit."""
    return values.real.astype(np.float32).astype(np.float64) + 1j * values.imag.astype(
        np.float32
    ).astype(np.float64)


def _encode_complex(values: Complex) -> dict[str, Any]:
    return encode_array(np.stack([values.real, values.imag]), dtype="float32")


def _decode_complex(state: Mapping[str, Any], bins: int) -> Complex:
    pair = decode_array(state)
    if pair.shape != (2, bins):
        raise StateError(f"encoder-slip filter has shape {pair.shape}, expected (2, {bins})")
    return np.asarray(pair[0] + 1j * pair[1], dtype=np.complex128)


class EncoderSlipTracker:
    """Learns a revolution template, then flags revolutions whose lag jumps by a sample.

    Parameters
    ----------
    learn_revolutions : int
        Healthy revolutions to learn on (the pipeline's learning period): the
        first half builds the calibration template, the second half measures
        the lag noise, all of them build the final template.
    window : int
        Whole samples searched either side of the current lag (keep it below
        half a tooth pitch).
    max_noise : float
        Largest RMS lag noise, in samples, at which the check stays on. At 0.1
        a false jump needs a 5-sigma excursion past half a sample (6e-7 per
        revolution for Gaussian noise: one in 20 days at one revolution a
        second); the simulated bench calibrates at 0.04, 12 sigma.
    min_calibration : int
        Fewest second-half revolutions to trust the noise estimate; with fewer
        the check stays off.
    label : str
        Names the asset in log messages.
    encoder_clocked : bool
        False for revolutions resampled from time samples: the check stays
        off (see the module docstring).
    """

    def __init__(
        self,
        *,
        learn_revolutions: int,
        window: int,
        max_noise: float,
        min_calibration: int,
        label: str = "",
        encoder_clocked: bool = True,
    ) -> None:
        self._label = label
        self._encoder_clocked = encoder_clocked
        self._first_half = learn_revolutions - learn_revolutions // 2
        self._second_half = learn_revolutions // 2
        self._window = window
        self._max_noise = max_noise
        self._min_calibration = min_calibration
        self._p: int | None = None
        self._acc: _Accumulator | None = None
        self._calibration: Complex | None = None
        self._lag_count = 0
        self._lag_sumsq = 0.0
        self._matched: Complex | None = None
        self.enabled: bool | None = None
        """None while learning; then whether jumps are detected for this asset."""
        self.noise: float | None = None
        """RMS lag noise measured in calibration, in samples (None before)."""
        self.offset = 0
        """The current whole-sample lag: total slips so far, missed minus extra pulses."""

    @property
    def learning(self) -> bool:
        """True until the template and the noise level are known."""
        return self.enabled is None

    def observe(self, rows: Block) -> NDArray[np.bool_]:
        """Take in sensor-healthy revolutions in order; return which ones jumped.

        ``rows`` are the revolutions the clipping and flat-line checks passed:
        they are learned on while learning, and checked afterwards.
        """
        jumped = np.zeros(rows.shape[0], dtype=np.bool_)
        if rows.shape[0] == 0 or (self.enabled is False):
            return jumped
        self._check_length(rows.shape[1])
        spectra = _spectra(rows)
        done = self._learn(spectra) if self.learning else 0
        if self.enabled and done < rows.shape[0]:
            jumped[done:] = self._track(spectra[done:])
        return jumped

    def _check_length(self, p: int) -> None:
        if self._p is None:
            self._p = p
            self._acc = _Accumulator(p // 2 + 1)
            if not self._encoder_clocked:
                self._finish(None, _TIME_SAMPLED)
            elif p < MIN_SAMPLES_PER_REV:
                self._finish(None, f"{p} samples per revolution are too few")
        elif p != self._p:
            raise ValueError(
                f"revolution has {p} samples, the encoder-slip check started on {self._p}"
            )

    def _learn(self, spectra: Complex) -> int:
        """Learn from the leading rows; returns how many were taken."""
        acc = self._acc
        assert acc is not None and self._p is not None
        taken = 0
        if acc.count < self._first_half:
            taken = min(self._first_half - acc.count, spectra.shape[0])
            acc.add(spectra[:taken])
            if acc.count == self._first_half:
                self._calibration = acc.matched(self._p)
        wanted = self._first_half + self._second_half - acc.count
        more = min(wanted, spectra.shape[0] - taken)
        if more > 0 and self._calibration is not None:
            part = spectra[taken : taken + more]
            measured = lags(
                part, self._calibration, samples_per_rev=self._p, centre=0, window=self._window
            )
            self._lag_count += more
            self._lag_sumsq = float(_running_sum(np.array(self._lag_sumsq), measured**2))
            acc.add(part)
            taken += more
        if acc.count == self._first_half + self._second_half:
            self._finish_calibration()
        return taken

    def _finish_calibration(self) -> None:
        assert self._acc is not None and self._p is not None
        if self._lag_count < self._min_calibration:
            self._finish(None, f"{self._lag_count} calibration revolutions are too few")
            return
        noise = float(np.sqrt(self._lag_sumsq / self._lag_count))
        matched = self._acc.matched(self._p)
        if noise > self._max_noise:
            self._finish(
                noise,
                f"lag noise {noise:.3g} samples is above {self._max_noise:g}. Revolutions "
                "resampled from time samples (a tacho or the nominal speed, no encoder "
                "clocking the converter) always are: set sensor_faults: {encoder_clocked: "
                "false} for this asset and this notice goes. Encoder-clocked: look at the "
                "encoder's signal and the sensor, or raise pulse_max_noise",
            )
            return
        self._finish(noise, None, matched)

    def _finish(
        self, noise: float | None, why_off: str | None, matched: Complex | None = None
    ) -> None:
        self.noise = noise
        self.enabled = why_off is None
        self._matched = matched
        self._acc, self._calibration = None, None
        if why_off == _TIME_SAMPLED:
            log.info("asset %s: missed-pulse check off: %s", self._label, why_off)
        elif why_off is not None:
            log.warning("asset %s: missed-pulse check off: %s", self._label, why_off)

    def _track(self, spectra: Complex) -> NDArray[np.bool_]:
        assert self._matched is not None
        assert self._p is not None
        found = lags(
            spectra, self._matched, samples_per_rev=self._p, centre=self.offset, window=self._window
        )
        whole = np.rint(found)
        previous = np.concatenate(([self.offset], whole[:-1]))
        self.offset = int(whole[-1])
        return np.asarray(whole != previous, dtype=np.bool_)

    # -- state -------------------------------------------------------------------

    def save_state(self) -> dict[str, Any]:
        """Plain data: the learning sums while learning, the matched filter afterwards."""
        return {
            "version": _STATE_VERSION,
            "samples_per_rev": self._p,
            "enabled": self.enabled,
            "noise": self.noise,
            "offset": self.offset,
            "lag_count": self._lag_count,
            "lag_sumsq": self._lag_sumsq,
            "sums": None if self._acc is None else self._acc.to_state(),
            "calibration": None
            if self._calibration is None
            else _encode_complex(self._calibration),
            "matched": None if self._matched is None else _encode_complex(self._matched),
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore `save_state` output; raises `StateError` if it does not fit."""
        if state.get("version") != _STATE_VERSION:
            raise StateError(f"encoder-slip state version {state.get('version')!r}")
        try:
            p = state["samples_per_rev"]
            bins = 0 if p is None else int(p) // 2 + 1
            sums, calibration, matched = state["sums"], state["calibration"], state["matched"]
            self._acc = None if sums is None else _Accumulator.from_state(sums, bins)
            self._calibration = None if calibration is None else _decode_complex(calibration, bins)
            self._matched = None if matched is None else _decode_complex(matched, bins)
            self._p = None if p is None else int(p)
            self.enabled = None if state["enabled"] is None else bool(state["enabled"])
            self.noise = None if state["noise"] is None else float(state["noise"])
            self.offset = int(state["offset"])
            self._lag_count = int(state["lag_count"])
            self._lag_sumsq = float(state["lag_sumsq"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"encoder-slip state is incomplete: {exc}") from exc
        if self.enabled and self._matched is None:
            raise StateError("an enabled encoder-slip state must hold its matched filter")

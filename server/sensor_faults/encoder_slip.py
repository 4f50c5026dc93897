"""Missed (or extra) encoder pulses, seen as a jump of a revolution's angular lag.

With angular sampling every encoder pulse triggers one sample and ``p``
samples make a revolution. When a pulse is missed, the sample that pulse
should have taken is never taken: every later sample sits one angle step
further round than its index says, in that revolution and in every one after
it (without an index channel nothing re-aligns the count). An extra pulse (a
spike on the encoder line) does the same with the opposite sign.

So the tracker estimates, per revolution, the lag (in samples, with a
sub-sample part) that best aligns the revolution with a *template*, and
decides a slip on persistence: when the median of the last three lags (this
revolution's and the two before, relative to the current whole-sample
offset) is more than half a sample away, the offset steps by the rounded
median and this revolution is flagged. A slip is a step that every later
revolution keeps, so two of three revolutions keep it at once; a fault's
scatter is independent from one revolution to the next, and one wild lag
does not move a median. The price is a stated delay: a missed pulse in the
first half of revolution ``s`` (its lag is already past half a sample) is
flagged at ``s + 1``, one in its second half at ``s + 2``. One slip still
flags exactly one revolution.

The template starts as the synchronous average of the healthy learning
revolutions and then follows the gearbox (`slip_reference`): every 16
revolutions it moves a quarter of the way towards the mean and covariance of
the revolutions just seen, aligned by the slips found. A growing tooth fault
changes the lines' amplitudes and the template follows; a slip changes only
their phase, by a whole sample, and is not learned (revolutions more than
half a sample from the offset are left out). The sub-sample lag is refined by
least squares with the full covariance of the lines, which sees past the
fault's impact (one pulse a revolution that wanders in size and angle adds
the same two patterns to every line). Measured on the simulated spall
(`gearwatch.agent.simulator`, days 1 to 300, 100 revolutions a day, seeds 0
to 9): against the fixed healthy template the lag drifted by 0.5 samples and
scattered by 0.3 by day 200 and the old rule (whole-sample lag differing from
the previous) flagged from day ~70, hundreds of flags a life; now the lag
stays within 0.35 samples of the offset, the three-revolution median within
0.25, and no revolution is flagged.

The whole-sample estimate is the maximum of the noise-weighted cross-correlation (the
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
healthy), several slips of opposite sign inside one revolution or within
two revolutions of each other (they cancel before they persist), more than
``window`` samples of slip within one block (the search is centred on the
lag at the block's start) or a whole tooth pitch at once, a slip during a
fault so severe or so fast-changing that the lag scatter nears half a sample
even against the followed template (on the simulated spall the worst seed
reaches 0.35 at day 300; a gearbox changing within the reference's memory of
about 64 revolutions is not followed), a fractional drift of the lag (it is
followed, as a fault is), anything on an encoder with an index channel that
re-aligns every revolution (then no lag persists), and anything where it
turned itself off: the bearing and gearbox recordings of ``gearwatch
evaluate`` (time-sampled, resampled to angle) calibrate at 0.7 to 3 samples
of lag noise, so it is off for them.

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
depend on the rows it came with (``cumsum`` and elementwise sums, no BLAS;
the reference updates at fixed counts of tracked revolutions), so a server
fed in batches and a replay fed file by file hold the same state.

State: version 2 adds the reference and the lag history; version 3 leaves
out the matched filter once the reference is seeded (it is the reference's
`SlipReference.matched`, recomputed on restore, bit for bit), so a commit
does not rewrite 4.8 kB of filter, 601 complex lines of which 3 are not
zero, at every epoch. Version-1 and version-2 states are restored with the
meaning `EncoderSlipTracker.restore_state` documents.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.state_codec import decode_array, encode_array
from gearwatch.server.sensor_faults.slip_reference import EPOCH, SlipReference
from gearwatch.server.sensor_faults.slip_sums import LearningSums, running_sum

__all__ = ["MIN_SAMPLES_PER_REV", "EncoderSlipTracker", "LagSearch", "lags"]

log = logging.getLogger(__name__)

MIN_SAMPLES_PER_REV = 16
"""Below this a one-sample lag is a large fraction of a tooth pitch: the check stays off."""

_STATE_VERSION = 3
"""3 derives the filter from a seeded reference; 2 added the reference and the lag history."""
_VERSIONS = (1, 2, _STATE_VERSION)
_PERSIST = 3
"""Revolutions whose median lag decides a slip: a step is one that two of three keep."""
Complex = NDArray[np.complex128]

_TIME_SAMPLED = "the revolutions are resampled from time samples: no encoder pulse to miss"


def _spectra(rows: Block) -> Complex:
    """One-sided spectra of the rows without their mean (the DC bin is zero)."""
    spectra = np.fft.rfft(rows, axis=1)
    spectra[:, 0] = 0.0
    return spectra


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
    return LagSearch(matched, samples_per_rev=samples_per_rev, centre=centre, window=window)(
        spectra
    )


class LagSearch:
    """`lags` against one filter and centre, its steering terms computed once.

    The tracker searches every block of a stream against the same filter
    (it changes once per `EPOCH`) and, but after a slip, the same centre:
    the lines, their weights and the complex exponentials of the grid are the
    same each time, and cost as much as the search itself. The arithmetic is
    `lags`' own, in the same order, so the lags are the same bits.
    """

    def __init__(self, matched: Complex, *, samples_per_rev: int, centre: int, window: int) -> None:
        self.matched = matched
        self.centre = centre
        self.grid = centre + np.arange(-window - 1, window + 2)
        self.bins = np.flatnonzero(matched)
        omega = 2.0 * np.pi * self.bins / samples_per_rev
        self.weights = matched[self.bins]
        self.steer = np.exp(1j * np.outer(omega, self.grid))[None, :, :]

    def __call__(self, spectra: Complex) -> NDArray[np.float64]:
        """The lag of each row of ``spectra`` (full one-sided spectra, DC bin zeroed)."""
        product = np.conj(spectra[:, self.bins]) * self.weights
        # an elementwise sum, not a matrix product: BLAS sums in an order that depends on
        # the block's row count, and a row's lag must not depend on what came with it
        corr = np.real(product[:, :, None] * self.steer).sum(axis=1)
        peak = 1 + np.argmax(corr[:, 1:-1], axis=1)
        rows = np.arange(corr.shape[0])
        left, mid, right = corr[rows, peak - 1], corr[rows, peak], corr[rows, peak + 1]
        curvature = left - 2.0 * mid + right
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(curvature < 0, 0.5 * (left - right) / curvature, 0.0)
        return np.asarray(self.grid[peak] + np.clip(delta, -0.5, 0.5), dtype=np.float64)


def _encode_complex(values: Complex) -> dict[str, Any]:
    return encode_array(np.stack([values.real, values.imag]), dtype="float32")


def _decode_complex(state: Mapping[str, Any], bins: int) -> Complex:
    pair = decode_array(state)
    if pair.shape != (2, bins):
        raise StateError(f"encoder-slip filter has shape {pair.shape}, expected (2, {bins})")
    return np.asarray(pair[0] + 1j * pair[1], dtype=np.complex128)


class EncoderSlipTracker:
    """Learns a revolution template, then flags revolutions whose lag steps by a sample and stays.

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
        self._acc: LearningSums | None = None
        self._calibration: Complex | None = None
        self._lag_count = 0
        self._lag_sumsq = 0.0
        self._matched: Complex | None = None
        self._reference: SlipReference | None = None
        self._history = [0.0] * (_PERSIST - 1)
        self._search: LagSearch | None = None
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
            self._acc = LearningSums(p // 2 + 1)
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
            self._lag_sumsq = float(running_sum(np.array(self._lag_sumsq), measured**2))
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
        bins = np.flatnonzero(matched)
        count = self._acc.count
        self._reference = SlipReference.from_learning(
            bins, self._p, self._acc.sum[bins] / count, self._acc.power[bins] / count
        )
        self._finish(noise, None, self._reference.matched(self._p // 2 + 1))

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
        """Decide each row in turn, cut at the reference's epoch ends (so at fixed row counts)."""
        reference = self._reference
        assert reference is not None
        jumped = np.zeros(spectra.shape[0], dtype=np.bool_)
        start = 0
        while start < spectra.shape[0]:
            stop = min(spectra.shape[0], start + EPOCH - reference.rows)
            jumped[start:stop] = self._track_part(spectra[start:stop], reference)
            start = stop
        return jumped

    def _track_part(self, spectra: Complex, reference: SlipReference) -> NDArray[np.bool_]:
        """Lags against the current filter, the persistence decision, then the reference update."""
        coarse = self._lag_search()(spectra)
        lines = spectra[:, reference.bins]
        found = reference.refine(lines, coarse)
        jumped, offsets, keep = self._decide(found.tolist())
        aligned = lines * np.exp(-1j * np.outer(offsets, reference.omega))
        if reference.add(aligned, keep):
            self._matched = reference.matched(self._p_checked // 2 + 1)
        return jumped

    @property
    def _p_checked(self) -> int:
        assert self._p is not None
        return self._p

    def _lag_search(self) -> LagSearch:
        """The search against the current filter and offset (rebuilt when either moves)."""
        assert self._matched is not None
        search = self._search
        if search is None or search.matched is not self._matched or search.centre != self.offset:
            search = LagSearch(
                self._matched,
                samples_per_rev=self._p_checked,
                centre=self.offset,
                window=self._window,
            )
            self._search = search
        return search

    def _decide(
        self, found: list[float]
    ) -> tuple[NDArray[np.bool_], NDArray[np.int64], NDArray[np.bool_]]:
        """The persistence rule row by row: jumped, the offset after each row, rows to learn on.

        Plain floats, not numpy scalars: ``round`` rounds half to even, as
        ``numpy.rint`` does, and the median of three is the middle of their sort.
        """
        count = len(found)
        jumped = [False] * count
        offsets = [0] * count
        keep = [False] * count
        history, offset = self._history, self.offset
        for i, lag in enumerate(found):
            recent = [*history, lag - offset]
            step = round(sorted(recent)[len(recent) // 2])
            if step != 0:
                offset += step
                recent = [d - step for d in recent]
                jumped[i] = True
            history = recent[1:]
            offsets[i] = offset
            keep[i] = abs(recent[-1]) <= 0.5
        self._history, self.offset = history, offset
        return (
            np.array(jumped, dtype=np.bool_),
            np.array(offsets, dtype=np.int64),
            np.array(keep, dtype=np.bool_),
        )

    # -- state -------------------------------------------------------------------

    def save_state(self) -> dict[str, Any]:
        """Plain data: the learning sums while learning; then filter, reference and lag history."""
        return {
            "version": _STATE_VERSION,
            "samples_per_rev": self._p,
            "enabled": self.enabled,
            "noise": self.noise,
            "offset": self.offset,
            "history": list(self._history),
            "lag_count": self._lag_count,
            "lag_sumsq": self._lag_sumsq,
            "sums": None if self._acc is None else self._acc.to_state(),
            "calibration": None
            if self._calibration is None
            else _encode_complex(self._calibration),
            "matched": None
            if self._matched is None or self._filter_derived()
            else _encode_complex(self._matched),
            "reference": None if self._reference is None else self._reference.to_state(),
        }

    def _filter_derived(self) -> bool:
        """True when the filter is the seeded reference's (`SlipReference.matched`): not stored.

        The tracker sets it so at the end of calibration and of every epoch,
        and restores the reference's template and moment exactly, so the
        filter recomputed on restore is the one in memory at the save.
        """
        return self._reference is not None and self._reference.seeded

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore `save_state` output; raises `StateError` if it does not fit.

        A version-1 state (saved before the reference followed the gearbox)
        holds a fixed filter, the whole-sample offset and no lag history. It
        is restored as exactly that: the offset is taken as the slips so far,
        the two revolutions before are taken at that offset (history zero),
        and the version-1 filter is used until the first `EPOCH` tracked
        revolutions have seeded the reference, which then replaces it. A
        version-1 state saved during a large fault may so flag in that first
        epoch what version 1 would have flagged.
        """
        version = state.get("version")
        if version not in _VERSIONS:
            raise StateError(f"encoder-slip state version {version!r}")
        try:
            p = state["samples_per_rev"]
            bins = 0 if p is None else int(p) // 2 + 1
            sums, calibration, matched = state["sums"], state["calibration"], state["matched"]
            self._acc = None if sums is None else LearningSums.from_state(sums, bins)
            self._calibration = None if calibration is None else _decode_complex(calibration, bins)
            self._matched = None if matched is None else _decode_complex(matched, bins)
            self._p = None if p is None else int(p)
            self.enabled = None if state["enabled"] is None else bool(state["enabled"])
            self.noise = None if state["noise"] is None else float(state["noise"])
            self.offset = int(state["offset"])
            self._lag_count = int(state["lag_count"])
            self._lag_sumsq = float(state["lag_sumsq"])
            self._reference, self._history = self._restore_tracking(state, version)
            if self._matched is None and self._filter_derived() and self._p is not None:
                assert self._reference is not None
                self._matched = self._reference.matched(self._p // 2 + 1)
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"encoder-slip state is incomplete: {exc}") from exc
        if self.enabled and (self._matched is None or self._reference is None):
            raise StateError("an enabled encoder-slip state must hold its filter and reference")

    def _restore_tracking(
        self, state: Mapping[str, Any], version: int
    ) -> tuple[SlipReference | None, list[float]]:
        """The reference and lag history of a state (version 1: seeded afresh, see above)."""
        quiet = [0.0] * (_PERSIST - 1)
        stored_filter = self._matched is not None or (version == _STATE_VERSION and self.enabled)
        if self._p is None or not stored_filter:
            return None, quiet
        if version == 1:  # a filter of its own: only a version-3 one may be left out
            assert self._matched is not None
            return SlipReference(np.flatnonzero(self._matched), self._p, None, None, 0), quiet
        history = [float(d) for d in state["history"]]
        if len(history) != _PERSIST - 1 or not all(np.isfinite(history)):
            raise StateError(f"encoder-slip lag history {history!r}")
        reference = state["reference"]
        restored = None if reference is None else SlipReference.from_state(reference, self._p)
        return restored, history

"""Cut a recording into revolutions: equal-angle samples, one row per shaft turn.

Gear faults repeat once per revolution of the damaged gear, so every detector
works on revolutions sampled at equal *angle* steps: then a tooth always falls
on the same columns whatever the speed. Three sources of angle are handled:

- **angular** samples, already one per encoder pulse: reshape;
- **constant speed** (nominal rpm, no tacho): a revolution lasts ``fs·60/rpm``
  input samples, generally not a whole number, so the samples are resampled;
- **tacho**: a once-per-revolution pulse marks each revolution's start, and the
  samples between two pulses are resampled to ``samples_per_rev`` points.

Resampling uses the band-limited `~gearwatch.agent.resampling.resample_at`,
never linear interpolation (see that module for why). Only whole revolutions
whose resampling kernel lies entirely inside the recording are produced; a
revolution never spans two recordings, because each call frames one recording.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gearwatch.agent.recordings import Recording
from gearwatch.agent.resampling import full_support, resample_at
from gearwatch.common.wire import MIN_SAMPLES_PER_REV

__all__ = [
    "ALIAS_GUARD",
    "HALF_WIDTH",
    "MIN_SAMPLES_PER_REV",
    "Framing",
    "Revolutions",
    "cut_by_tacho",
    "cut_revolutions",
    "edge_level",
    "frame_recording",
    "revolution_cutoff",
    "revolution_half_width",
]


HALF_WIDTH = 16
"""Kernel half width used by framing, in *output* samples (input samples when upsampling).

The kernel's transition band is about ``2.6 / half_width`` cycles per input
sample wide (`resample_at`). Downsampling a revolution of ``L`` input samples
to ``p`` (ratio ``R = L / p > 1``) puts the cut-off at ``0.45 / R`` cycles
per input sample, so a fixed half width would leave a transition band wider
than the pass band: at 4:1 an order at 0.6 of the new Nyquist lost 8 % of its
amplitude and an order at 1.3 times it folded back only 30 dB down; at 10:1,
30 % and 12 dB. `revolution_half_width` scales the half width with ``R``
instead, so the response is the same at every ratio in output samples (the
figures are under `ALIAS_GUARD`).
"""

ALIAS_GUARD = 0.9
"""Fraction of the lower Nyquist used as resampling cut-off.

The kernel's transition band (about ±0.08 cycles per output sample at
`HALF_WIDTH` 16, at any ratio: `revolution_half_width`) straddles the
cut-off. A cut-off at Nyquist itself would let content just above Nyquist
through half-attenuated and fold it onto the top orders; at 90 % the Nyquist
frequency is 15–30 dB down instead, at the cost of the top tenth of the
order band, which is the least reliable part of it anyway.

The resulting response, for any ratio of input to output samples (tested in
``tests/agent/test_framing_ratios.py`` from 1.5:1 to 40:1): pass band up to
0.74 of the output Nyquist order (``0.37·samples_per_rev``), amplitude within
0.1 %; stop band from 1.25 of it (``0.625·samples_per_rev``: whatever folds
back from there lands in the pass band), at least 60 dB down (measured: 75 dB
or more); in between, the top orders fade out.
"""


@dataclass(frozen=True)
class Framing:
    """How to turn a recording's samples into revolutions.

    Parameters
    ----------
    samples_per_rev : int
        Points per revolution in the output (≥ 8).
    fs : float or None
        Sampling rate of the input in Hz. ``None`` either because the samples
        are angular (with ``rpm`` also ``None``) or because the recording states
        its own rate (a WAV file); `frame_recording` then takes it from there.
    rpm : float or None
        Constant shaft speed in revolutions per minute; ``None`` for angular
        samples or when a tacho channel gives the speed.

    Raises
    ------
    ValueError
        If ``samples_per_rev`` is not an integer ≥ 8, or ``fs`` / ``rpm`` is
        given but not a positive finite number.

    Notes
    -----
    ``fs`` and ``rpm`` need not come together: ``rpm`` alone takes the rate
    from the recording, ``fs`` alone suits a tacho recording from a file that
    states no rate. Constant-speed framing still needs both by the time it
    runs, and says so if one is missing; neither means angular samples.
    """

    samples_per_rev: int = 1200
    fs: float | None = None
    rpm: float | None = None

    def __post_init__(self) -> None:
        _check_samples_per_rev(self.samples_per_rev)
        for name in ("fs", "rpm"):
            value = getattr(self, name)
            if value is not None:
                _check_positive(name, value)

    @property
    def angular(self) -> bool:
        """True when the samples are already one per encoder step (no fs, no rpm)."""
        return self.fs is None and self.rpm is None


@dataclass(frozen=True, eq=False)
class Revolutions:
    """Revolutions cut from one recording.

    Parameters
    ----------
    block : numpy.ndarray, shape (n, samples_per_rev)
        One row per whole revolution, float64 (a fresh array the caller owns).
    dropped_samples : int
        Input samples that belong to no row: the part before the first whole
        revolution (at constant speed, the resampling kernel's lead-in; with a
        tacho, the samples before the first usable pulse) and the trailing
        remainder too short for a whole revolution.
    """

    block: NDArray[np.float64]
    dropped_samples: int

    def __post_init__(self) -> None:
        if self.block.ndim != 2:
            raise ValueError(f"block must be 2-D (revolutions, samples); got {self.block.shape}")
        if self.dropped_samples < 0:
            raise ValueError(f"dropped_samples must be ≥ 0; got {self.dropped_samples}")

    def __len__(self) -> int:
        return int(self.block.shape[0])


def cut_revolutions(samples: ArrayLike, framing: Framing) -> Revolutions:
    """Cut one recording's samples into revolutions, angular or at constant speed.

    Angular framing reshapes every ``samples_per_rev`` samples into a row. At
    constant speed a revolution lasts ``L = fs·60/rpm`` input samples and
    sample ``j`` of revolution ``k`` is taken at input position
    ``s + (k + j/samples_per_rev)·L``, band-limited with cut-off
    ``ALIAS_GUARD · min(0.5, 0.5·samples_per_rev/L)`` (the lower of the two
    Nyquist frequencies, in cycles per input sample) and a kernel of
    `revolution_half_width` taps either side. Without a tacho there is no
    angle reference, so the start ``s`` (``HALF_WIDTH − 1`` unless
    downsampling widens the kernel) is simply the first position whose kernel
    lies fully inside the data.

    Parameters
    ----------
    samples : array_like, shape (n,)
        One recording's samples, finite.
    framing : Framing
        Angular, or with both ``fs`` and ``rpm``.

    Returns
    -------
    Revolutions
        The whole revolutions and the count of samples left out.

    Raises
    ------
    ValueError
        If ``samples`` is not 1-D and finite, or the framing gives only one of
        ``fs`` and ``rpm``.

    Notes
    -----
    A constant-speed record of exactly ``m·L`` samples yields ``m − 1``
    revolutions, not ``m``: the last one's final output sample would sit past
    the last input sample. A FEMTO/PRONOSTIA record (2560 samples at 25.6 kHz,
    1800 rpm, ``L`` = 853.3) therefore gives 2 revolutions and drops 853 samples.

    Examples
    --------
    >>> import numpy as np
    >>> revs = cut_revolutions(np.arange(20.0), Framing(samples_per_rev=8))
    >>> revs.block.shape, revs.dropped_samples
    ((2, 8), 4)
    """
    signal = _as_samples(samples, "samples")
    if framing.angular:
        return _cut_angular(signal, framing.samples_per_rev)
    fs, rpm = _constant_speed(framing)
    return _cut_constant_speed(signal, framing.samples_per_rev, fs * 60.0 / rpm)


def cut_by_tacho(
    samples: ArrayLike,
    tacho: ArrayLike,
    *,
    fs: float,
    samples_per_rev: int,
    level: float | None = None,
) -> Revolutions:
    """Cut revolutions between the rising edges of a once-per-revolution pulse.

    Each rising edge through ``level`` is located to a fraction of a sample by
    linear interpolation between the two tacho samples around it (this is the
    pulse's edge, not the vibration, so linear is exact for a ramp-like edge).
    The vibration between two successive edges is then resampled to
    ``samples_per_rev`` points with `resample_at`, assuming the angle varies
    linearly within one revolution. An edge fires only after the tacho has
    fallen below the midpoint between its 5th percentile and ``level`` since
    the last edge, so noise on a slow edge cannot fire twice.

    Parameters
    ----------
    samples : array_like, shape (n,)
        Vibration samples, finite.
    tacho : array_like, shape (n,)
        The pulse channel, sampled with ``samples``.
    fs : float
        Sampling rate in Hz (for the report when too few pulses are found).
    samples_per_rev : int
        Points per revolution in the output (≥ 8).
    level : float or None, optional
        Threshold of the rising edge; by default midway between the tacho's
        5th and 95th percentiles. Pulses narrower than 5 % of the signal need
        an explicit level.

    Returns
    -------
    Revolutions
        One row per pair of successive edges whose resampling kernel lies
        inside the data.

    Raises
    ------
    ValueError
        If the inputs are not 1-D, finite and of equal length, or fewer than
        two rising edges are found.

    Examples
    --------
    >>> import numpy as np
    >>> n = np.arange(4000)
    >>> tacho = (n % 1000 < 100).astype(float)
    >>> cut_by_tacho(np.sin(n / 50), tacho, fs=1e4, samples_per_rev=64).block.shape
    (2, 64)
    """
    signal = _as_samples(samples, "samples")
    pulse = _as_samples(tacho, "tacho")
    if pulse.size != signal.size:
        raise ValueError(f"tacho has {pulse.size} samples but samples has {signal.size}")
    if signal.size == 0:
        raise ValueError("samples and tacho are empty; need at least two pulses")
    _check_positive("fs", fs)
    _check_samples_per_rev(samples_per_rev)
    edges = _rising_edges(pulse, level, fs)
    return _cut_between(signal, edges, samples_per_rev)


def frame_recording(recording: Recording, framing: Framing) -> Revolutions:
    """Frame a loaded recording, choosing the method from what it holds.

    A tacho channel wins (the speed is measured, not assumed); otherwise
    angular framing reshapes, and constant-speed framing resamples with
    ``framing.fs`` or, when that is ``None``, the rate the file states. An
    explicit ``framing.fs`` overrides the file's rate, for a calibrated clock.

    Parameters
    ----------
    recording : Recording
        One loaded file.
    framing : Framing
        Output size, and the speed and rate when there is no tacho.

    Returns
    -------
    Revolutions
        The whole revolutions of this recording.

    Raises
    ------
    ValueError
        If the sampling rate or speed needed is known neither from the framing
        nor from the recording, or the tacho has fewer than two pulses.
    """
    if recording.tacho is not None:
        fs = framing.fs if framing.fs is not None else recording.fs
        if fs is None:
            raise ValueError(
                f"{recording.path}: tacho framing needs the sampling rate; "
                "the file states none, so give Framing(fs=...)"
            )
        return cut_by_tacho(
            recording.samples, recording.tacho, fs=fs, samples_per_rev=framing.samples_per_rev
        )
    if not framing.angular and framing.fs is None and recording.fs is not None:
        framing = replace(framing, fs=recording.fs)
    return cut_revolutions(recording.samples, framing)


def _check_samples_per_rev(samples_per_rev: int) -> None:
    if (
        isinstance(samples_per_rev, bool)
        or not isinstance(samples_per_rev, numbers.Integral)
        or samples_per_rev < MIN_SAMPLES_PER_REV
    ):
        raise ValueError(
            f"samples_per_rev must be an integer ≥ {MIN_SAMPLES_PER_REV}; got {samples_per_rev!r}"
        )


def _check_positive(name: str, value: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ValueError(f"{name} must be a positive finite number; got {value!r}")


def _as_samples(values: ArrayLike, name: str) -> NDArray[np.float64]:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be 1-D; got shape {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        raise ValueError(
            f"{name} hold {int(bad.sum())} NaN or Inf values, the first at index "
            f"{int(np.argmax(bad))}; expected finite numbers"
        )
    return array


def _constant_speed(framing: Framing) -> tuple[float, float]:
    if framing.rpm is None:
        raise ValueError(
            f"Framing(fs={framing.fs}) has no rpm: constant-speed framing needs the shaft speed; "
            "give rpm, load a tacho channel, or give neither fs nor rpm for angular samples"
        )
    if framing.fs is None:
        raise ValueError(
            f"constant-speed framing at rpm={framing.rpm} needs the sampling rate: give "
            "Framing(fs=...) (frame_recording also takes it from a file that states it, like WAV)"
        )
    return framing.fs, framing.rpm


def revolution_cutoff(rev_len: float, samples_per_rev: int) -> float:
    """Cut-off in cycles per input sample for ``rev_len`` input samples per revolution.

    `ALIAS_GUARD` times the lower of the input and the output Nyquist, so a
    streamed revolution is filtered exactly as one cut from a whole recording.
    """
    return ALIAS_GUARD * min(0.5, 0.5 * samples_per_rev / rev_len)


def revolution_half_width(rev_len: float, samples_per_rev: int) -> int:
    """Kernel half width in input samples for ``rev_len`` input samples per revolution.

    `HALF_WIDTH` output samples: as many input samples when upsampling, ``R``
    times more when downsampling by ``R = rev_len / samples_per_rev``, so the
    transition band narrows with the cut-off and the anti-alias filter is the
    same at every ratio (the work per input sample stays the same, since
    there are ``R`` times fewer outputs).

    Examples
    --------
    >>> revolution_half_width(600.0, 1200), revolution_half_width(4800.0, 1200)
    (16, 64)
    """
    return math.ceil(HALF_WIDTH * max(1.0, rev_len / samples_per_rev))


def _empty(samples_per_rev: int, n_samples: int) -> Revolutions:
    return Revolutions(np.empty((0, samples_per_rev)), n_samples)


def _cut_angular(signal: NDArray[np.float64], samples_per_rev: int) -> Revolutions:
    count = signal.size // samples_per_rev
    block = signal[: count * samples_per_rev].reshape(count, samples_per_rev).copy()
    return Revolutions(block, signal.size - count * samples_per_rev)


def _cut_constant_speed(
    signal: NDArray[np.float64], samples_per_rev: int, rev_len: float
) -> Revolutions:
    """Revolutions from the first position whose kernel has full support, ``rev_len`` apart."""
    half_width = revolution_half_width(rev_len, samples_per_rev)
    lo, hi = full_support(signal.size, half_width=half_width)
    fractions = np.arange(samples_per_rev) / samples_per_rev
    whole = max(0, math.floor((hi - lo) / rev_len)) + 1
    starts = lo + np.arange(whole) * rev_len
    starts = starts[starts + fractions[-1] * rev_len < hi]
    if starts.size == 0:
        return _empty(samples_per_rev, signal.size)
    positions = starts[:, None] + fractions[None, :] * rev_len
    block = resample_at(
        signal,
        positions,
        cutoff=revolution_cutoff(rev_len, samples_per_rev),
        half_width=half_width,
    )
    covered = math.ceil(lo + starts.size * rev_len) - lo
    return Revolutions(block, signal.size - covered)


def _rising_edges(
    pulse: NDArray[np.float64], level: float | None, fs: float
) -> NDArray[np.float64]:
    """Fractional positions of the rising edges through ``level`` (with re-arm hysteresis)."""
    p5, p95 = (float(v) for v in np.percentile(pulse, [5.0, 95.0]))
    threshold = edge_level(level, p5, p95)
    rearm = 0.5 * (p5 + threshold) if p5 < threshold else threshold
    event = np.zeros(pulse.size, dtype=np.int8)
    event[pulse < rearm] = -1
    event[pulse >= threshold] = 1
    latest = np.maximum.accumulate(np.where(event != 0, np.arange(pulse.size), 0))
    state = event[latest]
    fire = np.flatnonzero((state[:-1] == -1) & (state[1:] == 1)) + 1
    if fire.size < 2:
        raise ValueError(
            f"tacho: found {fire.size} rising edge(s) through level {threshold:.6g} in "
            f"{pulse.size} samples ({pulse.size / fs:.4g} s at fs = {fs:g} Hz); need at least 2 "
            f"to bound one revolution (the tacho spans {pulse.min():.6g} to {pulse.max():.6g})"
        )
    before, after = pulse[fire - 1], pulse[fire]
    edges: NDArray[np.float64] = (fire - 1) + (threshold - before) / (after - before)
    return edges


def edge_level(level: float | None, p5: float, p95: float) -> float:
    """The rising-edge threshold: ``level`` if given, else midway between the percentiles."""
    if level is not None:
        if not math.isfinite(level):
            raise ValueError(f"level must be finite; got {level}")
        return float(level)
    if p95 <= p5:
        raise ValueError(
            f"tacho: 5th and 95th percentiles are both {p5:.6g}, so no default level exists "
            "(no pulses, or pulses narrower than 5 % of the signal); pass level="
        )
    return 0.5 * (p5 + p95)


def _cut_between(
    signal: NDArray[np.float64], edges: NDArray[np.float64], samples_per_rev: int
) -> Revolutions:
    """Resample the vibration between successive edges, keeping fully supported revolutions."""
    fractions = np.arange(samples_per_rev) / samples_per_rev
    starts, lengths = edges[:-1], np.diff(edges)
    widths = np.array([revolution_half_width(n, samples_per_rev) for n in lengths.tolist()])
    lo, hi = widths - 1, signal.size - widths  # `full_support` of each revolution's kernel
    keep = (starts >= lo) & (starts + fractions[-1] * lengths < hi)
    starts, lengths, widths = starts[keep], lengths[keep], widths[keep]
    if starts.size == 0:
        return _empty(samples_per_rev, signal.size)
    rows = [
        resample_at(
            signal,
            start + fractions * length,
            cutoff=revolution_cutoff(length, samples_per_rev),
            half_width=width,
        )
        for start, length, width in zip(
            starts.tolist(), lengths.tolist(), widths.tolist(), strict=True
        )
    ]
    covered = math.ceil(starts[-1] + lengths[-1]) - math.ceil(starts[0])
    return Revolutions(np.stack(rows), signal.size - covered)

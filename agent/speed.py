"""Shaft speed and revolution period from the vibration itself, for inputs without a tacho.

A gear's strongest line is its mesh: ``teeth`` cycles per revolution of the
shaft it sits on. Finding that line's frequency within the band the speed can
be in gives the speed (as MATLAB's ``tachorpm``/``rpmtrack`` do from an
order's ridge); for a recording whose sampling rate nobody knows, the same
line in cycles per *sample* gives the revolution period in samples. Without
a tooth count, the autocorrelation's highest peak within a stated range of
lags gives the period.

Accuracy (tested, ``tests/agent/test_speed.py``; measured, then the test's
tolerance): on the simulator, one second of signal at 760 to 1240 rpm,
within 0.0003 % of the true speed (0.01 %); on the shared CWRU recordings
(48 kHz, no gear: the shaft's own line, ``teeth=1``, 4 s), within 0.14 % of
the speed logged in each file (0.2 %); on the shared SpectraQuest recordings
(rate unknown) the mesh-line period (32 teeth) and 1/5 of the
autocorrelation's hunting period agree within 0.012 % (0.05 %).

The band must be narrower than an octave (``rpm_max < 2·rpm_min``): then no
harmonic of the mesh of any speed in the band falls inside it. The agent
cannot import `gearwatch.plugins` (where the TSA's mesh-order estimate
lives), so this is its own, frequency-domain, estimate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MIN_PROMINENCE",
    "PeriodEstimate",
    "SpeedEstimator",
    "estimate_period",
    "line_frequency",
    "mesh_speed",
    "mesh_speed_estimator",
    "revolution_period",
]

MIN_PROMINENCE = 8.0
"""A line counts only if it stands this many times above the band's median magnitude."""

_PAD = 8  # zero padding: the FFT grid is 8 times finer than the record's resolution


def _as_signal(signal: ArrayLike) -> NDArray[np.float64]:
    data = np.asarray(signal, dtype=np.float64)
    if data.ndim != 1 or data.size < 16:
        raise ValueError(f"signal must be 1-D with at least 16 samples, got shape {data.shape}")
    if not np.isfinite(data).all():
        raise ValueError("signal holds NaN or infinite values")
    return data


def line_frequency(signal: ArrayLike, *, low: float, high: float) -> float | None:
    """The strongest spectral line between ``low`` and ``high``, in cycles per sample.

    Hann window, zero padding, and a parabola through the log magnitudes of
    the peak's bin and its neighbours (accurate to a small fraction of a bin).

    Parameters
    ----------
    signal : array_like, 1-D
        Time samples.
    low, high : float
        The band, in cycles per sample, ``0 < low < high <= 0.5``.

    Returns
    -------
    float or None
        The line's frequency; None if nothing in the band stands
        `MIN_PROMINENCE` times above the band's median (no clear line).

    Examples
    --------
    >>> n = np.arange(4096)
    >>> round(line_frequency(np.sin(2 * np.pi * 0.1234 * n), low=0.1, high=0.15), 5)
    0.1234
    """
    found = _line(_as_signal(signal), low, high)
    return None if found is None else found[0]


def _line(data: NDArray[np.float64], low: float, high: float) -> tuple[float, float] | None:
    """`line_frequency`, and how many times the line stands above the band's median."""
    if not 0 < low < high <= 0.5:
        raise ValueError(f"need 0 < low < high <= 0.5 cycles per sample, got {low}, {high}")
    size = 1 << math.ceil(math.log2(data.size * _PAD))
    window = np.hanning(data.size)
    magnitude = np.abs(np.fft.rfft((data - data.mean()) * window, n=size))
    lo, hi = math.ceil(low * size), math.floor(high * size)
    if hi - lo < 2:
        raise ValueError("the band is narrower than the spectrum's resolution: use more samples")
    band = magnitude[lo : hi + 1]
    peak = int(np.argmax(band))
    median = float(np.median(band))
    if band[peak] < MIN_PROMINENCE * median or peak in (0, band.size - 1):
        return None
    a, b, c = np.log(band[peak - 1 : peak + 2] + 1e-300)
    shift = 0.5 * (a - c) / (a - 2 * b + c)
    prominence = float(band[peak]) / median if median > 0 else math.inf
    return float((lo + peak + shift) / size), prominence


def mesh_speed(
    signal: ArrayLike, *, fs: float, teeth: int, rpm_min: float, rpm_max: float
) -> float | None:
    """Shaft speed in rpm from the mesh line of a gear with ``teeth`` teeth on that shaft.

    Parameters
    ----------
    signal : array_like, 1-D
        Vibration sampled at ``fs`` Hz, at a roughly constant speed (a second
        or so; the estimate is the mean speed over it).
    fs : float
        Sampling rate in Hz.
    teeth : int
        Teeth of the gear on the shaft whose speed is wanted.
    rpm_min, rpm_max : float
        The speeds the shaft can run at; ``rpm_max < 2·rpm_min``.

    Returns
    -------
    float or None
        The speed; None if the mesh line is not clear in the band.

    Examples
    --------
    >>> t = np.arange(24000) / 24000.0
    >>> round(mesh_speed(np.sin(2 * np.pi * 20 * 1010 / 60 * t), fs=24000.0, teeth=20,
    ...                  rpm_min=700.0, rpm_max=1300.0), 1)
    1010.0
    """
    if teeth < 1:
        raise ValueError(f"teeth must be >= 1, got {teeth}")
    if not 0 < rpm_min < rpm_max < 2 * rpm_min:
        raise ValueError(
            f"need 0 < rpm_min < rpm_max < 2·rpm_min (less than an octave), got {rpm_min}, "
            f"{rpm_max}"
        )
    if not fs > 0:
        raise ValueError(f"fs must be positive, got {fs}")
    high = teeth * rpm_max / 60.0 / fs
    if high > 0.5:
        raise ValueError(f"the mesh at {rpm_max} rpm ({high * fs:.0f} Hz) is above fs/2")
    line = line_frequency(signal, low=teeth * rpm_min / 60.0 / fs, high=high)
    return None if line is None else line * fs * 60.0 / teeth


def revolution_period(
    signal: ArrayLike,
    *,
    min_samples: float,
    max_samples: float,
    teeth: int | None = None,
) -> float | None:
    """Samples per revolution of a recording whose sampling rate is unknown.

    Parameters
    ----------
    signal : array_like, 1-D
        The vibration, at a constant speed.
    min_samples, max_samples : float
        The range the period lies in. With ``teeth`` it must be less than an
        octave; without, it should hold one revolution and not two.
    teeth : int or None
        Teeth of the gear on the shaft: the period is ``teeth`` over the mesh
        line's frequency in cycles per sample (the more precise way). None:
        the lag of the autocorrelation's highest peak in the range.

    Returns
    -------
    float or None
        Samples per revolution (fractional); None if no clear line (with ``teeth``).

    Examples
    --------
    >>> n = np.arange(20000)
    >>> signal = np.sin(2 * np.pi * 20 * n / 437.5) + 0.3 * np.sin(2 * np.pi * n / 437.5)
    >>> round(revolution_period(signal, min_samples=300, max_samples=550, teeth=20), 2)
    437.5

    Without teeth, the lags of whole tooth periods compete with the revolution's
    (the mesh alone repeats there): the range must exclude them, or the
    signal must repeat exactly once a revolution.

    >>> round(revolution_period(signal, min_samples=420, max_samples=450), 1)
    437.5
    """
    data = _as_signal(signal)
    if not 2 <= min_samples < max_samples < data.size:
        raise ValueError(
            f"need 2 <= min_samples < max_samples < the signal's {data.size} samples, got "
            f"{min_samples}, {max_samples}"
        )
    if teeth is not None:
        if max_samples >= 2 * min_samples:
            raise ValueError("with teeth, the period range must be less than an octave")
        line = line_frequency(data, low=teeth / max_samples, high=min(0.5, teeth / min_samples))
        return None if line is None else teeth / line
    return _autocorrelation_peak(data, min_samples, max_samples)


def _autocorrelation_peak(data: NDArray[np.float64], low: float, high: float) -> float:
    """Lag of the highest autocorrelation peak in ``[low, high]``, to a fraction of a sample."""
    centred = data - data.mean()
    size = 1 << math.ceil(math.log2(2 * data.size))
    spectrum = np.fft.rfft(centred, n=size)
    correlation = np.fft.irfft(np.abs(spectrum) ** 2, n=size)[: data.size]
    correlation /= data.size - np.arange(data.size)  # unbiased: long lags are not penalised
    lo, hi = max(1, math.ceil(low)), min(data.size - 2, math.floor(high))
    lag = lo + int(np.argmax(correlation[lo : hi + 1]))
    a, b, c = correlation[lag - 1 : lag + 2]
    curvature = a - 2 * b + c
    shift = 0.5 * (a - c) / curvature if curvature < 0 else 0.0
    return float(lag + shift)


@dataclass(frozen=True)
class PeriodEstimate:
    """A recording's revolution period, how it was found, and how far to trust it.

    Attributes
    ----------
    samples : float
        Samples per revolution (fractional).
    confidence : float
        0 to 1. From the mesh line: ``1 − MIN_PROMINENCE / prominence`` (0
        for a line just clear of the band's median, 0.9 for one 80 times
        above it). From the autocorrelation: `repeats`.
    method : str
        ``mesh line`` (with teeth) or ``autocorrelation``.
    repeats : float
        The signal's normalised autocorrelation at the period (lag rounded),
        0 to 1: the share of its variance that repeats once a revolution. A
        gear pair whose pattern repeats only every few revolutions (a hunting
        tooth) repeats little at one, however sharp its mesh line.
    prominence : float or None
        The mesh line over the band's median magnitude (None: autocorrelation).
    """

    samples: float
    confidence: float
    method: str
    repeats: float
    prominence: float | None = None


def estimate_period(
    signal: ArrayLike, *, min_samples: float, max_samples: float, teeth: int | None = None
) -> PeriodEstimate | None:
    """`revolution_period`, with its confidence: what ``gearwatch inspect FILE --period`` prints.

    Returns None when ``teeth`` is given and no clear mesh line is found.

    Examples
    --------
    >>> n = np.arange(20000)
    >>> signal = np.sin(2 * np.pi * 20 * n / 437.5) + 0.3 * np.sin(2 * np.pi * n / 437.5)
    >>> found = estimate_period(signal, min_samples=300, max_samples=550, teeth=20)
    >>> round(found.samples, 2), found.confidence > 0.9, found.method
    (437.5, True, 'mesh line')
    """
    data = _as_signal(signal)
    period = revolution_period(data, min_samples=min_samples, max_samples=max_samples, teeth=teeth)
    if period is None:
        return None
    repeats = _repeat_share(data, period)
    if teeth is None:
        return PeriodEstimate(period, repeats, "autocorrelation", repeats)
    found = _line(data, teeth / max_samples, min(0.5, teeth / min_samples))
    assert found is not None  # revolution_period found this very line
    prominence = found[1]
    confidence = max(0.0, 1.0 - MIN_PROMINENCE / prominence)
    return PeriodEstimate(period, confidence, "mesh line", repeats, prominence)


def _repeat_share(data: NDArray[np.float64], period: float) -> float:
    """Correlation of the signal with itself one period later (the lag rounded), clipped to 0..1."""
    lag = round(period)
    if not 0 < lag < data.size - 1:
        return 0.0
    a, b = data[:-lag] - data[:-lag].mean(), data[lag:] - data[lag:].mean()
    denominator = float(np.sqrt(np.dot(a, a) * np.dot(b, b)))
    if denominator == 0.0:
        return 0.0
    return float(min(1.0, max(0.0, np.dot(a, b) / denominator)))


class SpeedEstimator:
    """Shaft speed from the vibration as it streams in: one estimate per window of samples.

    Parameters
    ----------
    estimate : callable
        Maps a vibration window (1-D) to a speed in rpm, or None if unclear.
    window : int
        Samples per estimate; the latest estimate is stamped on the revolutions
        cut after it.
    """

    def __init__(
        self, estimate: Callable[[NDArray[np.float64]], float | None], *, window: int
    ) -> None:
        self._estimate = estimate
        self._window = window
        self._pending: list[NDArray[np.float64]] = []
        self._size = 0
        self.latest: float | None = None

    def push(self, vibration: NDArray[np.float64]) -> None:
        """Take new samples; estimate once a window is full."""
        self._pending.append(vibration)
        self._size += vibration.size
        if self._size >= self._window:
            data = np.concatenate(self._pending)
            self._pending, self._size = [], 0
            self.latest = self._estimate(data[-self._window :])

    def reset(self) -> None:
        """A hole in the signal: the window restarts (the latest value stays until replaced)."""
        self._pending, self._size = [], 0


def mesh_speed_estimator(
    *, fs: float, teeth: int, rpm: float, band: float, window_seconds: float = 1.0
) -> SpeedEstimator:
    """A `SpeedEstimator` from the mesh line, within ``rpm·(1 ± band)``.

    ``window_seconds`` of signal per estimate: long enough for a sharp line
    (resolution ``1/window_seconds`` Hz before interpolation), short enough
    to follow a slowly changing speed.
    """
    if not 0 < band < 1 / 3:
        raise ValueError(f"band must be in (0, 1/3) so the band is under an octave, got {band}")
    low, high = rpm * (1 - band), rpm * (1 + band)

    def estimate(window: NDArray[np.float64]) -> float | None:
        return mesh_speed(window, fs=fs, teeth=teeth, rpm_min=low, rpm_max=high)

    return SpeedEstimator(estimate, window=max(16, round(window_seconds * fs)))

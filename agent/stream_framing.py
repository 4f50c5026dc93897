"""Cutting revolutions out of a sample stream as it arrives, piece by piece.

`gearwatch.agent.framing` cuts a whole recording; a live stream never ends,
so these cutters take it in pieces of any size and keep only what a
revolution still needs. They give the same rows as the whole-recording
functions would (the tests hold them to it): the same band-limited
resampler, the same cut-off, the same edge rule, the same rule that a
revolution is kept only when its resampling kernel lies inside the data.

- `AngularCutter`: encoder-clocked samples, one per angular step: reshape.
- `EdgeCutter` with `SteadyEdges`: time samples at a constant nominal speed
  (``fs``, ``rpm``), revolution boundaries every ``fs·60/rpm`` samples.
- `EdgeCutter` with `TachoEdges`: boundaries at the rising edges of a
  once-per-revolution pulse channel; each revolution's speed is measured.

A tacho's edge level (unless given) comes from the first `CALIBRATION_SECONDS`
of the pulse (midway between its 5th and 95th percentiles, as
`~gearwatch.agent.framing.cut_by_tacho` takes it from a whole recording) and
then stays fixed. A window with no pulse (a machine standing still) is
passed over and the next one tried.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.framing import (
    edge_level,
    revolution_cutoff,
    revolution_half_width,
)
from gearwatch.agent.resampling import resample_at

__all__ = [
    "CALIBRATION_SECONDS",
    "MAX_REVOLUTION_SECONDS",
    "AngularCutter",
    "Cut",
    "EdgeCutter",
    "EdgeSource",
    "SteadyEdges",
    "StreamCutter",
    "TachoEdges",
]

log = logging.getLogger(__name__)

CALIBRATION_SECONDS = 2.0
"""Pulse samples (in seconds of signal) the default tacho level is taken from."""

MAX_REVOLUTION_SECONDS = 10.0
"""A revolution longer than this (below 6 rpm: a stopped machine) is not cut: bounded memory."""


@dataclass(frozen=True)
class Cut:
    """Revolutions cut from one piece of the stream, and the speed of each if measured."""

    rows: NDArray[np.float64]
    speeds_rpm: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.rows.shape[0])


class StreamCutter(Protocol):
    """Takes the stream in pieces and returns the whole revolutions each piece completes."""

    @property
    def dropped_samples(self) -> int:
        """Input samples in no revolution so far (the lead-in, gaps, the remainder at the end)."""
        ...

    def push(self, vibration: NDArray[np.float64], tacho: NDArray[np.float64] | None) -> Cut:
        """Take the next samples (and the pulse channel's, for a tacho); return what completes."""
        ...

    def finish(self) -> Cut:
        """The stream ended: return what can still be cut."""
        ...


class AngularCutter:
    """Every ``samples_per_rev`` samples are a revolution (encoder-clocked sampling)."""

    def __init__(self, samples_per_rev: int) -> None:
        self._spr = samples_per_rev
        self._rest = np.empty(0)

    @property
    def dropped_samples(self) -> int:
        """Samples waiting for the rest of their revolution (dropped if the stream ends)."""
        return int(self._rest.size)

    def push(self, vibration: NDArray[np.float64], tacho: NDArray[np.float64] | None) -> Cut:
        """Rows of every whole revolution now available."""
        data = np.concatenate([self._rest, vibration])
        whole = data.size // self._spr * self._spr
        self._rest = data[whole:]
        return Cut(data[:whole].reshape(-1, self._spr))

    def finish(self) -> Cut:
        """Nothing more: a partial revolution cannot be completed."""
        return Cut(np.empty((0, self._spr)))


class EdgeSource(Protocol):
    """Where revolution boundaries come from, in absolute (fractional) sample positions."""

    @property
    def horizon(self) -> float:
        """No boundary found later lies before this position."""
        ...

    def push(self, pulse: NDArray[np.float64] | None, end: int) -> list[float]:
        """Boundaries now known, the stream having ``end`` samples (``pulse``: the new ones)."""
        ...

    def finish(self) -> list[float]:
        """Boundaries that only the end of the stream settles."""
        ...


class SteadyEdges:
    """Boundaries every ``fs·60/rpm`` samples from the first fully supported position.

    The first boundary is where `~gearwatch.agent.framing.cut_revolutions`
    starts a recording's first revolution: the first position whose kernel
    (`~gearwatch.agent.framing.revolution_half_width` for ``samples_per_rev``)
    lies inside the data, so both cut the same rows.
    """

    def __init__(self, *, fs: float, rpm: float, samples_per_rev: int) -> None:
        self.revolution_samples = fs * 60.0 / rpm
        self._first = revolution_half_width(self.revolution_samples, samples_per_rev) - 1
        self._next = 0

    @property
    def horizon(self) -> float:
        """Boundaries are known ahead of the data."""
        return math.inf

    def _at(self, k: int) -> float:
        return self._first + k * self.revolution_samples

    def push(self, pulse: NDArray[np.float64] | None, end: int) -> list[float]:
        """Every boundary up to one revolution past ``end`` (so the last one can be bounded)."""
        found = []
        while self._at(self._next) <= end + self.revolution_samples:
            found.append(self._at(self._next))
            self._next += 1
        return found

    def finish(self) -> list[float]:
        """Nothing that the end settles."""
        return []


class TachoEdges:
    """Rising edges of a once-per-revolution pulse, found as the pulse arrives.

    The same rule as `~gearwatch.agent.framing.cut_by_tacho`: an edge is the
    first sample at or above the level after the pulse has been below the
    re-arm level, located to a fraction of a sample by linear interpolation.

    Parameters
    ----------
    fs : float
        Sampling rate in Hz (sets the calibration window).
    level : float or None
        Edge level; ``None`` takes it from the first window with pulses.
    """

    def __init__(self, *, fs: float, level: float | None = None) -> None:
        self._level = level
        self._window = max(2, int(CALIBRATION_SECONDS * fs))
        self._pending: list[NDArray[np.float64]] = []
        self._pending_size = 0
        self._pending_start = 0
        self._seen = 0
        self._thresholds: tuple[float, float] | None = None
        self._state = 0
        self._prev = math.nan
        self._warned = False

    @property
    def horizon(self) -> float:
        """An edge found later lies at or after the sample before the first one not examined."""
        start = self._seen if self._thresholds is not None else self._pending_start
        return float(start - 1)

    def push(self, pulse: NDArray[np.float64] | None, end: int) -> list[float]:
        """Edges among the new pulse samples (none while the level is being calibrated)."""
        if pulse is None:
            raise ValueError("a tacho stream needs its pulse channel")
        if self._thresholds is not None:
            return self._scan(pulse)
        self._pending.append(pulse)
        self._pending_size += pulse.size
        if self._pending_size < self._window:
            return []
        return self._calibrate()

    def finish(self) -> list[float]:
        """A stream shorter than the calibration window: calibrate on all of it."""
        if self._thresholds is None and self._pending:
            return self._calibrate()
        return []

    def _calibrate(self) -> list[float]:
        window = np.concatenate(self._pending)
        self._pending, self._pending_size = [], 0
        p5, p95 = (float(v) for v in np.nanpercentile(window, [5.0, 95.0]))
        if not (math.isfinite(p5) and math.isfinite(p95)) or (self._level is None and p95 <= p5):
            if not self._warned:
                log.warning(
                    "tacho: no pulses in %d samples (stopped machine?); trying the next ones",
                    window.size,
                )
                self._warned = True
            self._pending_start += window.size
            self._seen = self._pending_start
            return []
        threshold = edge_level(self._level, p5, p95)
        rearm = 0.5 * (p5 + threshold) if p5 < threshold else threshold
        self._thresholds = (threshold, rearm)
        self._seen = self._pending_start
        log.info("tacho: edge level %.6g, re-arm below %.6g", threshold, rearm)
        return self._scan(window)

    def _scan(self, pulse: NDArray[np.float64]) -> list[float]:
        assert self._thresholds is not None
        threshold, rearm = self._thresholds
        events = np.zeros(pulse.size + 1, dtype=np.int8)
        events[0] = self._state
        events[1:][pulse < rearm] = -1
        events[1:][pulse >= threshold] = 1
        latest = np.maximum.accumulate(np.where(events != 0, np.arange(events.size), 0))
        state = events[latest]
        fire = np.flatnonzero((state[:-1] == -1) & (state[1:] == 1))  # index into pulse
        before = np.concatenate([[self._prev], pulse])[fire]
        after = pulse[fire]
        edges = self._seen + (fire - 1) + (threshold - before) / (after - before)
        self._state = int(state[-1])
        self._prev = float(pulse[-1]) if pulse.size else self._prev
        self._seen += pulse.size
        return [float(e) for e in edges if math.isfinite(e)]


class EdgeCutter:
    """Resamples the vibration between successive boundaries to ``samples_per_rev`` points.

    Parameters
    ----------
    samples_per_rev : int
        Points per output revolution.
    fs : float
        Sampling rate in Hz (for the measured speed, and the stall bound).
    edges : EdgeSource
        `SteadyEdges` or `TachoEdges`.
    measured : bool
        Report each revolution's speed from its length (a tacho's edges).
    """

    def __init__(
        self, samples_per_rev: int, *, fs: float, edges: EdgeSource, measured: bool
    ) -> None:
        self._spr = samples_per_rev
        self._fs = fs
        self._edges = edges
        self._measured = measured
        self._fractions = np.arange(samples_per_rev) / samples_per_rev
        self._buffer = np.empty(0)
        self._start = 0  # absolute index of _buffer[0]
        self._seen = 0
        self._bounds: list[float] = []
        self._covered = 0.0
        self._max_length = MAX_REVOLUTION_SECONDS * fs
        self._last_length = 0.0  # input samples of the last revolution cut

    @property
    def dropped_samples(self) -> int:
        """Samples seen and in no revolution cut."""
        return max(0, self._seen - round(self._covered))

    def push(self, vibration: NDArray[np.float64], tacho: NDArray[np.float64] | None) -> Cut:
        """Take the next samples; return the revolutions they complete."""
        self._buffer = np.concatenate([self._buffer, vibration])
        self._seen += vibration.size
        self._bounds.extend(self._edges.push(tacho, self._seen))
        cut = self._cut()
        self._trim()
        return cut

    def finish(self) -> Cut:
        """Revolutions bounded by what only the end of the stream settles."""
        self._bounds.extend(self._edges.finish())
        return self._cut()

    def _cut(self) -> Cut:
        rows: list[NDArray[np.float64]] = []
        lengths: list[float] = []
        while len(self._bounds) >= 2:
            first, end = self._bounds[0], self._bounds[1]
            length = end - first
            width = revolution_half_width(length, self._spr)
            if first - self._start < width - 1 or length > self._max_length:
                self._bounds.pop(0)  # the kernel would reach before the data, or a stall
                continue
            if first + self._fractions[-1] * length >= self._seen - width:
                break  # its last point's kernel needs samples not yet here
            positions = first - self._start + self._fractions * length
            cutoff = revolution_cutoff(length, self._spr)
            rows.append(resample_at(self._buffer, positions, cutoff=cutoff, half_width=width))
            lengths.append(length)
            self._last_length = length
            self._covered += length
            self._bounds.pop(0)
        self._drop_stalled()
        block = np.stack(rows) if rows else np.empty((0, self._spr))
        speeds = 60.0 * self._fs / np.asarray(lengths) if self._measured else None
        return Cut(block, speeds)

    def _drop_stalled(self) -> None:
        """A lone boundary with no next one for `MAX_REVOLUTION_SECONDS`: the machine stopped."""
        if len(self._bounds) == 1 and self._seen - self._bounds[0] > self._max_length:
            log.info(
                "no revolution boundary for %.0f s: the machine stopped?", MAX_REVOLUTION_SECONDS
            )
            self._bounds.clear()

    def _trim(self) -> None:
        """Forget samples no revolution to come can need.

        A revolution's kernel reaches back `revolution_half_width` of its
        length, which is known only at its end: enough is kept for one twice
        as long as the last one or the one under way (a speed halving within
        a revolution), at most `MAX_REVOLUTION_SECONDS` long.
        """
        keep = min(self._bounds[0] if self._bounds else math.inf, self._edges.horizon)
        keep = min(keep, float(self._seen))
        if self._last_length:
            longest = min(self._max_length, 2.0 * max(self._last_length, self._seen - keep))
        else:  # nothing cut yet: the first revolution may be as long as any
            longest = self._max_length
        if len(self._bounds) >= 2:
            longest = max(longest, self._bounds[1] - self._bounds[0])
        reach = revolution_half_width(longest, self._spr)
        start = max(self._start, math.floor(keep) - reach + 1)
        if start > self._start:
            self._buffer = self._buffer[start - self._start :]
            self._start = start

"""Live acquisition: a bounded ring between a device's callback and the agent, and its source.

A device delivers samples on its own clock (a PortAudio callback, a DAQmx
read loop); the agent consumes them at the pace the server acknowledges. The
two meet in a `SampleRing`: the device side never waits (a callback that
blocks makes the driver drop samples silently), and when the ring is full
the newest chunk is discarded and counted. Whatever is lost, in the ring or
in the driver (PortAudio's ``input_overflow``, a DAQmx buffer overrun), is
carried to the consumer as the number of samples missing before the next
chunk, so it is reported, never hidden:

- `LiveSource` restarts its revolution cutters after a loss (a revolution
  spanning a hole would be the wrong shape: the phase of the shaft is lost),
  the load channel's with the vibration's, so loads stay with their revolutions;
- the revolutions the hole held are estimated (samples lost over samples per
  revolution, at least one) and handed on as the next block's ``lost_before``;
- the streaming client numbers them and sends them to the server as a
  ``Gap`` (`gearwatch.agent.send_buffer`), and logs each one.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.channels import (
    ChannelCutter,
    LoadedCut,
    LoadedCutter,
    VibrationChannel,
)
from gearwatch.agent.sources import MAX_BLOCK, Pacer, RevolutionBlock, SourceError
from gearwatch.agent.speed import SpeedEstimator
from gearwatch.agent.stream_framing import StreamCutter

__all__ = ["UNKNOWN_LOSS", "LiveSource", "Piece", "SampleRing"]

log = logging.getLogger(__name__)

UNKNOWN_LOSS = -1
"""``lost`` value for a loss the device reported without its size (counted as one revolution)."""


@dataclass(frozen=True)
class Piece:
    """Samples in acquisition order, and how many were lost just before them.

    Attributes
    ----------
    samples : ndarray of float64, shape (frames, channels)
        Consecutive frames.
    lost : int
        Frames missing between the previous piece and this one (0: none;
        `UNKNOWN_LOSS`: some, size unknown).
    """

    samples: NDArray[np.float64]
    lost: int = 0


class SampleRing:
    """A bounded queue of sample chunks that never blocks the device side.

    Parameters
    ----------
    capacity_frames : int
        Frames held at most; a chunk that does not fit is discarded whole
        and counted in `overrun_frames`.

    Examples
    --------
    >>> ring = SampleRing(4)
    >>> ring.push(np.zeros((3, 1))), ring.push(np.zeros((3, 1)))  # the second does not fit
    (True, False)
    >>> piece = ring.pop(timeout=0)
    >>> ring.push(np.ones((2, 1)))
    True
    >>> ring.pop(timeout=0).lost, ring.overrun_frames
    (3, 3)
    """

    def __init__(self, capacity_frames: int) -> None:
        if capacity_frames < 1:
            raise ValueError(f"capacity_frames must be at least 1, got {capacity_frames}")
        self.capacity_frames = capacity_frames
        self._chunks: deque[Piece] = deque()
        self._held = 0
        self._lost = 0  # lost since the last chunk queued
        self._closed = False
        self._error: BaseException | None = None
        self._cond = threading.Condition()
        self.overrun_frames = 0
        """Frames discarded because the ring was full (the consumer fell behind)."""
        self.device_lost_frames = 0
        """Frames the device reported lost (known sizes only)."""
        self.overruns = 0
        """Loss events, of either kind."""

    def push(self, samples: NDArray[np.float64], *, lost: int = 0) -> bool:
        """Queue a chunk (called by the device; never waits); False if it was discarded.

        ``lost`` is what the device says it lost before this chunk.
        """
        with self._cond:
            if self._closed:  # stopped: what the device still delivers is not wanted
                return False
            if lost:
                self._note_loss(lost)
                self.device_lost_frames += max(lost, 0)
            frames = int(samples.shape[0])
            if self._held + frames > self.capacity_frames:
                self.overrun_frames += frames
                self._note_loss(frames)
                return False
            self._chunks.append(Piece(samples, self._lost))
            self._lost = 0
            self._held += frames
            self._cond.notify_all()
            return True

    def _note_loss(self, frames: int) -> None:
        """Add a loss to the one pending; a known size beats an unknown one (a lower bound)."""
        if self._lost == 0:
            self.overruns += 1
        if frames == UNKNOWN_LOSS:
            self._lost = self._lost or UNKNOWN_LOSS
        elif self._lost == UNKNOWN_LOSS:
            self._lost = frames
        else:
            self._lost += frames

    def close(self, error: BaseException | None = None) -> None:
        """The device has stopped: `pop` returns ``None`` once the ring is empty.

        With ``error`` (the device failed), `pop` raises `SourceError` instead.
        """
        with self._cond:
            self._closed = True
            self._error = self._error or error
            self._cond.notify_all()

    def pop(self, timeout: float | None = None) -> Piece | None:
        """The oldest chunk, waiting up to ``timeout`` s; None if closed and empty, or timed out."""
        with self._cond:
            if not self._chunks and not self._closed:
                self._cond.wait(timeout)
            if not self._chunks:
                if self._closed and self._error is not None:
                    raise SourceError(f"acquisition failed: {self._error}") from self._error
                if self._closed and self._lost:
                    lost, self._lost = self._lost, 0
                    return Piece(np.empty((0, 0)), lost)
                return None
            piece = self._chunks.popleft()
            self._held -= int(piece.samples.shape[0])
            return piece

    @property
    def closed(self) -> bool:
        """True once the device side has stopped."""
        with self._cond:
            return self._closed and not self._chunks


class LiveSource:
    """Revolutions from a device that fills a `SampleRing`, with its losses reported.

    Parameters
    ----------
    name : str
        Names the device in messages.
    start : callable
        Starts the device and returns the ring it fills and a function that
        stops it; called when the first block is wanted.
    samples_per_rev : int
        Columns of every block.
    channels : sequence of VibrationChannel
        The vibration channels, their ids and columns of the ring's frames
        (`gearwatch.agent.channels`), all cut at the same boundaries.
    tacho_channel : int or None
        The pulse's column.
    new_cutter : callable
        A fresh `StreamCutter` (one per channel at the start, and again after
        every loss).
    revolution_frames : float
        Frames per revolution at the nominal speed: how a loss's size becomes
        a count of revolutions.
    fs : float or None
        Sampling rate: with a tacho, ``revolution_frames`` follows the last
        measured speed.
    speed_rpm : float or None
        Stamped on revolutions the cutter does not measure and no estimator covers.
    speed : SpeedEstimator or None
        Estimates the speed from the vibration (no tacho).
    max_revolutions : int or None
        Stop after this many (``None``: until the device stops).
    load_channel : int or None
        The operating load's column (a torque or current transducer's analog
        output): cut by a cutter of its own from ``new_cutter``, fed the same
        tacho, so at the same boundaries as the vibration, and restarted with
        it after a loss; each revolution's mean is sent as its ``load``.
    """

    def __init__(
        self,
        name: str,
        start: Callable[[], tuple[SampleRing, Callable[[], None]]],
        *,
        samples_per_rev: int,
        channels: Sequence[VibrationChannel],
        tacho_channel: int | None,
        new_cutter: Callable[[], StreamCutter],
        revolution_frames: float,
        fs: float | None = None,
        speed_rpm: float | None = None,
        speed: SpeedEstimator | None = None,
        max_revolutions: int | None = None,
        load_channel: int | None = None,
    ) -> None:
        self.name = name
        self._load = load_channel
        self._start = start
        self._spr = samples_per_rev
        self._channels = tuple(channels)
        self._channel = self._channels[0].column
        self._tacho = tacho_channel
        self._new_cutter = new_cutter
        self._revolution_frames = revolution_frames
        self._fs = fs
        self._speed = speed_rpm
        self._estimator = speed
        self._max = max_revolutions
        self._pacer = Pacer(None)
        self._lost_pending = 0
        self.revolutions = 0
        self.lost_revolutions = 0
        self.ring: SampleRing | None = None

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        return self._spr

    def problems(self) -> list[str]:
        """The losses, for the agent's closing summary."""
        ring = self.ring
        if ring is None or not ring.overruns:
            return []
        return [
            f"{self.name}: {ring.overruns} acquisition overruns: {ring.overrun_frames} frames "
            f"discarded by the agent's ring, {ring.device_lost_frames} reported lost by the "
            f"device; about {self.lost_revolutions} revolutions reported to the server as gaps"
        ]

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Read the ring until the device stops (or ``max_revolutions``), yielding revolutions."""
        try:
            ring, stop = self._start()
        except Exception as exc:
            raise SourceError(f"{self.name}: cannot start: {exc}") from exc
        self.ring = ring
        cutter = self._fresh_cutter()
        try:
            while not self._done():
                piece = ring.pop(timeout=1.0)
                if piece is None:
                    if ring.closed:
                        break
                    continue
                if piece.lost:
                    cutter = self._on_loss(piece.lost, cutter)
                if piece.samples.size:
                    yield from self._emit(self._cut(cutter, piece.samples))
            yield from self._emit(cutter.finish())
            if self._lost_pending:  # a loss with no revolution after it is reported too
                empty = np.empty((0, self._spr))
                yield RevolutionBlock(
                    empty,
                    np.empty(0),
                    lost_before=self._lost_pending,
                    channel=self._channels[0].name,
                    more_channels=tuple((c.name, empty) for c in self._channels[1:]),
                )
                self._lost_pending = 0
        finally:
            stop()
        log.info("%s: stopped after %d revolutions", self.name, self.revolutions)

    def _done(self) -> bool:
        return self._max is not None and self.revolutions >= self._max

    def _fresh_cutter(self) -> LoadedCutter:
        load = None if self._load is None else self._new_cutter()
        return LoadedCutter(ChannelCutter(self._channels, self._new_cutter), self._load, load)

    def _cut(self, cutter: LoadedCutter, frames: NDArray[np.float64]) -> LoadedCut:
        if self._estimator is not None:
            self._estimator.push(frames[:, self._channel])
        tacho = None if self._tacho is None else frames[:, self._tacho]
        return cutter.push(frames, tacho)

    def _on_loss(self, lost: int, cutter: LoadedCutter) -> LoadedCutter:
        """Count the revolutions a hole held, and restart the cutting after it."""
        if lost == UNKNOWN_LOSS:
            revolutions = 1
        else:
            revolutions = max(1, math.ceil(lost / self._revolution_frames))
        self._lost_pending += revolutions
        self.lost_revolutions += revolutions
        size = "an unknown number of" if lost == UNKNOWN_LOSS else str(lost)
        log.warning(
            "%s: acquisition overrun: %s frames lost (about %d revolutions); reported as a gap",
            self.name,
            size,
            revolutions,
        )
        if self._estimator is not None:
            self._estimator.reset()
        return self._fresh_cutter()

    def _emit(self, both: LoadedCut) -> Iterator[RevolutionBlock]:
        cut, loads = both
        if self._max is not None:
            keep = slice(0, self._max - self.revolutions)
            cut = cut.select(keep)
            loads = None if loads is None else loads[keep]
        speeds = cut.cut.speeds_rpm
        for first in range(0, len(cut), MAX_BLOCK):
            piece = cut.select(slice(first, first + MAX_BLOCK))
            part = piece.cut.rows
            if speeds is not None:
                speed: float | NDArray[np.float64] | None = speeds[first : first + MAX_BLOCK]
                if self._fs is not None and speeds.size:
                    self._revolution_frames = self._fs * 60.0 / float(speeds[-1])
            elif self._estimator is not None and self._estimator.latest is not None:
                speed = self._estimator.latest
            else:
                speed = self._speed
            self.revolutions += part.shape[0]
            lost, self._lost_pending = self._lost_pending, 0
            yield RevolutionBlock(
                part,
                self._pacer.stamp(part.shape[0]),
                speed,
                None if loads is None else loads[first : first + MAX_BLOCK],
                lost_before=lost,
                channel=self._channels[0].name,
                more_channels=piece.more,
            )

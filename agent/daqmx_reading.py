"""Reading a DAQmx task: the thin reader interface, and the loop that fills the ring.

`DaqReader` is what the source needs of a task (start, read what is there,
restart after an overrun, close); `gearwatch.agent.daqmx_driver` implements
it with ``nidaqmx``, the tests with a scripted reader of their own. `acquire`
moves what is read into a `~gearwatch.agent.acquisition.SampleRing`, turns
the counter's counts into a revolution pulse, and turns every `OverrunError`
into a loss of known or estimated size (reported to the server as a gap).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.acquisition import SampleRing
from gearwatch.agent.daqmx_plan import TaskPlan

__all__ = ["DaqReader", "OverrunError", "acquire", "revolution_pulse"]

log = logging.getLogger(__name__)


class OverrunError(Exception):
    """DAQmx's buffer overflowed (error -200279 and the like): samples are gone.

    ``lost`` is how many, when the driver can tell; None to have `acquire`
    estimate it from the time the acquisition was down.
    """

    def __init__(self, message: str, lost: int | None = None) -> None:
        super().__init__(message)
        self.lost = lost


class DaqReader(Protocol):
    """The thin interface a DAQmx task is read through (`gearwatch.agent.daqmx_driver`)."""

    def start(self) -> None:
        """Start the task(s): the counter first, then the analog input that clocks it."""
        ...

    def read(self) -> NDArray[np.float64]:
        """The samples available, shape ``(frames, columns)``, waiting for at least one.

        Columns: the analog channels, then the counter's count if there is a
        tacho. Raises `OverrunError` when the buffer has overflowed.
        """
        ...

    def restart(self) -> None:
        """After an `OverrunError`: stop and start again (on the index pulse, if wired)."""
        ...

    def close(self) -> None:
        """Stop and release the task(s)."""
        ...


def revolution_pulse(
    counts: NDArray[np.float64], previous: float, per_rev: int
) -> NDArray[np.float64]:
    """A pulse channel from a counter's cumulative counts: 1 where a revolution begins, else 0.

    A revolution begins where ``floor(count / per_rev)`` steps up; ``previous``
    is the count before the first sample.

    Examples
    --------
    >>> revolution_pulse(np.array([0, 0, 1, 1, 2, 3, 4.0]), 0.0, 2).tolist()
    [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0]
    """
    turns = np.floor(np.concatenate([[previous], counts]) / per_rev)
    return (np.diff(turns) > 0).astype(np.float64)


def acquire(
    reader: DaqReader,
    ring: SampleRing,
    stop: threading.Event,
    *,
    plan: TaskPlan,
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Read ``reader`` into ``ring`` until ``stop`` (or a failure), reporting every overrun.

    The counter's column becomes a revolution pulse (`revolution_pulse`). An
    `OverrunError` of unknown size is estimated as the sampling rate seen so far
    (the nominal one before two reads) times the seconds from the last good
    read to the first one after the restart, less what that read returned.
    A failure other than an overrun closes the ring with the error (the
    source then fails with it).
    """
    loss = _Loss(plan.nominal_rate)
    previous_count = 0.0
    try:
        reader.start()
        while not stop.is_set():
            try:
                chunk = reader.read()
            except OverrunError as overrun:
                log.warning("nidaqmx: overrun: %s; restarting the task", overrun)
                loss.overrun(overrun.lost, clock())
                reader.restart()
                continue
            now = clock()
            if not chunk.shape[0]:
                continue
            if plan.tacho is not None:
                counts = chunk[:, -1]
                chunk = chunk.copy()
                chunk[:, -1] = revolution_pulse(counts, previous_count, plan.tacho.pulses_per_rev)
                previous_count = float(counts[-1])
            ring.push(chunk, lost=loss.settle(chunk.shape[0], now))
    except Exception as exc:
        log.error("nidaqmx: acquisition failed: %s", exc)
        ring.close(exc)
        return
    finally:
        reader.close()
    ring.close()


class _Loss:
    """What the overruns since the last good read cost, known or estimated from time."""

    def __init__(self, nominal_rate: float) -> None:
        self._nominal = nominal_rate
        self._known = 0
        self._down_since: float | None = None
        self._rate = nominal_rate
        self._frames = 0
        self._first: float | None = None
        self._last: float | None = None

    def overrun(self, lost: int | None, now: float) -> None:
        """An overrun: of ``lost`` frames, or of unknown size (timed from the last read)."""
        if lost is not None:
            self._known += max(1, lost)
        elif self._down_since is None:
            self._down_since = self._last if self._last is not None else now
            self._rate = self._seen_rate()

    def settle(self, frames: int, now: float) -> int:
        """A good read of ``frames`` at ``now``: the frames lost before it (0 if none)."""
        lost = self._known
        if self._down_since is not None:
            lost += max(1, round((now - self._down_since) * self._rate) - frames)
        self._known, self._down_since = 0, None
        if self._first is None:
            self._first = now  # the rate counts the frames that arrived after this read
        else:
            self._frames += frames
        self._last = now
        return lost

    def _seen_rate(self) -> float:
        first, last = self._first, self._last
        if first is None or last is None or last <= first or self._frames < 1:
            return self._nominal
        return self._frames / (last - first)

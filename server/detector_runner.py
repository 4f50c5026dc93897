"""Detector work on a bounded pool of threads, each call with a deadline.

Streams hand their batch's CPU-bound work (the pipeline and the record to
commit) to `DetectorRunner`, whose workers are as many as the cores: that many
batches compute at once, whatever the number of open streams, so a thousand
stream threads do not trade the GIL. A call that overruns its deadline raises
`DeadlineExceededError` to its caller, and its worker is written off: a new worker
takes its place at once, so a detector that hangs costs its asset one
deadline and no other asset its slot. Python cannot stop a thread, so the
hung one runs on with what it was given; the caller must not let it touch
anything shared again (`gearwatch.server.ingest` gives it the asset's
pipeline, then replaces that pipeline from the store).

*Order.* Calls are taken earliest virtual deadline first: a call's place is
the time it was queued plus its ``cost`` (its samples times
`SECONDS_PER_SAMPLE`). A normal asset's small batch is taken before the
pieces of long revolutions queued a little earlier, so it waits at most for
the calls running, while a large piece waits at most its own cost beyond
calls queued after it: nothing is starved.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import TypeVar

__all__ = [
    "DEFAULT_DEADLINE_SECONDS",
    "SECONDS_PER_SAMPLE",
    "DeadlineExceededError",
    "DeadlineNotStartedError",
    "DetectorRunner",
]

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_DEADLINE_SECONDS = 5.0
"""A batch's detector work may take this long: ~100 times a 64-revolution batch's cost.

The server's default ``detector_work.deadline_seconds`` (`gearwatch.server.config`).
"""


SECONDS_PER_SAMPLE = 1e-6
"""The order key's cost of one sample: about five times the default pipeline's measured cost."""


@dataclass
class _Job:
    call: Callable[[], object]
    future: Future[object] = field(default_factory=Future)
    started: float | None = None
    """`time.monotonic` when a worker took it up."""
    worker: _Worker | None = None
    """The worker that took it up."""


@dataclass
class _Worker:
    retired: bool = False
    """Written off: a replacement runs in its place, so it exits after its current call."""


class DeadlineExceededError(Exception):
    """The call did not finish within its deadline; its worker was replaced."""


class DeadlineNotStartedError(DeadlineExceededError):
    """The call waited its whole deadline for a worker and was withdrawn: nothing of it ran."""


class DetectorRunner:
    """A fixed number of live worker threads running calls with a deadline.

    Parameters
    ----------
    workers : int or None
        Live workers (default: the number of cores, at least 2).

    Examples
    --------
    >>> runner = DetectorRunner(2)
    >>> runner.run(lambda: 6 * 7, deadline=1.0)
    42
    >>> runner.close()
    """

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or max(2, os.cpu_count() or 1)
        self._queue: list[tuple[float, int, _Job | None]] = []
        self._order = itertools.count()
        self._ready = threading.Condition()
        self._lock = threading.Lock()
        self.written_off = 0
        """Workers replaced because their call overran (they may still be running it)."""
        self._closed = False
        for _ in range(self.workers):
            self._start_worker()

    def _start_worker(self) -> None:
        threading.Thread(target=self._work, name="gearwatch-detectors", daemon=True).start()

    def _work(self) -> None:
        me = _Worker()
        while not me.retired:
            job = self._take()
            if job is None:
                return
            if not job.future.set_running_or_notify_cancel():
                continue  # its caller gave up before it started
            job.worker, job.started = me, time.monotonic()
            try:
                job.future.set_result(job.call())
            except BaseException as exc:
                job.future.set_exception(exc)

    def _put(self, job: _Job | None, cost: float) -> None:
        with self._ready:
            key = time.monotonic() + cost
            heapq.heappush(self._queue, (key, next(self._order), job))
            self._ready.notify()

    def _take(self) -> _Job | None:
        with self._ready:
            while not self._queue:
                self._ready.wait()
            return heapq.heappop(self._queue)[2]

    def run(self, call: Callable[[], T], *, deadline: float, samples: int = 0) -> T:
        """``call()`` on a worker; its result or exception, or `DeadlineExceededError`.

        ``samples`` is the call's size, for its place in the queue (see *Order*).

        The deadline counts from when a worker takes the call up: a call
        that waited for a worker gets its whole deadline to run. One that
        waits a whole deadline without a worker is withdrawn
        (`DeadlineNotStartedError`: nothing of it ran).
        """
        job = _Job(call)
        self._put(job, samples * SECONDS_PER_SAMPLE)
        timeout = deadline
        while True:
            try:
                return job.future.result(timeout=timeout)  # type: ignore[return-value]
            except FutureTimeout:
                pass
            if job.started is None and job.future.cancel():  # never started: nothing ran
                raise DeadlineNotStartedError(f"no worker within {deadline:g} s") from None
            started = job.started if job.started is not None else time.monotonic()
            timeout = started + deadline - time.monotonic()
            if timeout <= 0:
                break
        self._write_off(job)
        raise DeadlineExceededError(f"still running after {deadline:g} s")

    def _write_off(self, job: _Job) -> None:
        """Replace the worker stuck in ``job`` (it exits if it ever returns)."""
        with self._lock:
            if self._closed or job.worker is None or job.worker.retired:
                return
            job.worker.retired = True
            self.written_off += 1
        self._start_worker()
        log.warning("detector work overran its deadline: its worker was replaced")

    def close(self) -> None:
        """Let every worker finish its current call and exit; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for _ in range(self.workers):
            self._put(None, float("inf"))

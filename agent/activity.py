"""What a running agent tells its log: a periodic summary, and rejections without a flood.

An agent is usually read through its log on a remote box (``journalctl -u
gearwatch-agent``), so a healthy one must say that it is healthy and a sick
one must say why, without one line per revolution. Beside the lines the
streaming client writes as things happen (connect, reconnect with its
downtime and resend count, each gap with its range and reason), two kinds
are paced by one interval, ``summary_interval_seconds`` (60 s unless
configured):

- `RejectionLog`: frames the server rejects. The first rejection of a
  reason is logged at once with the server's message; after that a reason
  gets at most one line per interval, carrying how many were rejected since
  its previous line and their sequence range. At the end of a run what is
  still pending is logged, so every rejection is counted in some line.
- `ActivityReporter`: one summary line per interval: revolutions sent,
  acknowledged and buffered (unacknowledged), rejections by reason,
  revolutions lost in acquisition, reconnects (streams re-established after
  an outage), failed connection attempts (when any), and what was sent since
  the previous line.

A server rejecting every frame of a 1,000 revolution/s agent therefore
writes one line per reason per minute, not a thousand a second.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

__all__ = [
    "DEFAULT_SUMMARY_INTERVAL",
    "ActivityCounts",
    "ActivityReporter",
    "RejectionLog",
    "summary_line",
]

log = logging.getLogger("gearwatch.agent.activity")

DEFAULT_SUMMARY_INTERVAL = 60.0
"""Seconds between two summary lines, and between two rejection lines of one reason."""


def _check_interval(interval: float) -> float:
    if isinstance(interval, bool) or not (math.isfinite(interval) and interval > 0):
        raise ValueError(f"the interval must be a positive number of seconds, got {interval!r}")
    return float(interval)


@dataclass
class _Pending:
    """Rejections of one reason since its last line."""

    count: int = 0
    first: int = 0
    last: int = 0
    message: str = ""
    line_at: float | None = None  # when the reason's last line was written


class RejectionLog:
    """Per-frame rejections, at most one line per reason per interval, each with its count.

    Parameters
    ----------
    asset : str
        Named in every line.
    interval : float
        Seconds a reason waits after a line before its next one.
    clock : callable
        Monotonic seconds (injectable for tests).

    Examples
    --------
    >>> now = [0.0]
    >>> rejections = RejectionLog("gb1", 10.0, clock=lambda: now[0])
    >>> for sequence in range(100):
    ...     rejections.note("wrong_length", sequence, "has 8 samples, expected 16")
    >>> rejections.lines  # the first at once, the other 99 held back
    1
    >>> now[0] = 10.0
    >>> rejections.flush()
    >>> rejections.lines
    2
    """

    def __init__(
        self, asset: str, interval: float, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.asset = asset
        self.interval = _check_interval(interval)
        self._clock = clock
        self._lock = threading.Lock()
        self._reasons: dict[str, _Pending] = {}
        self.lines = 0
        """Lines written so far."""

    def note(self, reason: str, sequence: int, message: str) -> None:
        """One frame rejected: logged now if its reason had no line for an interval."""
        with self._lock:
            pending = self._reasons.setdefault(reason, _Pending())
            if pending.count == 0:
                pending.first = sequence
            pending.count += 1
            pending.last = sequence
            pending.message = message
            now = self._clock()
            if pending.line_at is None or now - pending.line_at >= self.interval:
                self._write(reason, pending, now)

    def flush(self, *, final: bool = False) -> None:
        """Write each reason whose interval is over (all that are pending when ``final``)."""
        with self._lock:
            now = self._clock()
            for reason, pending in sorted(self._reasons.items()):
                due = pending.line_at is None or now - pending.line_at >= self.interval
                if pending.count and (final or due):
                    self._write(reason, pending, now)

    def next_due(self) -> float | None:
        """Seconds until a pending reason may be written (None if nothing is pending)."""
        with self._lock:
            now = self._clock()
            waits = [
                0.0 if p.line_at is None else max(0.0, p.line_at + self.interval - now)
                for p in self._reasons.values()
                if p.count
            ]
            return min(waits) if waits else None

    def _write(self, reason: str, pending: _Pending, now: float) -> None:
        if pending.count == 1:
            what = f"frame {pending.first} rejected ({reason})"
        else:
            what = (
                f"{pending.count} frames rejected ({reason}), sequences "
                f"{pending.first}..{pending.last}"
            )
        since = "" if pending.line_at is None else f" in the last {now - pending.line_at:.1f} s"
        log.warning("asset %s: %s%s: %s", self.asset, what, since, pending.message)
        self.lines += 1
        pending.count = 0
        pending.line_at = now


@dataclass(frozen=True)
class ActivityCounts:
    """What a summary line reports (from the streaming client's counts)."""

    sent: int
    resent: int
    acknowledged: int
    buffered: int
    rejected: Mapping[str, int]
    overruns: int
    dropped: int
    reconnects: int
    failed_attempts: int = 0
    """Connection attempts that got no working stream (the outages' retries)."""


def summary_line(asset: str, counts: ActivityCounts, *, sent_before: int, seconds: float) -> str:
    """The one-line summary: totals so far, and what was sent in the last ``seconds``.

    Examples
    --------
    >>> counts = ActivityCounts(1200, 16, 1180, 20, {"wrong_length": 3}, 0, 0, 1)
    >>> summary_line("gb1", counts, sent_before=600, seconds=60.0)  # doctest: +NORMALIZE_WHITESPACE
    'asset gb1: 1200 revolutions sent (600 in the last 60.0 s), 1180 acknowledged,
     20 buffered, 3 rejected (wrong_length: 3), 0 lost in acquisition, 1 reconnects, 16 resent'
    """
    rejected = sum(counts.rejected.values())
    reasons = ", ".join(f"{r}: {n}" for r, n in sorted(counts.rejected.items()))
    dropped = f", {counts.dropped} dropped by the full buffer" if counts.dropped else ""
    if counts.failed_attempts:
        dropped += f", {counts.failed_attempts} failed connection attempts"
    return (
        f"asset {asset}: {counts.sent} revolutions sent ({counts.sent - sent_before} in the "
        f"last {seconds:.1f} s), {counts.acknowledged} acknowledged, {counts.buffered} "
        f"buffered, {rejected} rejected{f' ({reasons})' if reasons else ''}, "
        f"{counts.overruns} lost in acquisition, {counts.reconnects} reconnects, "
        f"{counts.resent} resent{dropped}"
    )


class ActivityReporter:
    """A thread that writes the summary line every interval and paces the rejection lines.

    Parameters
    ----------
    asset : str
        Named in every line.
    counts : callable
        The counts now (called from the reporter's thread; must be thread-safe).
    rejections : RejectionLog
        Flushed when a reason's interval is over, and at `stop`.
    interval : float
        Seconds between two summary lines.
    """

    def __init__(
        self,
        asset: str,
        counts: Callable[[], ActivityCounts],
        rejections: RejectionLog,
        interval: float,
    ) -> None:
        self.asset = asset
        self._counts = counts
        self._rejections = rejections
        self.interval = _check_interval(interval)
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start writing (a daemon thread: it never keeps the agent alive)."""
        self._thread = threading.Thread(
            target=self._run, name=f"activity-{self.asset}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop, and write the rejections still pending so each one is in some line."""
        self._stopped.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._rejections.flush(final=True)

    def _run(self) -> None:
        sent_before, since = self._counts().sent, time.monotonic()
        next_summary = since + self.interval
        while True:
            now = time.monotonic()
            due = self._rejections.next_due()
            wait = next_summary - now if due is None else min(due, next_summary - now)
            if self._stopped.wait(max(0.0, wait)):
                return
            self._rejections.flush()
            now = time.monotonic()
            if now >= next_summary:
                counts = self._counts()
                log.info(
                    summary_line(self.asset, counts, sent_before=sent_before, seconds=now - since)
                )
                sent_before, since = counts.sent, now
                next_summary = now + self.interval

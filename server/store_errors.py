"""Failed commits, counted by reason and logged once per episode.

A full disk fails every commit until space is freed: one log line per
commit would bury the log, and none would hide it. `StoreErrorLog` logs the
first failure of an episode (with what to do) and the first success after
it, and counts every failure under its reason
(``gearwatch_store_errors_total{reason}``: ``disk_full``, or ``other``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from gearwatch.server.store_file import StoreError, StoreFullError
from gearwatch.server.store_postgres_fence import OwnershipLostError

__all__ = ["REASONS", "StoreErrorLog"]

log = logging.getLogger("gearwatch.server.ingest")

REASONS = ("disk_full", "ownership_lost", "other")
"""The ``reason`` label values of ``gearwatch_store_errors_total`` (all created at 0)."""


class StoreErrorLog:
    """Counts failed commits through ``count(reason)`` and logs one line per episode.

    Parameters
    ----------
    count : callable or None
        Called with the reason of every failed commit (the metric's ``inc``).
    """

    def __init__(self, count: Callable[[str], None] | None = None) -> None:
        self._count = count
        self._lock = threading.Lock()
        self._failing: str | None = None
        self.failures = 0
        """Failed commits since the episode began."""

    def failed(self, asset: str, exc: BaseException) -> str:
        """Note a failed commit of ``asset``; the reason it is counted under."""
        if isinstance(exc, OwnershipLostError):
            if self._count is not None:
                self._count(exc.reason)
            log.warning(
                "asset %s: commit refused, ownership lost (another server or an operator took "
                "the asset over): its stream ends and the asset is dropped here: %s",
                asset,
                exc,
            )
            return exc.reason
        reason = exc.reason if isinstance(exc, StoreFullError) else "other"
        with self._lock:
            first = self._failing is None
            self._failing = reason
            self.failures += 1
        if self._count is not None:
            self._count(reason)
        if first and isinstance(exc, StoreFullError):
            log.error(
                "state store full, commits fail until space is freed (agents retry; "
                "nothing uncommitted is acknowledged): asset %s: %s",
                asset,
                exc,
            )
        elif first or not isinstance(exc, StoreError):
            log.error("asset %s: batch not committed", asset, exc_info=exc)
        return reason

    def succeeded(self) -> None:
        """Note a commit that went through: an episode of failures, if any, has ended."""
        if self._failing is None:
            return
        with self._lock:
            reason, failures = self._failing, self.failures
            self._failing, self.failures = None, 0
        if reason is not None:
            log.warning("state store writable again after %d failed commits (%s)", failures, reason)

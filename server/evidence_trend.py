"""The score trends of the evidence store, and the fleet budget they are sized to.

A detector's flagged records (`gearwatch.server.evidence`) show its scores
only above S_d; the analyst also wants the way there. So, per asset and
detector, the store keeps a `Trend`: at most `TREND_POINTS` = 512 samples of
(revolution, score, S_d, C_dd, learning, up to `MAX_TREND_EXTRAS` = 8
extras), one every `TREND_EVERY` = 16 revolutions (the gear detectors' hop),
learning included. When it is full every other sample is dropped and the
spacing doubles, so it always spans everything since the server started. A
sample is 8 bytes of revolution and 4 of float32 per value (≤ 56 bytes,
≤ 28 KiB for 512).

A fleet of 5,000 assets cannot hold the trends' 112 KiB of a four-detector
asset each, and memory must be what the server's host has, not assets × the
per-asset caps, so the trends are sized together (`FleetTrends`):

* nothing is allocated ahead of need: a trend's arrays start at
  `FIRST_TREND_POINTS` = 4 samples and double as they fill (a restored asset
  that has applied one block holds about 0.5 kB of evidence per detector);
  the names of a detector's extras are kept once for the fleet, not per
  asset;
* the trends of every asset together are sized to `FLEET_TREND_BYTES` =
  64 MiB: a trend that fills grows only up to its share of that budget (the
  budget over the number of trends, at least `MIN_TREND_POINTS` = 32
  samples, at most `TREND_POINTS`), and otherwise halves. A share is taken
  when a trend fills, so the trends that grew while the fleet was smaller
  come down to their new share at their next halving. 64 MiB is the full
  512 samples for every detector of 585 four-detector assets (8 extras each:
  56 bytes a sample), 299 samples for 1,000, 59 for 5,000.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.evidence_json import json_array, record_identity

__all__ = [
    "FIRST_TREND_POINTS",
    "FLEET_TREND_BYTES",
    "MAX_TREND_EXTRAS",
    "MIN_TREND_POINTS",
    "TREND_EVERY",
    "TREND_POINTS",
    "FleetTrends",
    "Trend",
]

TREND_EVERY = 16
"""Life revolutions between trend samples at first (the gear detectors' default hop)."""

TREND_POINTS = 512
"""Trend samples kept per asset and detector; when full, every other one goes."""

MAX_TREND_EXTRAS = 8
"""Extra values (a detector's named per-revolution values) a trend follows, the first ones."""

FIRST_TREND_POINTS = 4
"""Samples a trend's arrays hold when it starts; they double as the trend fills."""

MIN_TREND_POINTS = 32
"""Samples a trend may always grow to, whatever the fleet (its share is never below this)."""

FLEET_TREND_BYTES = 64 * 1024 * 1024
"""Bytes of every asset's trends together that the trends are sized to (their shares)."""


class Trend:
    """Samples of one detector's rows, every ``every`` life revolutions, halving when full.

    The arrays grow as samples come (from `FIRST_TREND_POINTS`, doubling)
    up to the ``limit`` each `add` is given, the trend's share of the
    fleet's budget: a restored asset costs next to nothing until it has run
    a while.
    """

    __slots__ = ("every", "extras", "next", "plugin", "revolutions", "size", "values")

    def __init__(self, plugin: str | None, extras: tuple[str, ...], every: int):
        self.plugin = plugin
        self.extras = extras
        self.every = every
        self.revolutions = np.zeros(0, dtype=np.int64)
        # score, threshold, cdd, learning, extras...; float32 halves the memory
        self.values = np.zeros((0, 4 + len(extras)), dtype=np.float32)
        self.size = 0
        self.next = 0

    @property
    def point_bytes(self) -> int:
        """Bytes one sample takes: its revolution and its float32 values."""
        return 8 + 4 * int(self.values.shape[1])

    @property
    def nbytes(self) -> int:
        """Bytes the trend's arrays hold (allocated, not only used)."""
        return int(self.revolutions.nbytes + self.values.nbytes)

    def add(self, lives: NDArray[np.int64], results: DetectorResults, limit: int) -> int:
        """Sample the rows at or after the next due revolution (``lives`` increase).

        ``limit`` is the most samples the trend may hold now (at least 2).
        Returns how many bytes its arrays grew by (negative: shrank).
        """
        if int(lives[-1]) < self.next:
            return 0
        before = self.nbytes
        i = int(np.searchsorted(lives, self.next))
        learning = 1.0 if results.phase is Phase.LEARNING else 0.0
        while i < lives.shape[0]:
            if self.size == self.revolutions.shape[0]:
                self._make_room(limit)
            row = [results.score[i], results.threshold, results.cdd[i], learning]
            row += [_extra(results, name, i) for name in self.extras]
            self.revolutions[self.size] = lives[i]
            self.values[self.size] = row
            self.size += 1
            self.next = int(lives[i]) + self.every
            i = int(np.searchsorted(lives, self.next))
        return self.nbytes - before

    def _make_room(self, limit: int) -> None:
        """Room for one more sample: grow towards ``limit``, else halve (to fit it)."""
        capacity = self.revolutions.shape[0]
        if capacity < limit:
            self._resize(min(max(2 * capacity, FIRST_TREND_POINTS), limit))
            return
        while self.size >= limit:
            self._halve()
        if capacity > limit:  # the fleet grew since this trend last did: down to its share
            self._resize(limit)

    def _resize(self, capacity: int) -> None:
        revolutions = np.zeros(capacity, dtype=np.int64)
        values = np.zeros((capacity, self.values.shape[1]), dtype=np.float32)
        revolutions[: self.size] = self.revolutions[: self.size]
        values[: self.size] = self.values[: self.size]
        self.revolutions, self.values = revolutions, values

    def _halve(self) -> None:
        """Keep every other sample: the spacing doubles, the span stays."""
        kept = self.revolutions[: self.size : 2].copy()
        values = self.values[: self.size : 2].copy()
        self.size = kept.shape[0]
        self.revolutions[: self.size] = kept
        self.values[: self.size] = values
        self.every *= 2

    def record(self, asset: str, detector: str) -> dict[str, Any]:
        """The trend as a ``"trend"`` record."""
        v = self.values[: self.size].astype(np.float64)
        return {
            "type": "trend",
            **record_identity(asset),
            "detector": detector,
            "plugin": self.plugin,
            "every": self.every,
            "revolution": json_array(self.revolutions[: self.size]),
            "score": json_array(v[:, 0]),
            "threshold": json_array(v[:, 1]),
            "cdd": json_array(v[:, 2].astype(np.int64)),
            "learning": json_array(v[:, 3] > 0),
            "extras": {name: json_array(v[:, 4 + k]) for k, name in enumerate(self.extras)},
        }


def _extra(results: DetectorResults, name: str, row: int) -> float:
    values = results.extras.get(name)
    return float("nan") if values is None else float(values[row])


class FleetTrends:
    """Every asset's trends sized together: each one's share of ``fleet_bytes``, in samples.

    Not thread-safe by itself: `gearwatch.server.evidence.EvidenceStore`
    calls it under its own lock. ``every`` and ``points`` are a new trend's
    first spacing and the most samples a trend holds, ``fleet_bytes`` the
    budget the shares are taken of (all validated by the store).
    """

    def __init__(self, *, every: int, points: int, fleet_bytes: int) -> None:
        self.every, self.points, self.fleet_bytes = every, points, fleet_bytes
        self.bytes = 0
        """Bytes allocated by every asset's trends."""
        self.count = 0
        """Trends kept, of every asset."""
        self._names: dict[tuple[str, ...], tuple[str, ...]] = {}
        """Each trend's extras names, one tuple for the fleet."""

    def trend(
        self, trends: dict[str, Trend], detector: str, results: DetectorResults, plugin: str | None
    ) -> Trend:
        """The detector's trend in ``trends``, made if new, following its first results' extras."""
        trend = trends.get(detector)
        if trend is None:
            names = tuple(results.extras)[:MAX_TREND_EXTRAS]
            names = self._names.setdefault(names, tuple(sys.intern(n) for n in names))
            trend = Trend(plugin, names, self.every)
            trends[detector] = trend
            self.count += 1
        return trend

    def add(self, trend: Trend, lives: NDArray[np.int64], results: DetectorResults) -> None:
        """Sample ``results`` into ``trend`` within its share, counting what its arrays grew by."""
        self.bytes += trend.add(lives, results, self.limit(trend))

    def limit(self, trend: Trend) -> int:
        """The samples ``trend`` may hold: its share of the fleet's trend budget, bounded."""
        share = self.fleet_bytes // (max(self.count, 1) * trend.point_bytes)
        return max(min(share, self.points), min(MIN_TREND_POINTS, self.points))

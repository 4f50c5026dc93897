"""The flagged records the evidence store keeps per asset, and the budgets they are held to.

`gearwatch.server.evidence.EvidenceStore` decides *which* flagged revolutions
become records (the capture rate limit) and builds them; this module holds
what it keeps per asset (`AssetEvidence`: the ring, its counts, the trends)
and keeps the ring and the fleet within their bytes (`RecordBudget`):

* per asset (per channel key), at most `MAX_RECORDS` = 32 records and
  `MAX_BYTES` = 4 MiB of their encoded JSON together; a new record first
  evicts the oldest until both hold, so the bound holds before it is stored;
* one record at most `MAX_RECORD_BYTES` = 512 KiB (the store drops a larger
  evidence payload from it; one still over is dropped and counted);
* every asset's records together at most `FLEET_BYTES` = 256 MiB: over it,
  the oldest record of the asset holding the most bytes is evicted, so one
  alarming asset cannot push out the evidence of the others;
* an asset's ``Evidence`` response holds the newest records of all its
  channels together within one `MAX_BYTES` (`RecordBudget.within_budget`).

An asset has no ring of its own until its first record (`EMPTY_RING` is
shared): a fleet of quiet assets costs no deques.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

from gearwatch.server.evidence_trend import Trend

__all__ = [
    "EMPTY_RING",
    "FLEET_BYTES",
    "MAX_BYTES",
    "MAX_RECORDS",
    "MAX_RECORD_BYTES",
    "AssetEvidence",
    "Counts",
    "RecordBudget",
]

MAX_RECORDS = 32
"""Flagged records kept per asset (the most recent)."""

MAX_BYTES = 4 * 1024 * 1024
"""Encoded bytes of an asset's flagged records together."""

MAX_RECORD_BYTES = 512 * 1024
"""Encoded bytes of one record; a larger evidence payload is left out of it."""

FLEET_BYTES = 256 * 1024 * 1024
"""Encoded bytes of the flagged records of every asset together."""


@dataclass(slots=True)
class Counts:
    """What became of an asset's flagged revolutions (the ``Evidence`` summary's counts)."""

    flagged: int = 0
    captured: int = 0
    rate_limited: int = 0
    reduced: int = 0
    failed: int = 0
    evicted: int = 0
    dropped: int = 0


EMPTY_RING: deque[bytes] = deque(maxlen=0)
"""The ring of an asset that has had no record yet (shared, replaced at its first record)."""


@dataclass(slots=True)
class AssetEvidence:
    """What the store keeps of one asset (channel key): its ring, counts, rate limit, trends."""

    ring: deque[bytes] = field(default_factory=lambda: EMPTY_RING)
    size: int = 0
    """Encoded bytes in ``ring``."""
    counts: Counts = field(default_factory=Counts)
    next_capture: dict[str, int] = field(default_factory=dict)
    trends: dict[str, Trend] = field(default_factory=dict)


def _sequence_of(record: bytes) -> int:
    """A flag record's sequence number, for ordering the channels' records (-1 if unknown)."""
    sequence = json.loads(record).get("sequence")
    return -1 if sequence is None else int(sequence)


class RecordBudget:
    """Every asset's ring held to its count and bytes, and all of them to ``fleet_bytes``.

    Not thread-safe by itself: `gearwatch.server.evidence.EvidenceStore`
    calls it under its own lock. The limits are validated by the store; an
    asset's ``max_bytes`` is never above the fleet's, nor a record's above
    an asset's.
    """

    def __init__(
        self, *, max_records: int, max_bytes: int, max_record_bytes: int, fleet_bytes: int
    ) -> None:
        self.max_records = max_records
        self.fleet_bytes = fleet_bytes
        self.max_bytes = min(max_bytes, fleet_bytes)
        self.max_record_bytes = min(max_record_bytes, self.max_bytes)
        self.size = 0
        """Encoded bytes of every asset's ring."""

    def keep(
        self,
        kept: AssetEvidence,
        record: bytes,
        outcome: str | None,
        fleet: Collection[AssetEvidence],
    ) -> None:
        """Store ``record`` after evicting the oldest until the count and byte budgets hold.

        ``outcome`` is what went wrong with its evidence (None, ``"failed"``
        or ``"reduced"``), counted here; ``fleet`` is every asset's evidence,
        for the fleet budget's evictions.
        """
        if outcome == "failed":
            kept.counts.failed += 1
        elif outcome == "reduced":
            kept.counts.reduced += 1
        if len(record) > self.max_record_bytes:
            kept.counts.dropped += 1
            return
        while kept.ring and (
            len(kept.ring) >= self.max_records or kept.size + len(record) > self.max_bytes
        ):
            self._evict(kept)
        while self.size + len(record) > self.fleet_bytes:
            self._evict(max(fleet, key=lambda k: k.size))
        if kept.ring is EMPTY_RING:
            kept.ring = deque()
        kept.ring.append(record)
        kept.size += len(record)
        self.size += len(record)
        kept.counts.captured += 1

    def _evict(self, kept: AssetEvidence) -> None:
        """Drop the oldest record of ``kept`` (it has one)."""
        size = len(kept.ring.popleft())
        kept.size -= size
        self.size -= size
        kept.counts.evicted += 1

    def within_budget(self, rings: Sequence[Sequence[bytes]]) -> tuple[list[bytes], list[int]]:
        """The channels' flagged records, oldest first, newest kept within ``max_bytes``.

        Returns the records and how many of each channel's ring they hold.
        """
        if len(rings) == 1:
            return list(rings[0]), [len(rings[0])]
        tagged = [
            (_sequence_of(record), channel, index, record)
            for channel, ring in enumerate(rings)
            for index, record in enumerate(ring)
        ]
        tagged.sort(key=lambda t: (t[0], t[1], t[2]))
        kept: list[tuple[int, bytes]] = []
        size = 0
        for _, channel, _, record in reversed(tagged):
            if size + len(record) > self.max_bytes:
                break
            kept.append((channel, record))
            size += len(record)
        kept.reverse()
        sent = [sum(1 for c, _ in kept if c == channel) for channel in range(len(rings))]
        return [record for _, record in kept], sent

"""Evidence for the revolutions a detector flags: a bounded ring per asset, and score trends.

When a detector's C_dd is 1 for a revolution, the number says *that* the gear
changed; the analyst who gets the alarm wants to see *what* changed: the TSA
with the damaged tooth's impact, the order spectrum with its sidebands, which
indicator moved. `EvidenceStore` keeps that per asset, from the detector's
optional ``evidence()`` method (`gearwatch.plugins.ThresholdedDetector.evidence`)
and the score row, and the Admin service's ``Evidence`` call hands it to
``gearwatch inspect`` (``docs/diagnostics.md`` has the record schema and how to
read the plots).

Everything here is in memory only: a restart starts with an empty ring,
nothing of it goes to the state file, and a commit never waits on it.

This module decides which flagged revolutions become records and builds
them; the rings and their budgets are `gearwatch.server.evidence_records`,
the score trends and theirs `gearwatch.server.evidence_trend`, the JSON
rules both follow `gearwatch.server.evidence_json` (its names, like the
budgets' constants, are importable from here too).

The budget, per asset (per channel for an asset of several vibration
channels: each channel's pipeline is kept under its key
`gearwatch.server.frames.channel_key`, its records name the asset by its own
id and the channel apart, and `EvidenceStore.records_of` holds an asset's
response to one ring's byte budget):

* at most `MAX_RECORDS` = 32 flagged records and `MAX_BYTES` = 4 MiB of their
  encoded JSON together; a new record first evicts the oldest until both
  hold (the ring keeps the most recent), so the bound holds before it is
  stored;
* one record at most `MAX_RECORD_BYTES` = 512 KiB: a larger evidence payload
  is dropped from it (the record keeps its score, S_d and severity) and
  counted as ``reduced``;
* at most one record per detector every `CAPTURE_EVERY` = 256 life
  revolutions (about 15 s at 1,000 rpm): a faulty gear flags every
  revolution, and a record costs ≈ 1–2 ms (one signal transform, the JSON).
  Once per 256 revolutions is ≈ 0.1 ms a second per alarming asset and
  detector, so a thousand of them cost a tenth of a core. The first flagged
  revolution after a quiet spell is always captured; the flagged ones the
  limit skips are counted (``rate_limited``);
* per detector, a score trend (`gearwatch.server.evidence_trend`) of at
  most `TREND_POINTS` = 512 samples, one every `TREND_EVERY` = 16
  revolutions at first, learning included: the flagged records alone would
  show the scores only above S_d. When it is full every other sample goes,
  so it always spans everything since the server started (≤ 28 KiB).

And for the whole server, since a fleet of 5,000 assets cannot hold 4 MiB
(or even the trends' 112 KiB of a four-detector asset) each, and memory
must be what the server's host has, not assets × the per-asset caps:

* nothing is allocated ahead of need: an asset has no ring until its first
  flagged record, and a trend's arrays grow as it fills;
* the flagged records of every asset together hold at most
  `FLEET_BYTES` = 256 MiB: over it, the oldest record of the asset holding
  the most bytes is evicted (counted in its ``evicted``), so one alarming
  asset cannot push out the evidence of the others;
* the trends of every asset together are sized to `FLEET_TREND_BYTES` =
  64 MiB, each trend growing to its share of it
  (`gearwatch.server.evidence_trend.FleetTrends`).

Without a flag, a block costs the store about 10 µs per detector (the trend
sample and the rate-limit check; ≈ 1 µs a revolution in blocks of 10, against
≈ 20 µs a revolution for ``gear_health`` itself).

An ``Evidence`` response is at most about 4.5 MiB for an asset with a
few detectors, within the default 16 MiB message limit
(``grpc.max_message_bytes``); ``gearwatch inspect`` raises its own receive
limit to match.

The offline replay uses the same store (`gearwatch.offline.inspect.EvidenceCollector`),
so it keeps records of the same layout, by the same rules, captured every 16
revolutions rather than 256 (a replay holds far fewer revolutions).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Phase
from gearwatch.server.evidence_json import (
    SIGNIFICANT_DIGITS,
    decode_records,
    encode_record,
    finite_or_none,
    plain,
    record_identity,
)
from gearwatch.server.evidence_records import (
    FLEET_BYTES,
    MAX_BYTES,
    MAX_RECORD_BYTES,
    MAX_RECORDS,
    AssetEvidence,
    RecordBudget,
)
from gearwatch.server.evidence_trend import (
    FIRST_TREND_POINTS,
    FLEET_TREND_BYTES,
    MAX_TREND_EXTRAS,
    MIN_TREND_POINTS,
    TREND_EVERY,
    TREND_POINTS,
    FleetTrends,
)
from gearwatch.server.pipeline import AssetPipeline, DetectorSlot, Scored

__all__ = [
    "CAPTURE_EVERY",
    "FIRST_TREND_POINTS",
    "FLEET_BYTES",
    "FLEET_TREND_BYTES",
    "MAX_BYTES",
    "MAX_RECORDS",
    "MAX_RECORD_BYTES",
    "MAX_TREND_EXTRAS",
    "MIN_TREND_POINTS",
    "SIGNIFICANT_DIGITS",
    "TREND_EVERY",
    "TREND_POINTS",
    "EvidenceStore",
    "Stamped",
    "decode_records",
    "encode_record",
    "plain",
]

log = logging.getLogger(__name__)

CAPTURE_EVERY = 256
"""Life revolutions between two records of one asset's detector."""


class Stamped(Protocol):
    """A revolution's wire identity: `gearwatch.server.frames.ValidFrame` is one."""

    @property
    def sequence(self) -> int:
        """The per-asset sequence number."""
        ...

    @property
    def timestamp(self) -> float:
        """When the revolution ended, Unix seconds."""
        ...


@dataclass(frozen=True)
class _Stamps:
    """Life revolution → sequence number and timestamp, for the block just applied."""

    frames: Sequence[Stamped]
    end: int

    def of(self, life: int) -> tuple[int | None, float | None]:
        i = life - (self.end - len(self.frames))
        if 0 <= i < len(self.frames):
            return int(self.frames[i].sequence), float(self.frames[i].timestamp)
        return None, None


def _lives(s: Scored) -> NDArray[np.int64]:
    if s.index is not None:
        return s.index
    return np.arange(s.first, s.first + len(s.results), dtype=np.int64)


class EvidenceStore:
    """Per asset: the ring of flagged records and each detector's trend (thread-safe).

    Parameters are the budget (module docstring); tests and the offline
    collector set smaller or finer ones. ``fleet_bytes`` bounds the flagged
    records of every asset together, ``fleet_trend_bytes`` is what the
    trends of every asset are sized to.
    """

    def __init__(
        self,
        *,
        capture_every: int = CAPTURE_EVERY,
        max_records: int = MAX_RECORDS,
        max_bytes: int = MAX_BYTES,
        max_record_bytes: int = MAX_RECORD_BYTES,
        trend_every: int = TREND_EVERY,
        trend_points: int = TREND_POINTS,
        fleet_bytes: int = FLEET_BYTES,
        fleet_trend_bytes: int = FLEET_TREND_BYTES,
    ) -> None:
        for name, value in (
            ("capture_every", capture_every),
            ("max_records", max_records),
            ("max_bytes", max_bytes),
            ("max_record_bytes", max_record_bytes),
            ("trend_every", trend_every),
            ("trend_points", trend_points),
            ("fleet_bytes", fleet_bytes),
            ("fleet_trend_bytes", fleet_trend_bytes),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if trend_points < 2:
            raise ValueError(f"trend_points must be at least 2, got {trend_points}")
        self.capture_every = capture_every
        self._records = RecordBudget(
            max_records=max_records,
            max_bytes=max_bytes,
            max_record_bytes=max_record_bytes,
            fleet_bytes=fleet_bytes,
        )
        self._trends = FleetTrends(
            every=trend_every, points=trend_points, fleet_bytes=fleet_trend_bytes
        )
        self._assets: dict[str, AssetEvidence] = {}
        self._lock = threading.Lock()

    @property
    def max_records(self) -> int:
        """Flagged records kept per asset."""
        return self._records.max_records

    @property
    def max_bytes(self) -> int:
        """Encoded bytes of an asset's flagged records together (at most ``fleet_bytes``)."""
        return self._records.max_bytes

    @property
    def max_record_bytes(self) -> int:
        """Encoded bytes of one record (at most ``max_bytes``)."""
        return self._records.max_record_bytes

    @property
    def fleet_bytes(self) -> int:
        """Encoded bytes of every asset's flagged records together."""
        return self._records.fleet_bytes

    @property
    def trend_every(self) -> int:
        """Life revolutions between a new trend's samples."""
        return self._trends.every

    @property
    def trend_points(self) -> int:
        """The most samples a trend holds."""
        return self._trends.points

    @property
    def fleet_trend_bytes(self) -> int:
        """The bytes every asset's trends together are sized to."""
        return self._trends.fleet_bytes

    def memory(self) -> dict[str, int]:
        """What the store holds now, fleet-wide: ``records_bytes``, ``trend_bytes``, ``trends``."""
        with self._lock:
            return {
                "records_bytes": self._records.size,
                "trend_bytes": self._trends.bytes,
                "trends": self._trends.count,
            }

    def observe(
        self,
        asset: str,
        pipeline: AssetPipeline,
        scored: Sequence[Scored],
        frames: Sequence[Stamped] = (),
    ) -> None:
        """Take in what ``pipeline`` just scored; ``frames`` are the block's, in order.

        Call it right after `AssetPipeline.process` and under the same lock
        (a detector's ``evidence()`` reads its state). Never raises for a
        detector's sake: a failing ``evidence()`` is logged and counted.
        """
        try:
            self._observe(asset, pipeline, scored, frames)
        except Exception:  # evidence is a by-product: it must never fail an applied block
            log.exception("asset %s: keeping evidence failed", asset)

    def _observe(
        self,
        asset: str,
        pipeline: AssetPipeline,
        scored: Sequence[Scored],
        frames: Sequence[Stamped],
    ) -> None:
        slots = {slot.name: slot for slot in pipeline.slots}
        due: list[tuple[Scored, int, NDArray[np.int64]]] = []
        with self._lock:  # the cheap part, for every block: trends and the rate limit
            kept = self._assets.get(asset)
            if kept is None:
                kept = self._assets[asset] = AssetEvidence()
            for s in scored:
                if not len(s.results):
                    continue
                lives = _lives(s)
                slot = slots.get(s.detector)
                plugin = None if slot is None else slot.plugin
                trend = self._trends.trend(kept.trends, s.detector, s.results, plugin)
                self._trends.add(trend, lives, s.results)
                row = self._due(kept, s, lives)
                if row is not None:
                    due.append((s, row, lives))
        stamps = _Stamps(frames, pipeline.revolutions)
        for s, row, lives in due:  # evidence() and the JSON outside the store's lock
            record, outcome = self._flag(asset, slots.get(s.detector), s, row, lives, stamps)
            with self._lock:
                self._records.keep(kept, record, outcome, self._assets.values())

    def records(self, asset: str) -> list[bytes]:
        """The ``Evidence`` response of ``asset``: summary, flagged records oldest first, trends."""
        return self.records_of([asset])

    def records_of(self, keys: Sequence[str]) -> list[bytes]:
        """The ``Evidence`` response of an asset's channels (their keys, default one first).

        One summary per channel, then the flagged records of every channel
        oldest first (by sequence number), then every channel's trends. Each
        channel keeps its own ring within the budget, so a 16-channel asset
        could hold 16 times `MAX_BYTES`: the response keeps the newest flagged
        records of all channels together within one ``max_bytes``, so it stays
        about 4.5 MiB plus the trends (≈ 28 KiB per channel and detector),
        within the 16 MiB message limit; each summary's ``records`` says how
        many its ring holds, and ``sent`` how many of them this response has.
        """
        with self._lock:
            kept = [(key, self._assets.get(key) or AssetEvidence()) for key in keys]
            summaries = [self._summary(key, k) for key, k in kept]
            rings = [list(k.ring) for _, k in kept]
            trends = [t.record(key, name) for key, k in kept for name, t in k.trends.items()]
        flags, sent = self._records.within_budget(rings)
        for summary, count in zip(summaries, sent, strict=True):
            summary["sent"] = count
        return [
            *(encode_record(s) for s in summaries),
            *flags,
            *(encode_record(t) for t in trends),
        ]

    # -- the steps ---------------------------------------------------------------------------

    def _due(self, kept: AssetEvidence, s: Scored, lives: NDArray[np.int64]) -> int | None:
        """The row to capture: the block's last flagged one, if the rate limit allows one."""
        cdd = s.results.cdd
        if s.results.phase is not Phase.MONITORING or not cdd.any():
            return None
        flagged = np.flatnonzero(cdd == 1)
        kept.counts.flagged += int(flagged.size)
        due = flagged[lives[flagged] >= kept.next_capture.get(s.detector, 0)]
        if not due.size:
            kept.counts.rate_limited += int(flagged.size)
            return None
        row = int(due[-1])
        kept.counts.rate_limited += int(flagged.size) - 1
        kept.next_capture[s.detector] = int(lives[row]) + self.capture_every
        return row

    def _flag(
        self,
        asset: str,
        slot: DetectorSlot | None,
        s: Scored,
        row: int,
        lives: NDArray[np.int64],
        stamps: _Stamps,
    ) -> tuple[bytes, str | None]:
        """The encoded ``"flag"`` record of row ``row`` and what went wrong with its evidence.

        The second value is None, ``"failed"`` (``evidence()`` raised or gave
        no JSON data) or ``"reduced"`` (its payload was over the record limit
        and is left out).
        """
        results = s.results
        life = int(lives[row])
        sequence, timestamp = stamps.of(life)
        severity = None if results.severity is None else finite_or_none(results.severity[row])
        header: dict[str, Any] = {
            "type": "flag",
            **record_identity(asset),
            "detector": s.detector,
            "plugin": None if slot is None else slot.plugin,
            "revolution": life,
            "sequence": sequence,
            "timestamp": timestamp,
            "score": finite_or_none(results.score[row]),
            "threshold": finite_or_none(results.threshold),
            "severity": severity,
            "extras": {k: finite_or_none(v[row]) for k, v in results.extras.items()},
            "evidence_revolution": int(lives[-1]),
            "evidence": None,
            "evidence_omitted": None,
        }
        payload, problem = _evidence_of(slot, asset, s.detector)
        if problem is not None:
            header["evidence_omitted"] = problem
            return encode_record(header), "failed"
        header["evidence"] = payload
        data = encode_record(header)
        if len(data) <= self.max_record_bytes:
            return data, None
        header["evidence"] = None
        header["evidence_omitted"] = (
            f"evidence of {len(data)} bytes is over the {self.max_record_bytes}-byte record limit"
        )
        return encode_record(header), "reduced"

    def _summary(self, asset: str, kept: AssetEvidence) -> dict[str, Any]:
        c = kept.counts
        return {
            "type": "summary",
            **record_identity(asset),
            "in_memory": True,
            "records": len(kept.ring),
            "bytes": kept.size,
            "max_records": self.max_records,
            "max_bytes": self.max_bytes,
            "max_record_bytes": self.max_record_bytes,
            "fleet_bytes": self.fleet_bytes,
            "fleet_trend_bytes": self.fleet_trend_bytes,
            "capture_every": self.capture_every,
            "trend_every": self.trend_every,
            "trend_points": self.trend_points,
            "flagged": c.flagged,
            "captured": c.captured,
            "rate_limited": c.rate_limited,
            "reduced": c.reduced,
            "failed": c.failed,
            "evicted": c.evicted,
            "dropped": c.dropped,
        }


def _evidence_of(slot: DetectorSlot | None, asset: str, name: str) -> tuple[Any, str | None]:
    """The detector's `plain` evidence, or None and why it is missing (None: it gives none)."""
    method = None if slot is None else getattr(slot.detector, "evidence", None)
    if method is None:
        return None, None
    try:
        return plain(method()), None
    except Exception as exc:
        log.warning("asset %s: detector %s: evidence() failed", asset, name, exc_info=True)
        return None, f"evidence() failed: {type(exc).__name__}: {exc}"

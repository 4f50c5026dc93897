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
* per detector, a trend of `TREND_POINTS` = 512 samples of (revolution,
  score, S_d, C_dd, learning, up to `MAX_TREND_EXTRAS` = 8 extras), one every
  `TREND_EVERY` = 16 revolutions (the gear detectors' hop), learning included:
  the flagged records alone would show the scores only above S_d. When it is
  full every other sample is dropped and the spacing doubles, so it always
  spans everything since the server started, about 28 KiB per detector.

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

import json
import logging
import math
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.frames import split_channel_key
from gearwatch.server.pipeline import AssetPipeline, DetectorSlot, Scored

__all__ = [
    "CAPTURE_EVERY",
    "MAX_BYTES",
    "MAX_RECORDS",
    "MAX_RECORD_BYTES",
    "MAX_TREND_EXTRAS",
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

MAX_RECORDS = 32
"""Flagged records kept per asset (the most recent)."""

MAX_BYTES = 4 * 1024 * 1024
"""Encoded bytes of an asset's flagged records together."""

MAX_RECORD_BYTES = 512 * 1024
"""Encoded bytes of one record; a larger evidence payload is left out of it."""

CAPTURE_EVERY = 256
"""Life revolutions between two records of one asset's detector."""

TREND_EVERY = 16
"""Life revolutions between trend samples at first (the gear detectors' default hop)."""

TREND_POINTS = 512
"""Trend samples kept per asset and detector; when full, every other one goes."""

MAX_TREND_EXTRAS = 8
"""Extra values (a detector's named per-revolution values) a trend follows, the first ones."""

SIGNIFICANT_DIGITS = 7
"""Arrays are rounded to this many digits of their largest magnitude: plots, not arithmetic."""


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


# -- JSON --------------------------------------------------------------------------------


def _finite(value: Any) -> float | None:
    number = float(value)
    return number if math.isfinite(number) else None


def _array(values: NDArray[Any]) -> list[Any]:
    """A numeric array as a list, rounded (`SIGNIFICANT_DIGITS`), NaN and Inf as None."""
    if values.dtype == np.bool_:
        return [bool(v) for v in values.ravel()]
    if np.issubdtype(values.dtype, np.integer):
        return [int(v) for v in values.ravel()]
    floats = np.asarray(values, dtype=np.float64).ravel()
    finite = np.isfinite(floats)
    biggest = float(np.max(np.abs(floats[finite]))) if finite.any() else 0.0
    if biggest > 0:
        floats = np.round(floats, SIGNIFICANT_DIGITS - 1 - math.floor(math.log10(biggest)))
    out: list[Any] = floats.tolist()
    if not finite.all():
        out = [v if ok else None for v, ok in zip(out, finite.tolist(), strict=True)]
    return out


def _numbers(items: Sequence[Any]) -> bool:
    return bool(items) and all(
        isinstance(v, int | float | np.number) and not isinstance(v, bool | np.bool_) for v in items
    )


def plain(value: Any) -> Any:
    """``value`` as strict-JSON data: numpy arrays and scalars converted, NaN as None.

    Numeric arrays (and lists of numbers) are rounded to `SIGNIFICANT_DIGITS`
    of their largest magnitude, which halves their JSON; scalars keep full
    precision. Raises `TypeError` for anything JSON cannot hold.

    Examples
    --------
    >>> plain({"tsa": np.array([1.0, np.nan, 0.123456789]), "teeth": np.int64(20)})
    {'tsa': [1.0, None, 0.123457], 'teeth': 20}
    """
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"an array of {value.dtype} is not JSON data")
        return _array(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return _finite(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        if _numbers(value) and any(isinstance(v, float | np.floating) for v in value):
            return _array(np.asarray(value, dtype=np.float64))
        return [plain(v) for v in value]
    raise TypeError(f"{type(value).__name__} is not JSON data")


def encode_record(record: Mapping[str, Any]) -> bytes:
    """A record as compact UTF-8 JSON (it must already be `plain`)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_records(records: Sequence[bytes]) -> list[dict[str, Any]]:
    """The records of an ``Evidence`` response, as dicts."""
    return [json.loads(r) for r in records]


# -- what is kept per asset ---------------------------------------------------------------


class _Trend:
    """Samples of one detector's rows, every ``every`` life revolutions, halving when full."""

    def __init__(self, plugin: str | None, extras: tuple[str, ...], every: int, points: int):
        self.plugin = plugin
        self.extras = extras
        self.every = every
        self.revolutions = np.zeros(points, dtype=np.int64)
        # score, threshold, cdd, learning, extras...; float32 halves the memory
        self.values = np.zeros((points, 4 + len(extras)), dtype=np.float32)
        self.size = 0
        self.next = 0

    def add(self, lives: NDArray[np.int64], results: DetectorResults) -> None:
        """Sample the rows at or after the next due revolution (``lives`` increase)."""
        if int(lives[-1]) < self.next:
            return
        i = int(np.searchsorted(lives, self.next))
        learning = 1.0 if results.phase is Phase.LEARNING else 0.0
        while i < lives.shape[0]:
            if self.size == self.revolutions.shape[0]:
                self._halve()
            row = [results.score[i], results.threshold, results.cdd[i], learning]
            row += [_extra(results, name, i) for name in self.extras]
            self.revolutions[self.size] = lives[i]
            self.values[self.size] = row
            self.size += 1
            self.next = int(lives[i]) + self.every
            i = int(np.searchsorted(lives, self.next))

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
            **_identity(asset),
            "detector": detector,
            "plugin": self.plugin,
            "every": self.every,
            "revolution": _array(self.revolutions[: self.size]),
            "score": _array(v[:, 0]),
            "threshold": _array(v[:, 1]),
            "cdd": _array(v[:, 2].astype(np.int64)),
            "learning": _array(v[:, 3] > 0),
            "extras": {name: _array(v[:, 4 + k]) for k, name in enumerate(self.extras)},
        }


def _identity(key: str) -> dict[str, str]:
    """The ``asset`` and ``channel`` fields of a record kept under ``key``.

    The store is keyed per pipeline (`gearwatch.server.frames.channel_key`:
    ``ASSET#CHANNEL`` for a non-default channel), but a record names the asset
    by its own id, as operators and ``gearwatch inspect`` know it, and the
    channel apart ("" for the default one), as the metrics do.
    """
    asset, channel = split_channel_key(key)
    return {"asset": asset, "channel": channel}


def _sequence_of(record: bytes) -> int:
    """A flag record's sequence number, for ordering the channels' records (-1 if unknown)."""
    sequence = json.loads(record).get("sequence")
    return -1 if sequence is None else int(sequence)


def _extra(results: DetectorResults, name: str, row: int) -> float:
    values = results.extras.get(name)
    return float("nan") if values is None else float(values[row])


@dataclass
class _Counts:
    flagged: int = 0
    captured: int = 0
    rate_limited: int = 0
    reduced: int = 0
    failed: int = 0
    evicted: int = 0
    dropped: int = 0


@dataclass
class _AssetEvidence:
    ring: deque[bytes] = field(default_factory=deque)
    size: int = 0
    """Encoded bytes in ``ring``."""
    counts: _Counts = field(default_factory=_Counts)
    next_capture: dict[str, int] = field(default_factory=dict)
    trends: dict[str, _Trend] = field(default_factory=dict)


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
    collector set smaller or finer ones.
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
    ) -> None:
        for name, value in (
            ("capture_every", capture_every),
            ("max_records", max_records),
            ("max_bytes", max_bytes),
            ("max_record_bytes", max_record_bytes),
            ("trend_every", trend_every),
            ("trend_points", trend_points),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if trend_points < 2:
            raise ValueError(f"trend_points must be at least 2, got {trend_points}")
        self.capture_every, self.max_records = capture_every, max_records
        self.max_bytes, self.max_record_bytes = max_bytes, min(max_record_bytes, max_bytes)
        self.trend_every, self.trend_points = trend_every, trend_points
        self._assets: dict[str, _AssetEvidence] = {}
        self._lock = threading.Lock()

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
                kept = self._assets[asset] = _AssetEvidence()
            for s in scored:
                if not len(s.results):
                    continue
                lives = _lives(s)
                self._trend(kept, s, slots.get(s.detector)).add(lives, s.results)
                row = self._due(kept, s, lives)
                if row is not None:
                    due.append((s, row, lives))
        stamps = _Stamps(frames, pipeline.revolutions)
        for s, row, lives in due:  # evidence() and the JSON outside the store's lock
            record, outcome = self._flag(asset, slots.get(s.detector), s, row, lives, stamps)
            with self._lock:
                self._keep(kept, record, outcome)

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
            kept = [(key, self._assets.get(key) or _AssetEvidence()) for key in keys]
            summaries = [self._summary(key, k) for key, k in kept]
            rings = [list(k.ring) for _, k in kept]
            trends = [t.record(key, name) for key, k in kept for name, t in k.trends.items()]
        flags, sent = self._within_budget(rings)
        for summary, count in zip(summaries, sent, strict=True):
            summary["sent"] = count
        return [
            *(encode_record(s) for s in summaries),
            *flags,
            *(encode_record(t) for t in trends),
        ]

    def _within_budget(self, rings: Sequence[Sequence[bytes]]) -> tuple[list[bytes], list[int]]:
        """The channels' flagged records, oldest first, newest kept within ``max_bytes``."""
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

    # -- the steps ---------------------------------------------------------------------------

    def _trend(self, kept: _AssetEvidence, s: Scored, slot: DetectorSlot | None) -> _Trend:
        """The detector's trend; its extras are those of its first results (missing: NaN)."""
        trend = kept.trends.get(s.detector)
        if trend is None:
            names = tuple(s.results.extras)[:MAX_TREND_EXTRAS]
            plugin = None if slot is None else slot.plugin
            trend = _Trend(plugin, names, self.trend_every, self.trend_points)
            kept.trends[s.detector] = trend
        return trend

    def _due(self, kept: _AssetEvidence, s: Scored, lives: NDArray[np.int64]) -> int | None:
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
        severity = None if results.severity is None else _finite(results.severity[row])
        header: dict[str, Any] = {
            "type": "flag",
            **_identity(asset),
            "detector": s.detector,
            "plugin": None if slot is None else slot.plugin,
            "revolution": life,
            "sequence": sequence,
            "timestamp": timestamp,
            "score": _finite(results.score[row]),
            "threshold": _finite(results.threshold),
            "severity": severity,
            "extras": {k: _finite(v[row]) for k, v in results.extras.items()},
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

    def _keep(self, kept: _AssetEvidence, record: bytes, outcome: str | None) -> None:
        """Store ``record`` after evicting the oldest until the count and byte budgets hold."""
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
            kept.size -= len(kept.ring.popleft())
            kept.counts.evicted += 1
        kept.ring.append(record)
        kept.size += len(record)
        kept.counts.captured += 1

    def _summary(self, asset: str, kept: _AssetEvidence) -> dict[str, Any]:
        c = kept.counts
        return {
            "type": "summary",
            **_identity(asset),
            "in_memory": True,
            "records": len(kept.ring),
            "bytes": kept.size,
            "max_records": self.max_records,
            "max_bytes": self.max_bytes,
            "max_record_bytes": self.max_record_bytes,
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

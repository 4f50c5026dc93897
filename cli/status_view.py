"""What ``gearwatch status`` prints, from a running server's Admin service or a state file.

Both sources become the same `AssetRow` list, so the two forms of the command
print the same fields: per asset the last committed sequence number, the
revolutions applied over its life (persisted with its state, not a process
counter), and per detector its phase, learning progress, threshold S_d and
last decision C_dd. ``--json`` prints the rows as JSON for scripts.

``--history ASSET`` prints the asset's audit trail instead
(`gearwatch.server.audit`): per operator action its time, who asked, the
outcome, and each detector's S_d before and the S_d it led to (the one in
force at the next action, or now; ``?`` while learning).

From a state file the rows come from each asset's typed record
(`gearwatch.server.state.AssetState`): progress is the detector's learned count
over the pipeline's ``learn_revolutions``; S_d and C_dd are the latest results
of a monitoring detector (a learning one, or one just re-learnt, has none).

*Channels.* An asset of several vibration channels has a row per channel in
the state file (``ASSET#CHANNEL``, `gearwatch.server.frames.channel_key`);
they are one asset here: its detectors are the default channel's, then each
channel's with its ``channel`` (shown ``[CHANNEL]`` in the table), and its
revolutions the most any of its channels applied (every channel is cut at the
same revolutions, so that is the asset's revolution count).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any, TextIO

from gearwatch.plugins.detector import Phase
from gearwatch.server.audit import DetectorSnapshot, HistoryEntry
from gearwatch.server.frames import split_channel_key
from gearwatch.server.state import SlotState
from gearwatch.server.store import AssetRecord
from gearwatch.v1 import ingest_pb2

__all__ = [
    "AssetRow",
    "DetectorRow",
    "HistoryDetector",
    "HistoryRow",
    "from_records",
    "from_reply",
    "history_from_entries",
    "history_from_reply",
    "print_history",
    "print_history_json",
    "print_json",
    "print_table",
    "snapshots",
]


@dataclass(frozen=True)
class DetectorRow:
    """One detector: ``learning_progress`` None if unknown; ``threshold`` None while unlearned."""

    name: str
    phase: str
    learning_progress: float | None
    learned: int | None
    threshold: float | None
    cdd: int | None
    channel: str = ""
    """The vibration channel whose pipeline the detector is of ("" for the default one)."""


@dataclass(frozen=True)
class AssetRow:
    """One asset of ``gearwatch status``.

    ``committed_sequence`` is None if nothing is committed; ``detectors`` None
    if the baseline was forgotten (``gearwatch relearn`` on a stopped server).
    """

    asset: str
    committed_sequence: int | None
    revolutions: int
    detectors: tuple[DetectorRow, ...] | None
    channels: tuple[str, ...] = ()
    """The asset's vibration channels besides its default one, sorted."""


def _finite(value: Any) -> float | None:
    if value is None:
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def from_reply(reply: ingest_pb2.StatusResponse) -> list[AssetRow]:
    """Rows from the Admin Status reply of a running server."""
    return [
        AssetRow(
            asset=a.asset,
            committed_sequence=a.committed_sequence if a.has_committed else None,
            revolutions=a.revolutions,
            detectors=tuple(
                DetectorRow(
                    name=d.name,
                    phase=d.phase,
                    learning_progress=d.learning_progress,
                    learned=None,
                    threshold=_finite(d.threshold),
                    cdd=d.cdd if d.phase != "learning" else None,
                    channel=d.channel,
                )
                for d in a.detectors
            ),
            channels=tuple(sorted({d.channel for d in a.detectors} - {""})),
        )
        for a in reply.assets
    ]


def _stored_detector(slot: SlotState, learn: int, channel: str) -> DetectorRow:
    if slot.phase is Phase.MONITORING:
        latest = slot.latest
        return DetectorRow(
            slot.name,
            slot.phase.value,
            1.0,
            slot.learned,
            None if latest is None else _finite(latest.threshold),
            None if latest is None else latest.cdd,
            channel,
        )
    progress = min(slot.learned / learn, 1.0)
    return DetectorRow(slot.name, slot.phase.value, progress, slot.learned, None, None, channel)


def _stored_detectors(record: AssetRecord, channel: str) -> tuple[DetectorRow, ...] | None:
    """A row's detectors (None: its baseline was forgotten)."""
    state = record.state
    if state is None:
        return None
    return tuple(_stored_detector(s, state.learn_revolutions, channel) for s in state.slots)


def from_records(records: Iterable[AssetRecord]) -> list[AssetRow]:
    """Rows from the records of a state file (a stopped server), its channels' rows grouped."""
    by_asset: dict[str, dict[str, AssetRecord]] = {}
    for record in records:
        asset, channel = split_channel_key(record.asset)
        by_asset.setdefault(asset, {})[channel] = record
    return [_grouped(asset, by_asset[asset]) for asset in sorted(by_asset)]


def _grouped(asset: str, rows: dict[str, AssetRecord]) -> AssetRow:
    """One asset from its own row ("") and its channels' rows."""
    own = rows.get("")
    channels = tuple(sorted(c for c in rows if c))
    if not channels:
        assert own is not None
        return AssetRow(asset, own.last_sequence, own.revolutions, _stored_detectors(own, ""))
    parts = [_stored_detectors(rows[c], c) for c in ("", *channels) if c in rows]
    # A channel whose baseline was forgotten shows no detectors; the asset shows
    # "no baseline" only when none of its rows has one.
    known = [d for part in parts if part is not None for d in part]
    committed = [r.last_sequence for r in rows.values() if r.last_sequence is not None]
    return AssetRow(
        asset,
        committed_sequence=max(committed) if committed else None,
        revolutions=max(r.revolutions for r in rows.values()),
        detectors=tuple(known) if any(p is not None for p in parts) else None,
        channels=channels,
    )


def _detector_text(d: DetectorRow) -> str:
    name = f"[{d.channel}] {d.name}" if d.channel else d.name
    if d.phase == "learning":
        if d.learning_progress is None:
            return f"{name} learning ({d.learned} learned)"
        return f"{name} learning {100 * d.learning_progress:.0f} %"
    s_d = "?" if d.threshold is None else f"{d.threshold:.4g}"
    cdd = "?" if d.cdd is None else str(d.cdd)
    return f"{name} S_d={s_d} C_dd={cdd} ({d.phase})"


def print_table(rows: Iterable[AssetRow], out: TextIO) -> None:
    """One line per asset: committed sequence, life revolutions, then each detector.

    An asset of several channels shows its channels after its id and each
    channel's detectors marked ``[CHANNEL]``.
    """
    print(f"{'asset':<16} {'committed':>10} {'revolutions':>12}  detectors", file=out)
    for row in rows:
        committed = "-" if row.committed_sequence is None else str(row.committed_sequence)
        if row.detectors is None:
            detectors = "(no baseline: learns anew)"
        else:
            detectors = ", ".join(_detector_text(d) for d in row.detectors)
        name = f"{row.asset} ({', '.join(row.channels)})" if row.channels else row.asset
        print(f"{name:<16} {committed:>10} {row.revolutions:>12}  {detectors}", file=out)


def print_json(rows: Iterable[AssetRow], out: TextIO) -> None:
    """The rows as a JSON list (null for unknown values), for scripts."""
    json.dump([asdict(row) for row in rows], out, indent=2, allow_nan=False)
    out.write("\n")


# -- the audit trail (--history) ------------------------------------------------------


@dataclass(frozen=True)
class HistoryDetector:
    """One detector in an audit record: S_d (None: not learned) before and after."""

    name: str
    phase_before: str
    threshold_before: float | None
    cdd_before: int
    threshold_after: float | None
    phase_after: str | None


@dataclass(frozen=True)
class HistoryRow:
    """One operator action on an asset (``time`` UTC, ISO 8601)."""

    id: int
    time: str
    identity: str
    action: str
    outcome: str
    detail: str
    undoable: bool
    detectors: tuple[HistoryDetector, ...]


def _iso(unix_nano: int) -> str:
    when = datetime.fromtimestamp(unix_nano / 1e9, UTC).replace(microsecond=0)
    return when.isoformat().replace("+00:00", "Z")


def _enum_text(name: str) -> str:
    return name.lower().replace("_", "-")


def history_from_reply(reply: ingest_pb2.HistoryResponse) -> list[HistoryRow]:
    """Rows from the Admin History reply of a running server."""
    record = ingest_pb2.AuditRecord
    return [
        HistoryRow(
            id=r.id,
            time=_iso(r.time_unix_nano),
            identity=r.identity,
            action=_enum_text(record.Action.Name(r.action)),
            outcome=_enum_text(record.Outcome.Name(r.outcome)),
            detail=r.detail,
            undoable=r.undoable,
            detectors=tuple(
                HistoryDetector(
                    d.name,
                    d.phase_before,
                    _finite(d.threshold_before),
                    d.cdd_before,
                    _finite(d.threshold_after),
                    d.phase_after or None,
                )
                for d in r.detectors
            ),
        )
        for r in reply.records
    ]


def history_from_entries(entries: Sequence[HistoryEntry]) -> list[HistoryRow]:
    """Rows from the audit file of a stopped server (`gearwatch.server.audit.resolve_history`)."""
    rows = []
    for item in entries:
        e = item.entry
        detectors = []
        for d in e.detectors:
            after = item.after.get(d.name)
            detectors.append(
                HistoryDetector(
                    d.name,
                    d.phase,
                    d.threshold,
                    d.cdd,
                    None if after is None else after.threshold,
                    None if after is None else after.phase,
                )
            )
        rows.append(
            HistoryRow(
                e.id,
                _iso(e.time_unix_nano),
                e.identity,
                e.action.value,
                e.outcome.value,
                e.detail,
                e.undoable,
                tuple(detectors),
            )
        )
    return rows


def snapshots(row: AssetRow | None) -> tuple[DetectorSnapshot, ...]:
    """The asset's detectors now, as the audit trail notes them (none if unknown or forgotten)."""
    if row is None or row.detectors is None:
        return ()
    return tuple(DetectorSnapshot(d.name, d.phase, d.threshold, d.cdd or 0) for d in row.detectors)


def _sd(value: float | None) -> str:
    return "?" if value is None else f"{value:.4g}"


def print_history(asset: str, rows: Sequence[HistoryRow], kept: int, out: TextIO) -> None:
    """Per action: number, time, action, outcome, who; then each detector's S_d before → after."""
    if not rows:
        print(f"{asset}: no operator action recorded", file=out)
        return
    print(
        f"{asset}: {len(rows)} operator actions (the last {kept} are kept), oldest first", file=out
    )
    for r in rows:
        undo = "  [undo restores the baseline it replaced]" if r.undoable else ""
        print(
            f"#{r.id:<5} {r.time}  {r.action:<16} {r.outcome:<11} by {r.identity}{undo}", file=out
        )
        if r.detail:
            print(f"       {r.detail}", file=out)
        for d in r.detectors:
            after = (
                ""
                if d.phase_after is None
                else f" -> S_d={_sd(d.threshold_after)} ({d.phase_after})"
            )
            print(
                f"       {d.name}: S_d={_sd(d.threshold_before)} C_dd={d.cdd_before} "
                f"({d.phase_before}){after}",
                file=out,
            )


def print_history_json(rows: Sequence[HistoryRow], out: TextIO) -> None:
    """The history as a JSON list (null for unknown values), for scripts."""
    json.dump([asdict(row) for row in rows], out, indent=2, allow_nan=False)
    out.write("\n")

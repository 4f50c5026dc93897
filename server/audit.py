"""The audit trail of operator actions: who re-learnt, imported, undid or renumbered which asset.

A relearn forgets a learned baseline for good unless something keeps it, and
an operator (or an auditor) later needs to know who changed what. This module
is only the trail's storage; `gearwatch.server.audited_admin` decides what
goes in it.

*The file.* Its own SQLite file beside the state file (`audit_path_for`:
``state.sqlite`` → ``state.sqlite.audit``), so it never touches the state
store's schema; the server opens it after taking the state file's lock, which
therefore guards both. A server on a shared PostgreSQL database has no state
file: its trail is a file of its own (``state.audit_path``, by default
``gearwatch-audit.sqlite`` in its working directory;
`gearwatch.server.config.StateConfig.audit_file`), one per replica, never
shared. ``PRAGMA application_id`` is ``GWAU`` and
``PRAGMA user_version`` `AUDIT_VERSION`: another application's file, a newer
layout or a damaged file raises `AuditError` naming the path and is never
written to. Every record carries the sha256 of its fields and every kept
baseline the sha256 of its bytes, checked on every read: a changed row raises
`AuditError` naming the record, never shows altered history.

*What is kept, bounded.* Per asset at most `RECORDS_PER_ASSET` records (the
oldest dropped first; a record is well under 1 kB with ten detectors), and
one baseline: the last learned one a relearn or import replaced (a relearn
while still learning replaces nothing learned and keeps the older one), at
most `KEPT_BASELINE_MAX_BYTES` (what one ImportBaseline message may carry by
default, so the undo can restore whatever an import could). With the
server's asset cap that bounds the file.

*Two steps per action.* A record is written ``pending`` before the action
runs and finished ``done`` or ``failed`` after it, so a server killed in
between leaves a record, shown ``unconfirmed`` (the writer marks its
predecessor's leftovers so when it opens the file, and logs it).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from gearwatch.server.grpc_errors import DataLossError
from gearwatch.server.store_file import StoreError

__all__ = [
    "AUDIT_APPLICATION_ID",
    "AUDIT_VERSION",
    "KEPT_BASELINE_MAX_BYTES",
    "RECORDS_PER_ASSET",
    "Action",
    "AuditDamagedError",
    "AuditEntry",
    "AuditError",
    "AuditStore",
    "DetectorSnapshot",
    "HistoryEntry",
    "KeptBaseline",
    "Outcome",
    "audit_path_for",
    "resolve_history",
]

log = logging.getLogger(__name__)

AUDIT_APPLICATION_ID = 0x47574155
"""``PRAGMA application_id`` of a gearwatch audit file: ASCII ``GWAU``."""

AUDIT_VERSION = 1
"""``PRAGMA user_version`` this code writes and reads; any other is refused."""

RECORDS_PER_ASSET = 100
"""Records kept per asset; older ones are dropped when a new one is written."""

KEPT_BASELINE_MAX_BYTES = 16 * 1024 * 1024
"""Largest baseline kept for an undo: the default gRPC message limit an import must fit."""

_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS audit_record (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        asset TEXT NOT NULL,
        time_unix_nano INTEGER NOT NULL,
        identity TEXT NOT NULL,
        action TEXT NOT NULL,
        outcome TEXT NOT NULL,
        detail TEXT NOT NULL,
        detectors TEXT NOT NULL,
        sha256 TEXT NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS audit_record_asset ON audit_record (asset, id)",
    """CREATE TABLE IF NOT EXISTS kept_baseline (
        asset TEXT PRIMARY KEY,
        record_id INTEGER NOT NULL,
        body BLOB NOT NULL,
        sha256 TEXT NOT NULL)""",
)
_RECORD_COLUMNS = (
    "id",
    "asset",
    "time_unix_nano",
    "identity",
    "action",
    "outcome",
    "detail",
    "detectors",
    "sha256",
)
_KEPT_COLUMNS = ("asset", "record_id", "body", "sha256")


class AuditError(StoreError):
    """The audit file cannot be opened, read or written; the message names the file and why."""


class AuditDamagedError(AuditError, DataLossError):
    """The audit file, or a record or kept baseline in it, is damaged (DATA_LOSS to a client)."""


class Action(StrEnum):
    """What an operator asked for."""

    RELEARN = "relearn"
    IMPORT_BASELINE = "import-baseline"
    UNDO_RELEARN = "undo-relearn"
    RESET_NUMBERING = "reset-numbering"


class Outcome(StrEnum):
    """How the action ended (``pending`` while it runs)."""

    PENDING = "pending"
    DONE = "done"
    FAILED = "failed"
    UNCONFIRMED = "unconfirmed"


@dataclass(frozen=True)
class DetectorSnapshot:
    """One detector as `gearwatch status` showed it: ``threshold`` (S_d) None if not learned."""

    name: str
    phase: str
    threshold: float | None
    cdd: int

    def to_plain(self) -> list[Any]:
        """A JSON-ready list (S_d as null when unknown: JSON has no NaN)."""
        return [self.name, self.phase, self.threshold, self.cdd]


@dataclass(frozen=True)
class AuditEntry:
    """One record of the trail; ``undoable`` while the baseline it replaced is kept."""

    id: int
    asset: str
    time_unix_nano: int
    identity: str
    action: Action
    outcome: Outcome
    detail: str
    detectors: tuple[DetectorSnapshot, ...]
    undoable: bool = False


@dataclass(frozen=True)
class HistoryEntry:
    """A record with what it led to: per detector, the S_d in force after it.

    Resolved when read, not written: the state a relearn led to is known only
    once learning has ended, and is the one the asset's next action found
    (or, for its latest action, the one it has now). Empty for an action
    that did not take effect.
    """

    entry: AuditEntry
    after: Mapping[str, DetectorSnapshot]


@dataclass(frozen=True)
class KeptBaseline:
    """The baseline file bytes an action replaced, and the record of that action."""

    asset: str
    record_id: int
    body: bytes


def audit_path_for(state_path: Path) -> Path:
    """The audit file beside ``state_path`` (same directory, ``.audit`` appended)."""
    return state_path.with_name(state_path.name + ".audit")


def resolve_history(
    entries: Sequence[AuditEntry], now: Sequence[DetectorSnapshot]
) -> list[HistoryEntry]:
    """Each record with the S_d it led to: the next done record's "before", or ``now``."""
    resolved: list[HistoryEntry] = []
    following: Mapping[str, DetectorSnapshot] = {d.name: d for d in now}
    for entry in reversed(entries):
        if entry.outcome is Outcome.DONE:
            resolved.append(HistoryEntry(entry, following))
            following = {d.name: d for d in entry.detectors}
        else:
            resolved.append(HistoryEntry(entry, {}))
    return resolved[::-1]


def _digest(*fields: Any) -> str:
    return hashlib.sha256(json.dumps(fields, separators=(",", ":")).encode()).hexdigest()


def _detectors_text(detectors: Sequence[DetectorSnapshot]) -> str:
    for d in detectors:
        if d.threshold is not None and not math.isfinite(d.threshold):
            raise ValueError(f"detector {d.name!r}: S_d must be finite or None")
    return json.dumps([d.to_plain() for d in detectors], separators=(",", ":"))


def _detectors_from(text: str) -> tuple[DetectorSnapshot, ...]:
    return tuple(
        DetectorSnapshot(str(name), str(phase), None if sd is None else float(sd), int(cdd))
        for name, phase, sd, cdd in json.loads(text)
    )


class AuditStore:
    """The audit file at ``path``: records and kept baselines (see the module docstring).

    Parameters
    ----------
    path : Path
        The file (`audit_path_for` the state file); created if absent, unless
        ``readonly``.
    readonly : bool
        Open for reading only (``gearwatch status --history --state``): the
        file must exist; nothing is created or marked.
    """

    def __init__(self, path: Path, *, readonly: bool = False) -> None:
        self.path = path
        self._lock = threading.Lock()
        if readonly and not path.exists():
            raise AuditError(f"{path}: no audit file (no operator action recorded yet)")
        try:
            uri = f"file:{path}?mode={'ro' if readonly else 'rwc'}"
            self._conn = sqlite3.connect(
                uri, uri=True, check_same_thread=False, isolation_level=None
            )
        except sqlite3.Error as exc:
            raise AuditError(f"{path}: cannot open the audit file: {exc}") from None
        try:
            self._prepare(readonly)
        except sqlite3.DatabaseError as exc:
            self._conn.close()
            raise AuditDamagedError(f"{path}: not a readable audit file: {exc}") from None
        except AuditError:
            self._conn.close()
            raise

    # -- opening ---------------------------------------------------------------------

    def _prepare(self, readonly: bool) -> None:
        conn = self._conn
        app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
        version = int(conn.execute("PRAGMA user_version").fetchone()[0])
        blank = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0] == 0
        if blank and app_id == 0 and not readonly:
            with self._write():
                conn.execute(f"PRAGMA application_id={AUDIT_APPLICATION_ID}")
                conn.execute(f"PRAGMA user_version={AUDIT_VERSION}")
                for statement in _SCHEMA:
                    conn.execute(statement)
            conn.execute("PRAGMA journal_mode=WAL")
            return
        if app_id != AUDIT_APPLICATION_ID:
            raise AuditError(f"{self.path}: not a gearwatch audit file (application_id {app_id})")
        if version != AUDIT_VERSION:
            raise AuditError(
                f"{self.path}: audit file version {version}, this gearwatch reads version "
                f"{AUDIT_VERSION} only (a newer gearwatch wrote it?)"
            )
        self._check_schema()
        if not readonly:
            conn.execute("PRAGMA journal_mode=WAL")
            self._mark_unconfirmed()

    def _check_schema(self) -> None:
        problems = [row[0] for row in self._conn.execute("PRAGMA quick_check")]
        if problems != ["ok"]:
            raise AuditDamagedError(f"{self.path}: damaged audit file: {'; '.join(problems[:3])}")
        for table, expected in (
            ("audit_record", _RECORD_COLUMNS),
            ("kept_baseline", _KEPT_COLUMNS),
        ):
            found = tuple(row[1] for row in self._conn.execute(f"PRAGMA table_info({table})"))
            if found != expected:
                raise AuditError(
                    f"{self.path}: table {table} has columns {found}, expected {expected}"
                )

    def _mark_unconfirmed(self) -> None:
        """Records a stopped server left ``pending``: whether they took effect is unknown."""
        for entry in self._select("WHERE outcome = ?", (Outcome.PENDING.value,)):
            log.warning(
                "audit %s: record %d (%s of asset %s by %s) was running when the server "
                "stopped: marked unconfirmed",
                self.path,
                entry.id,
                entry.action.value,
                entry.asset,
                entry.identity,
            )
            self._update(entry, Outcome.UNCONFIRMED, entry.detail)

    # -- reading ---------------------------------------------------------------------

    def _row(self, row: tuple[Any, ...], kept_ids: set[int]) -> AuditEntry:
        record_id, asset, when, identity, action, outcome, detail, detectors, sha = row
        if _digest(asset, when, identity, action, outcome, detail, detectors) != sha:
            raise AuditDamagedError(
                f"{self.path}: audit record {record_id} (asset {asset!r}) fails its checksum: "
                "changed outside gearwatch or damaged on disk"
            )
        try:
            return AuditEntry(
                id=int(record_id),
                asset=str(asset),
                time_unix_nano=int(when),
                identity=str(identity),
                action=Action(action),
                outcome=Outcome(outcome),
                detail=str(detail),
                detectors=_detectors_from(detectors),
                undoable=int(record_id) in kept_ids,
            )
        except (ValueError, TypeError) as exc:
            raise AuditDamagedError(
                f"{self.path}: audit record {record_id}: unreadable: {exc}"
            ) from None

    def _select(self, where: str, params: tuple[Any, ...]) -> list[AuditEntry]:
        columns = ", ".join(_RECORD_COLUMNS)
        try:
            rows = self._conn.execute(
                f"SELECT {columns} FROM audit_record {where} ORDER BY id", params
            ).fetchall()
            kept_ids = {
                int(r[0]) for r in self._conn.execute("SELECT record_id FROM kept_baseline")
            }
        except sqlite3.Error as exc:
            raise AuditError(f"{self.path}: cannot read: {exc}") from None
        return [self._row(row, kept_ids) for row in rows]

    def records(self, asset: str) -> list[AuditEntry]:
        """The asset's records, oldest first (at most `RECORDS_PER_ASSET`)."""
        with self._lock:
            return self._select("WHERE asset = ?", (asset,))

    def kept(self, asset: str) -> KeptBaseline | None:
        """The baseline kept for an undo of ``asset``, checked; None if none is kept."""
        with self._lock:
            try:
                row = self._conn.execute(
                    "SELECT record_id, body, sha256 FROM kept_baseline WHERE asset = ?", (asset,)
                ).fetchone()
            except sqlite3.Error as exc:
                raise AuditError(f"{self.path}: cannot read: {exc}") from None
        if row is None:
            return None
        record_id, body, sha = row
        if hashlib.sha256(bytes(body)).hexdigest() != sha:
            raise AuditDamagedError(
                f"{self.path}: the baseline kept for asset {asset!r} fails its checksum: "
                "changed outside gearwatch or damaged on disk"
            )
        return KeptBaseline(asset, int(record_id), bytes(body))

    # -- writing ---------------------------------------------------------------------

    def begin(
        self,
        asset: str,
        action: Action,
        identity: str,
        detectors: Sequence[DetectorSnapshot],
        detail: str = "",
        *,
        now_unix_nano: int | None = None,
    ) -> int:
        """Write a ``pending`` record and drop the asset's oldest beyond the bound; its id."""
        when = time.time_ns() if now_unix_nano is None else now_unix_nano
        text = _detectors_text(detectors)
        outcome = Outcome.PENDING.value
        sha = _digest(asset, when, identity, action.value, outcome, detail, text)
        with self._lock, self._write():
            cursor = self._conn.execute(
                "INSERT INTO audit_record (asset, time_unix_nano, identity, action, outcome, "
                "detail, detectors, sha256) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (asset, when, identity, action.value, outcome, detail, text, sha),
            )
            self._conn.execute(
                "DELETE FROM audit_record WHERE asset = ? AND id NOT IN "
                "(SELECT id FROM audit_record WHERE asset = ? ORDER BY id DESC LIMIT ?)",
                (asset, asset, RECORDS_PER_ASSET),
            )
            record_id = cursor.lastrowid
        assert record_id is not None
        return record_id

    def finish(
        self,
        record_id: int,
        outcome: Outcome,
        detail: str | None = None,
        *,
        keep: bytes | None = None,
        drop_kept: bool = False,
    ) -> None:
        """End a record; with ``keep``, the baseline it replaced becomes the asset's kept one.

        ``drop_kept`` forgets the asset's kept baseline (an undo used it, or
        the replaced one could not be kept). One transaction.
        """
        with self._lock:
            (entry,) = self._select("WHERE id = ?", (record_id,))
            with self._write():
                self._update(entry, outcome, entry.detail if detail is None else detail)
                if drop_kept:
                    self._conn.execute("DELETE FROM kept_baseline WHERE asset = ?", (entry.asset,))
                if keep is not None:
                    self._conn.execute(
                        "INSERT INTO kept_baseline (asset, record_id, body, sha256) "
                        "VALUES (?, ?, ?, ?) ON CONFLICT (asset) DO UPDATE SET "
                        "record_id = excluded.record_id, body = excluded.body, "
                        "sha256 = excluded.sha256",
                        (entry.asset, record_id, keep, hashlib.sha256(keep).hexdigest()),
                    )

    def discard(self, record_id: int) -> None:
        """Remove a pending record whose action found no such asset (nothing happened)."""
        with self._lock, self._write():
            self._conn.execute("DELETE FROM audit_record WHERE id = ?", (record_id,))

    def _update(self, entry: AuditEntry, outcome: Outcome, detail: str) -> None:
        text = _detectors_text(entry.detectors)
        sha = _digest(
            entry.asset,
            entry.time_unix_nano,
            entry.identity,
            entry.action.value,
            outcome.value,
            detail,
            text,
        )
        self._conn.execute(
            "UPDATE audit_record SET outcome = ?, detail = ?, sha256 = ? WHERE id = ?",
            (outcome.value, detail, sha, entry.id),
        )

    def _write(self) -> _Transaction:
        return _Transaction(self._conn, self.path)

    def close(self) -> None:
        """Close the file; idempotent."""
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class _Transaction:
    """``with``: one committed transaction; an SQLite failure becomes `AuditError` (rolled back)."""

    def __init__(self, conn: sqlite3.Connection, path: Path) -> None:
        self._conn = conn
        self._path = path

    def __enter__(self) -> None:
        self._conn.execute("BEGIN IMMEDIATE")

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            try:
                self._conn.execute("COMMIT")
                return
            except sqlite3.Error as error:
                self._conn.execute("ROLLBACK")
                raise AuditError(f"{self._path}: cannot write: {error}") from None
        self._conn.execute("ROLLBACK")
        if isinstance(exc, sqlite3.Error):
            raise AuditError(f"{self._path}: cannot write: {exc}") from None

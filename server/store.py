"""The state store: each asset's pipeline state and last committed sequence number.

The server acknowledges a frame only after its effect on the detectors is
committed here, and a restart resumes from what is stored: the learned
baselines, the life revolution count and the sequence number to resume from.
State and sequence number are written in one transaction, so a crash can never
leave a baseline that has seen frames the agent will send again (or the
reverse).

`StateStore` is the small interface the server depends on, so a shared database
can replace SQLite when several servers share one fleet. `SqliteStateStore` is
the default: one file, WAL journal, ``synchronous=FULL``.

A file that is not a gearwatch store (another application's SQLite database, a
text file, a damaged or newer-schema store) raises `StoreError` naming the path
and the problem; it is never written to, let alone overwritten.

*Integrity.* Each row carries the sha256 of the record (asset, sequence number,
life revolutions and the exact bytes of its `AssetState` JSON), checked on
every load: a record changed outside gearwatch, or by the disk, raises
`StoreError` naming the asset and the file and is never used.

*One server per file.* Opened with ``exclusive=True`` (the server, ``gearwatch
relearn --state``), the store holds an exclusive ``flock`` on ``PATH.lock`` for
its life, with the holder's pid, host and start time written in it; a second
exclusive opener is refused with a message naming the file and the holder. The
kernel drops the lock when the process dies, so a crash leaves no stale lock.
Readers (``gearwatch status --state``, tests) open without it: WAL lets them
read while the server writes.

*Schema.* Version 2 added the checksum column and the typed state record;
version 3 (this one) writes long lists of floats packed as binary
(`gearwatch.server.record_codec`: a tenth of the bytes and of the encoding
CPU, read back bit for bit). A version-2 file is upgraded on open (its rows
read as they are); a version-1 file is refused with what to do (see
`SCHEMA_VERSION`).

*Group commit.* Streams of different assets commit concurrently; `commit`
puts every record waiting at that moment in one transaction with one fsync
(`gearwatch.server.group_commit`), and each caller returns only once its own
record is durable, so the server still acknowledges nothing uncommitted.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from gearwatch.server.group_commit import GroupCommitter
from gearwatch.server.record_codec import PartChecksumError, decode_record, part_digests
from gearwatch.server.state import AssetState, RecordSummary, StateRecordError
from gearwatch.server.store_api import AssetRecord, StateStore, WriteStats
from gearwatch.server.store_file import (
    APPLICATION_ID,
    COLUMNS,
    SCHEMA_VERSION,
    StateFileLock,
    StoreError,
    StoreFullError,
    StoreLockedError,
    check_path,
    make_parent,
    open_store_file,
    rollback,
    write_error,
)
from gearwatch.server.store_rows import StoreRow, make_row, record_checksum, summarise_row

__all__ = [
    "APPLICATION_ID",
    "GROUP_BYTES",
    "SCHEMA_VERSION",
    "AssetRecord",
    "SqliteStateStore",
    "StateFileLock",
    "StateStore",
    "StoreError",
    "StoreFullError",
    "StoreLockedError",
    "WriteStats",
    "record_checksum",
]

_SELECT = ", ".join(COLUMNS)

GROUP_BYTES = 4 * 1024 * 1024
"""Bytes one group commit writes besides its leader's row: ≈ 10–20 ms of SQLite and fsync.

With it, an asset's commit waits at most for the transaction under way and
its own, whatever other assets write (`gearwatch.server.group_commit`).
"""

_PART_UPSERT = """
INSERT INTO asset_part (asset, path, body) VALUES (?, ?, ?)
ON CONFLICT (asset, path) DO UPDATE SET body = excluded.body
"""

# The upsert refuses a sequence number going backwards: that only happens when
# two streams race for one asset, and letting it through would undo a commit.
_UPSERT = """
INSERT INTO asset_state (asset, last_sequence, state, sha256, revolutions, updated_at)
VALUES (?, ?, ?, ?, ?, ?)
ON CONFLICT (asset) DO UPDATE SET
    last_sequence = excluded.last_sequence,
    state = excluded.state,
    sha256 = excluded.sha256,
    revolutions = excluded.revolutions,
    updated_at = excluded.updated_at
WHERE asset_state.last_sequence IS NULL OR excluded.last_sequence >= asset_state.last_sequence
"""


class SqliteStateStore:
    """The default `StateStore`: one SQLite file.

    Parameters
    ----------
    path : str or Path
        The store file; its parent folder is created. A missing or empty file
        becomes a new store.
    exclusive : bool
        Hold `StateFileLock` on ``PATH.lock`` until `close` (a server, or an
        offline writer); False opens without it (readers).
    max_bytes : int or None
        Cap the file at this size (``PRAGMA max_page_count``): a commit that
        would grow it further fails `StoreFullError` as on a full disk.
    group_bytes : int
        A group commit writes at most this many bytes besides its leader's
        own row (`GroupCommitter`'s ``max_weight``), smallest rows first, so
        a small row never waits behind more than one large one.

    Raises
    ------
    StoreError
        If the file is not a gearwatch store, has an older or newer schema, is
        damaged, cannot be opened, or (``exclusive``) another process holds it.

    Notes
    -----
    *Durability.* The journal is WAL (readers such as ``gearwatch status`` do
    not block the server's writes) with ``synchronous=FULL``: the WAL is
    fsynced at every commit. An ack promises the agent that it may drop the
    frame, so a committed transaction must survive a power cut, which
    ``NORMAL`` does not guarantee in WAL mode (it may lose the last commits).

    *Threads.* One connection shared by every thread, behind a lock. SQLite
    admits one writer at a time per file anyway, so connections per thread
    would only queue on SQLite's file lock with its sleep-and-retry busy
    handler (adding latency) and could not be closed from `close`; reads are
    rare (stream start, status). JSON encoding, the costly part of a commit
    for a learning-phase state, is done before taking the lock.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> from gearwatch.server.state import AssetState
    >>> state = AssetState("gearbox-01", learn_revolutions=50, revolutions=42)
    >>> with SqliteStateStore(folder / "state.sqlite", exclusive=True) as store:
    ...     store.commit("gearbox-01", 41, state, revolutions=42)
    ...     store.load("gearbox-01").last_sequence
    41
    """

    def __init__(
        self,
        path: str | Path,
        *,
        exclusive: bool = False,
        max_bytes: int | None = None,
        group_bytes: int = GROUP_BYTES,
    ) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._group: GroupCommitter[tuple[StoreRow, ...]] = GroupCommitter(
            self._write_group, weight=self._weight, max_weight=group_bytes
        )
        self._written_bytes = 0
        self._stored_parts: dict[str, dict[str, str]] = {}
        """sha256 by path of each asset's parts on disk, as far as known (exclusive only)."""
        self._file_lock: StateFileLock | None = None
        if exclusive:
            check_path(self.path)
            make_parent(self.path)
            self._file_lock = StateFileLock(self.path)
            self._file_lock.acquire()
        try:
            self._conn: sqlite3.Connection | None = open_store_file(self.path, max_bytes=max_bytes)
        except BaseException:
            if self._file_lock is not None:
                self._file_lock.release()
            raise

    # -- access ----------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"{self.path}: the state store is closed")
        return self._conn

    def _query(self, sql: str, params: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        """Fetch every row of one query under the lock (a cursor must not outlive it)."""
        with self._lock:
            try:
                return self._connection().execute(sql, params).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: {exc}") from exc

    def _record(
        self, row: tuple[Any, ...], parts: dict[str, str], digests: dict[str, str]
    ) -> AssetRecord:
        """The record of one row and its parts, every checksum and the state verified."""
        asset, last_sequence, text, checksum, revolutions, updated_at = row
        if not isinstance(text, str | None) or not isinstance(revolutions, int):
            raise StoreError(f"{self.path}: asset {asset!r}: stored record is damaged (types)")
        if record_checksum(asset, last_sequence, revolutions, text) != checksum:
            raise self._checksum_error(asset, "stored record")
        state = None
        if text is not None:
            try:
                state = decode_record(asset, text, parts, digests)
            except PartChecksumError as exc:
                raise self._checksum_error(asset, str(exc).split(": ", 1)[-1]) from None
            except StateRecordError as exc:
                raise StoreError(f"{self.path}: {exc}") from exc
        return AssetRecord(asset, last_sequence, state, revolutions, float(updated_at))

    def _checksum_error(self, asset: str, what: str) -> StoreError:
        return StoreError(
            f"{self.path}: asset {asset!r}: {what} fails its sha256 checksum: it was changed "
            "outside gearwatch or damaged on disk, and is not used. Restore the file from a "
            f"backup, or forget the asset's baseline: gearwatch relearn {asset} --state "
            f"{self.path}"
        )

    def _parts(self, asset: str | None) -> dict[str, dict[str, str]]:
        """Stored parts by asset and path (of one asset, or of all)."""
        where, params = ("WHERE asset = ?", (asset,)) if asset is not None else ("", ())
        out: dict[str, dict[str, str]] = {}
        for owner, path, body in self._query(
            f"SELECT asset, path, body FROM asset_part {where}", params
        ):
            out.setdefault(owner, {})[path] = body
        return out

    def acquire(self, asset: str) -> int:
        """Own ``asset`` for a new stream: always 0, the file's lock makes this store its owner.

        One server holds an SQLite file (``exclusive``), so no other store
        can commit the asset; the epoch fence of a shared database
        (`gearwatch.server.store_postgres`) has nothing to guard here.
        """
        return 0

    def load(self, asset: str) -> AssetRecord | None:
        """The record of ``asset``, or None if it has none; `StoreError` if it is damaged."""
        rows = self._query(f"SELECT {_SELECT} FROM asset_state WHERE asset = ?", (asset,))
        if not rows:
            return None
        parts = self._parts(asset).get(asset, {})
        digests = part_digests(parts)
        record = self._record(rows[0], parts, digests)
        self._remember(asset, digests)
        return record

    def load_all(self) -> dict[str, AssetRecord]:
        """Every record, by asset id; `StoreError` naming every damaged one."""
        rows = self._query(f"SELECT {_SELECT} FROM asset_state ORDER BY asset")
        parts = self._parts(None)
        records, problems = {}, []
        for row in rows:
            own = parts.get(row[0], {})
            digests = part_digests(own)
            try:
                records[row[0]] = self._record(row, own, digests)
            except StoreError as exc:
                problems.append(str(exc))
            else:
                self._remember(row[0], digests)
        if problems:
            raise StoreError("; ".join(problems))
        return records

    def load_summaries(self) -> dict[str, RecordSummary]:
        """Every row's summary by key, its checksum verified, its parts not read.

        What a start needs of each stored asset
        (`gearwatch.server.served_assets.ServedAssets.open_stored`): a few
        kilobytes of a row rather than its whole record. `StoreError` names
        every damaged row.
        """
        rows = self._query(f"SELECT {_SELECT} FROM asset_state ORDER BY asset")
        summaries, problems = {}, []
        for row in rows:
            try:
                summaries[row[0]] = summarise_row(
                    str(self.path), row, lambda asset: self._checksum_error(asset, "stored record")
                )
            except StoreError as exc:
                problems.append(str(exc))
        if problems:
            raise StoreError("; ".join(problems))
        return summaries

    def _remember(self, asset: str, digests: dict[str, str]) -> None:
        """Note the parts on disk (sha256 by path), so an unchanged one is not rewritten.

        Only a store holding the file's lock does: without it another
        process may write the same file, so every part is written each time.
        """
        if self._file_lock is None:
            return
        with self._lock:
            self._stored_parts[asset] = digests

    def commit(
        self,
        asset: str,
        last_sequence: int,
        state: AssetState,
        revolutions: int,
    ) -> None:
        """Store state and sequence number in one durable transaction, with their checksum.

        Raises
        ------
        StoreError
            If the state is not JSON-serialisable or of another asset,
            ``last_sequence`` is lower than the one stored (two streams racing
            for one asset), or the write fails. The previous record is then
            unchanged.
        """
        self._group.submit((make_row(asset, last_sequence, state, revolutions),))

    def commit_rows(self, records: Sequence[tuple[str, int, AssetState, int]]) -> None:
        """Commit ``(key, last_sequence, state, revolutions)`` records, all or none, durably.

        The rows of one asset's channels (`gearwatch.server.frames.channel_key`):
        they join a group commit like `commit`'s one row, written in one
        savepoint of its transaction, so a crash or a refused row leaves
        every one of them as it was. The checks are those of `commit`.
        """
        self._group.submit(tuple(make_row(*record) for record in records))

    def _weight(self, rows: tuple[StoreRow, ...]) -> int:
        """Bytes ``rows`` will write (parts on disk read without the lock: an estimate)."""
        return sum(row.weight(self._stored_parts.get(row.asset)) for row in rows)

    def _write_group(self, bundles: Sequence[tuple[StoreRow, ...]]) -> list[BaseException | None]:
        """One transaction for ``bundles`` (a group commit); each bundle's own error, if any.

        A bundle with a row whose sequence number is below the stored one is
        not written (its caller gets `StoreError`: its savepoint is rolled
        back), the others are; an SQLite error rolls the whole group back and
        fails every bundle.
        """
        errors: list[BaseException | None] = []
        with self._lock:
            conn = self._connection()
            written = self._written_bytes
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    errors = [self._upsert_bundle(conn, rows) for rows in bundles]
                    conn.execute("COMMIT")
                except BaseException:
                    rollback(conn)
                    raise
            except sqlite3.Error as exc:
                self._written_bytes = written
                self._stored_parts.clear()  # the rollback may have undone what was known
                raise write_error(self.path, exc) from exc
            self._remember_written(
                r for rows, e in zip(bundles, errors, strict=True) if e is None for r in rows
            )
        return errors

    def _upsert_bundle(
        self, conn: sqlite3.Connection, rows: tuple[StoreRow, ...]
    ) -> StoreError | None:
        """Write ``rows`` in one savepoint of the open transaction: all, or none (the error)."""
        if len(rows) == 1:
            return self._upsert(conn, rows[0])
        written = self._written_bytes
        conn.execute("SAVEPOINT bundle")
        for row in rows:
            error = self._upsert(conn, row)
            if error is not None:
                conn.execute("ROLLBACK TO bundle")
                conn.execute("RELEASE bundle")
                self._written_bytes = written
                for other in rows:  # what is on disk of them is known no more
                    self._stored_parts.pop(other.asset, None)
                return error
        conn.execute("RELEASE bundle")
        return None

    def _remember_written(self, rows: Iterable[StoreRow]) -> None:
        """After a commit: the parts on disk are those of the rows just written (under lock)."""
        if self._file_lock is None:
            return
        for row in rows:
            self._stored_parts[row.asset] = {path: d for path, (_, d) in row.parts.items()}

    def _upsert(self, conn: sqlite3.Connection, row: StoreRow) -> StoreError | None:
        """Write one row and its changed parts in the open transaction; its error, if any."""
        if conn.execute(_UPSERT, row.values).rowcount == 0:
            stored = conn.execute(
                "SELECT last_sequence FROM asset_state WHERE asset = ?", (row.asset,)
            ).fetchone()
            return StoreError(
                f"{self.path}: asset {row.asset!r}: sequence number {row.values[1]} is below "
                f"the committed {None if stored is None else stored[0]}: not stored"
            )
        known = self._stored_parts.get(row.asset)
        if known is None:  # what is on disk is not known: write every part
            conn.execute("DELETE FROM asset_part WHERE asset = ?", (row.asset,))
            known = {}
        else:
            gone = [(row.asset, path) for path in known if path not in row.parts]
            conn.executemany("DELETE FROM asset_part WHERE asset = ? AND path = ?", gone)
        changed = [
            (row.asset, path, body)
            for path, (body, digest) in row.parts.items()
            if known.get(path) != digest
        ]
        conn.executemany(_PART_UPSERT, changed)
        self._written_bytes += len(row.values[2]) + sum(len(body) for _, _, body in changed)
        return None

    def write_stats(self) -> WriteStats:
        """Transactions, records and state bytes `commit` has written so far."""
        group = self._group.stats()
        with self._lock:
            return WriteStats(group.transactions, group.items, self._written_bytes)

    def commit_many(self, records: Iterable[tuple[str, int, AssetState, int]]) -> None:
        """Commit ``(asset, last_sequence, state, revolutions)`` records in one transaction.

        All or none, with one fsync for them all (seeding a fleet, a group
        commit); the checks are those of `commit`.
        """
        rows = [make_row(*record) for record in records]
        with self._lock:
            conn = self._connection()
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    for row in rows:
                        if self._upsert(conn, row) is not None:
                            raise StoreError(
                                f"{self.path}: asset {row.asset!r}: sequence number "
                                f"{row.values[1]} is below the committed one: nothing stored"
                            )
                    conn.execute("COMMIT")
                except BaseException:
                    rollback(conn)
                    raise
            except (sqlite3.Error, StoreError) as exc:
                self._stored_parts.clear()
                if isinstance(exc, StoreError):
                    raise
                raise write_error(self.path, exc) from exc
            self._remember_written(rows)

    def delete(self, asset: str) -> bool:
        """Remove the record of ``asset`` and its parts; False if it had none."""

        def remove(conn: sqlite3.Connection) -> bool:
            conn.execute("DELETE FROM asset_part WHERE asset = ?", (asset,))
            return conn.execute("DELETE FROM asset_state WHERE asset = ?", (asset,)).rowcount > 0

        return self._transaction(asset, remove)

    def forget_state(self, asset: str) -> bool:
        """Drop the pipeline state (and its parts), keep sequence number and life revolutions.

        Works on a record that fails its checksum too (it is the remedy the
        error names): the stored position and count are kept as they are.
        """

        def forget(conn: sqlite3.Connection) -> bool:
            row = conn.execute(
                "SELECT last_sequence, revolutions FROM asset_state WHERE asset = ?", (asset,)
            ).fetchone()
            if row is None:
                return False
            checksum = record_checksum(asset, row[0], int(row[1]), None)
            conn.execute(
                "UPDATE asset_state SET state = NULL, sha256 = ?, updated_at = ? WHERE asset = ?",
                (checksum, time.time(), asset),
            )
            conn.execute("DELETE FROM asset_part WHERE asset = ?", (asset,))
            return True

        return self._transaction(asset, forget)

    def forget_sequence(self, asset: str) -> bool:
        """Forget the committed sequence number; keep the state, its parts and life revolutions.

        The record must pass its checksum first: re-signing a record that
        was changed outside gearwatch would make it look sound.
        """

        def forget(conn: sqlite3.Connection) -> bool:
            row = conn.execute(
                f"SELECT {_SELECT} FROM asset_state WHERE asset = ?", (asset,)
            ).fetchone()
            if row is None:
                return False
            _, last, text, checksum, revolutions, _ = row
            if record_checksum(asset, last, int(revolutions), text) != checksum:
                raise self._checksum_error(asset, "stored record")
            conn.execute(
                "UPDATE asset_state SET last_sequence = NULL, sha256 = ?, updated_at = ? "
                "WHERE asset = ?",
                (record_checksum(asset, None, int(revolutions), text), time.time(), asset),
            )
            return True

        with self._lock:
            return self._run(self._connection(), forget)

    def _transaction(self, asset: str, work: Callable[[sqlite3.Connection], bool]) -> bool:
        """Run ``work`` in one transaction on ``asset``'s rows; what is known of its parts goes."""
        with self._lock:
            conn = self._connection()
            self._stored_parts.pop(asset, None)
            done = self._run(conn, work)
        if done and self._file_lock is not None:
            with self._lock:
                self._stored_parts[asset] = {}
        return done

    def _run(self, conn: sqlite3.Connection, work: Callable[[sqlite3.Connection], bool]) -> bool:
        """``work`` in one transaction (under the lock); `StoreError` if SQLite fails."""
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                done = work(conn)
                conn.execute("COMMIT")
            except BaseException:
                rollback(conn)
                raise
        except sqlite3.Error as exc:
            raise write_error(self.path, exc) from exc
        return done

    def assets(self) -> list[str]:
        """Asset ids with a record, sorted."""
        return [row[0] for row in self._query("SELECT asset FROM asset_state ORDER BY asset")]

    def close(self) -> None:
        """Close the connection (a checkpoint folds the WAL back); idempotent."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            if self._file_lock is not None:
                self._file_lock.release()
                self._file_lock = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

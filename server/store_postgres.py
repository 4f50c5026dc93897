"""The state store on PostgreSQL, for several servers sharing one fleet, with fenced ownership.

`PostgresStateStore` implements `StateStore` as `SqliteStateStore` does (the
same records: `gearwatch.server.store_rows` encodes and checksums them, every
load verifies them) in a PostgreSQL database that several server replicas
share, so any replica can take an asset over and continue from its last
committed state.

*The epoch fence.* An asset has one owner at a time, the replica its stream
reaches. `acquire` bumps the asset's epoch in ``gearwatch_owner`` (reading the
row in the database, never from a cache) and remembers it; every later commit
of the asset's rows is written only while the stored epoch is still that one
(``INSERT … SELECT … FROM gearwatch_owner WHERE asset = $1 AND epoch = $2 FOR
SHARE … ON CONFLICT DO UPDATE … WHERE last_sequence <= $3``), else it raises
`OwnershipLostError` and writes nothing. So a replica that was frozen or cut
off, and wakes up to commit a batch, cannot undo what the new owner committed.
The share lock makes a commit and an `acquire` of the same asset take turns:
the new owner's load, after its `acquire`, sees every commit the old owner got
in before it. Advisory locks are not used for ownership: a frozen holder
would block the new owner for as long as it is frozen, where a session
frozen inside a commit is ended by PostgreSQL after
`IDLE_IN_TRANSACTION_S`.

An operator's change (`forget_state`, `forget_sequence`, `delete`) bumps the
epoch too, so the owner's next commit is refused and its stream ends: its
agent reconnects and the (new) owner loads what the operator left. Made
through the store that owns the asset (the server's own ``relearn``), the
owner keeps its ownership.

*Durability.* PostgreSQL's ``synchronous_commit`` (on by default) makes each
transaction durable before `commit` returns; commits of several assets share
one transaction (`gearwatch.server.group_commit`), as with SQLite.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self

import psycopg

from gearwatch.server import store_postgres_rows as row_changes
from gearwatch.server.frames import split_channel_key
from gearwatch.server.group_commit import GroupCommitter
from gearwatch.server.state import AssetState, RecordSummary
from gearwatch.server.store_api import AssetRecord, WriteStats
from gearwatch.server.store_file import StoreError
from gearwatch.server.store_postgres_fence import Epoch, OwnershipLostError
from gearwatch.server.store_postgres_rows import SELECT, checksum_error, read_parts, read_record
from gearwatch.server.store_postgres_schema import (
    IDLE_IN_TRANSACTION_S,
    SCHEMA_VERSION,
    connect,
    describe,
    write_error,
)
from gearwatch.server.store_rows import StoreRow, make_row, summarise_row

__all__ = [
    "ACQUIRE_WAIT_S",
    "GROUP_BYTES",
    "SCHEMA_VERSION",
    "Epoch",
    "OwnershipLostError",
    "PostgresStateStore",
]

ACQUIRE_WAIT_S = 2 * IDLE_IN_TRANSACTION_S
"""Seconds `acquire` waits for a commit of the old owner under way (``lock_timeout``).

A commit that is running ends in milliseconds; one whose process froze
inside it is ended by PostgreSQL after `IDLE_IN_TRANSACTION_S`. Twice that
covers both; beyond it `acquire` raises `StoreError` rather than hang a stream.
"""

GROUP_BYTES = 4 * 1024 * 1024
"""Bytes one group commit writes besides its leader's row (as `gearwatch.server.store`)."""

_Conn = psycopg.Connection[tuple[Any, ...]]

# One statement is fence and sequence guard: the row is written only while the
# owner row still carries the epoch this store acquired (share-locked until the
# transaction ends, so an acquire waits for it), and never moves backwards.
_UPSERT = """
INSERT INTO gearwatch_asset_state (asset, last_sequence, state, sha256, revolutions, updated_at)
SELECT %s, %s, %s, %s, %s, %s FROM gearwatch_owner
WHERE gearwatch_owner.asset = %s AND gearwatch_owner.epoch = %s
FOR SHARE OF gearwatch_owner
ON CONFLICT (asset) DO UPDATE SET
    last_sequence = excluded.last_sequence,
    state = excluded.state,
    sha256 = excluded.sha256,
    revolutions = excluded.revolutions,
    updated_at = excluded.updated_at
WHERE gearwatch_asset_state.last_sequence IS NULL
   OR excluded.last_sequence >= gearwatch_asset_state.last_sequence
"""

_PART_UPSERT = """
INSERT INTO gearwatch_asset_part (asset, path, body, sha256) VALUES (%s, %s, %s, %s)
ON CONFLICT (asset, path) DO UPDATE SET body = excluded.body, sha256 = excluded.sha256
"""

_ACQUIRE = """
INSERT INTO gearwatch_owner (asset, epoch) VALUES (%s, 1)
ON CONFLICT (asset) DO UPDATE SET epoch = gearwatch_owner.epoch + 1
RETURNING epoch
"""


class PostgresStateStore:
    """A `StateStore` in a PostgreSQL database, shared by server replicas, fenced by epoch.

    Parameters
    ----------
    url : str
        A libpq URL or conninfo (``postgresql://gearwatch@db.plant/gearwatch``);
        the password may come from ``PGPASSWORD`` or ``~/.pgpass``. The
        tables are created in a database that has none of them.
    group_bytes : int
        Bytes a group commit writes besides its leader's row (`GroupCommitter`).

    Raises
    ------
    StoreError
        If the database cannot be reached, holds a foreign or newer schema,
        or is damaged. The message names the database (never the password).

    Notes
    -----
    *Threads.* One session shared behind a lock, as `SqliteStateStore`: commits
    of many streams go through one group commit anyway. A session that drops
    (a database restart) is reopened at the next call; the epochs held stay
    valid, since they live in the database.

    *Owning.* A commit of an asset this store has not acquired acquires it
    first, so a server that never calls `acquire` is still fenced against a
    later owner; a store that lost an asset keeps refusing its commits until
    it calls `acquire` again (a new stream), never taking it back on its own.
    """

    def __init__(self, url: str, *, group_bytes: int = GROUP_BYTES) -> None:
        self.url = url
        self.where = describe(url)
        self._lock = threading.Lock()
        self._closed = False
        self._epochs: dict[str, Epoch] = {}
        self._written_bytes = 0
        self._last_parts: dict[str, dict[str, str]] = {}
        """sha256 by path of the parts this store last wrote per key: the group's weight
        estimate only, never what a commit writes (that reads the database)."""
        self._group: GroupCommitter[tuple[StoreRow, ...]] = GroupCommitter(
            self._write_group, weight=self._weight, max_weight=group_bytes
        )
        self._conn: _Conn | None = connect(url)

    # -- access ----------------------------------------------------------------

    def _connection(self) -> _Conn:
        """The session (reopened if it dropped); `StoreError` once closed."""
        if self._closed:
            raise StoreError(f"{self.where}: the state store is closed")
        if self._conn is None or self._conn.closed:
            self._conn = connect(self.url)
        return self._conn

    def _run(self, work: Callable[[_Conn], Any], *, read_only: bool = False) -> Any:
        """``work`` in one transaction under the lock; a psycopg error becomes `StoreError`."""
        with self._lock:
            conn = self._connection()
            try:
                with conn.transaction():
                    if read_only:  # one snapshot: a row and its parts as committed together
                        conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
                    return work(conn)
            except psycopg.Error as exc:
                raise write_error(self.where, exc) from exc

    # -- ownership -------------------------------------------------------------

    def acquire(self, asset: str) -> Epoch:
        """Become the asset's owner: bump its epoch in the database and hold the new one.

        Call at every stream open, before loading the asset: a commit of the
        previous owner still under way finishes first (or is cut off after
        `ACQUIRE_WAIT_S`), and every later one is refused.

        Raises
        ------
        StoreError
            If the database fails, or a frozen session holds the asset
            beyond `ACQUIRE_WAIT_S`.
        """
        owner = split_channel_key(asset)[0]

        def bump(conn: _Conn) -> Epoch:
            conn.execute(f"SET LOCAL lock_timeout = '{ACQUIRE_WAIT_S}s'")
            row = conn.execute(_ACQUIRE, (owner,)).fetchone()
            assert row is not None  # RETURNING of an upsert gives its row
            return Epoch(int(row[0]))

        try:
            epoch: Epoch = self._run(bump)
        except StoreError as exc:
            if isinstance(exc.__cause__, psycopg.errors.LockNotAvailable):
                raise StoreError(
                    f"{self.where}: asset {owner!r}: a commit of its previous owner held it for "
                    f"more than {ACQUIRE_WAIT_S} s (a frozen server?); not acquired, the stream "
                    "should retry"
                ) from exc
            raise
        with self._lock:
            self._epochs[owner] = epoch
        return epoch

    def epoch(self, asset: str) -> Epoch | None:
        """The epoch this store holds for ``asset`` (None if it never acquired it)."""
        with self._lock:
            return self._epochs.get(split_channel_key(asset)[0])

    def _acquire_new(self, bundles: Sequence[tuple[StoreRow, ...]]) -> None:
        """Acquire the assets of ``bundles`` this store never acquired, each committed at once.

        Committed before the group's transaction, so a group rolled back can
        never leave this store holding an epoch the database does not have.
        """
        with self._lock:
            owners = {split_channel_key(r.asset)[0] for rows in bundles for r in rows}
            new = sorted(owners - set(self._epochs))
        for owner in new:
            self.acquire(owner)

    def _bump_for_change(self, conn: _Conn, key: str) -> tuple[str, Epoch] | None:
        """An operator's change: bump the epoch, so the owner's next commit is refused.

        Returns the owner and the new epoch, for `_moved_along` to apply
        once the transaction has committed.
        """
        owner = split_channel_key(key)[0]
        row = conn.execute(
            "UPDATE gearwatch_owner SET epoch = epoch + 1 WHERE asset = %s RETURNING epoch",
            (owner,),
        ).fetchone()
        return None if row is None else (owner, Epoch(int(row[0])))

    def _moved_along(self, bumped: tuple[str, Epoch] | None) -> None:
        """After an operator's change made through this store: an owner stays the owner."""
        if bumped is None:
            return
        owner, epoch = bumped
        with self._lock:
            if self._epochs.get(owner) == epoch - 1:
                self._epochs[owner] = epoch

    # -- reading ---------------------------------------------------------------

    def load(self, asset: str) -> AssetRecord | None:
        """The record of ``asset`` as committed (row and parts of one snapshot), or None."""

        def read(conn: _Conn) -> tuple[tuple[Any, ...] | None, dict[str, str]]:
            row = conn.execute(
                f"SELECT {SELECT} FROM gearwatch_asset_state WHERE asset = %s",
                (asset,),
            ).fetchone()
            return row, read_parts(conn, asset).get(asset, {}) if row is not None else {}

        row, parts = self._run(read, read_only=True)
        return None if row is None else read_record(self.where, row, parts)

    def load_all(self) -> dict[str, AssetRecord]:
        """Every record, by asset id; `StoreError` naming every damaged one."""

        def read(conn: _Conn) -> tuple[list[tuple[Any, ...]], dict[str, dict[str, str]]]:
            rows = conn.execute(
                f"SELECT {SELECT} FROM gearwatch_asset_state ORDER BY asset"
            ).fetchall()
            return rows, read_parts(conn, None)

        rows, parts = self._run(read, read_only=True)
        records, problems = {}, []
        for row in rows:
            try:
                records[row[0]] = read_record(self.where, row, parts.get(row[0], {}))
            except StoreError as exc:
                problems.append(str(exc))
        if problems:
            raise StoreError("; ".join(problems))
        return records

    def load_summaries(self) -> dict[str, RecordSummary]:
        """Every row's summary by key, its checksum verified, its parts not read."""

        def read(conn: _Conn) -> list[tuple[Any, ...]]:
            rows: list[tuple[Any, ...]] = conn.execute(
                f"SELECT {SELECT} FROM gearwatch_asset_state ORDER BY asset"
            ).fetchall()
            return rows

        summaries, problems = {}, []
        for row in self._run(read, read_only=True):
            try:
                summaries[row[0]] = summarise_row(
                    self.where,
                    (*row[:4], int(row[4]), row[5]),
                    lambda asset: checksum_error(self.where, asset, "stored record"),
                )
            except StoreError as exc:
                problems.append(str(exc))
        if problems:
            raise StoreError("; ".join(problems))
        return summaries

    def assets(self) -> list[str]:
        """Keys with a record, sorted (channel keys included, as in the SQLite store)."""
        rows = self._run(
            lambda c: c.execute(
                "SELECT asset FROM gearwatch_asset_state ORDER BY asset"
            ).fetchall(),
            read_only=True,
        )
        return [row[0] for row in rows]

    # -- committing ------------------------------------------------------------

    def commit(self, asset: str, last_sequence: int, state: AssetState, revolutions: int) -> None:
        """Store state and sequence number in one durable transaction, fenced by the epoch.

        Raises
        ------
        OwnershipLostError
            If another store acquired the asset since this one did.
        StoreError
            If the state is not serialisable or of another asset, the
            sequence number is below the stored one, or the write fails. The
            previous record is then unchanged.
        """
        self._group.submit((make_row(asset, last_sequence, state, revolutions),))

    def commit_rows(self, records: Sequence[tuple[str, int, AssetState, int]]) -> None:
        """Commit ``(key, last_sequence, state, revolutions)`` rows of one asset, all or none."""
        self._group.submit(tuple(make_row(*record) for record in records))

    def _write_group(self, bundles: Sequence[tuple[StoreRow, ...]]) -> list[BaseException | None]:
        """One transaction for ``bundles``; each bundle in a savepoint, with its own error."""
        self._acquire_new(bundles)

        def write(conn: _Conn) -> list[BaseException | None]:
            return [self._write_bundle(conn, rows) for rows in bundles]

        written = self._written_bytes
        try:
            errors: list[BaseException | None] = list(self._run(write))
        except BaseException:
            self._written_bytes = written
            raise
        with self._lock:
            for rows, error in zip(bundles, errors, strict=True):
                for row in rows:
                    if error is None:
                        self._last_parts[row.asset] = {p: d for p, (_, d) in row.parts.items()}
        return errors

    def _weight(self, rows: tuple[StoreRow, ...]) -> int:
        """Bytes ``rows`` will write, estimated from the parts this store last wrote."""
        return sum(row.weight(self._last_parts.get(row.asset)) for row in rows)

    def _write_bundle(self, conn: _Conn, rows: tuple[StoreRow, ...]) -> StoreError | None:
        """Write ``rows`` in the open transaction: all, or none (the error).

        One row is refused before it writes anything; several go in a
        savepoint, so a refused one takes the others back with it.
        """
        written = self._written_bytes
        try:
            if len(rows) == 1:
                self._upsert(conn, rows[0])
            else:
                with conn.transaction():
                    for row in rows:
                        self._upsert(conn, row)
        except StoreError as exc:
            self._written_bytes = written
            return exc
        return None

    def _upsert(self, conn: _Conn, row: StoreRow) -> None:
        """Write one row and its changed parts, or raise why it may not be written."""
        owner = split_channel_key(row.asset)[0]
        epoch = self._epochs[owner]  # `_acquire_new` made sure of it; read under the lock
        if conn.execute(_UPSERT, (*row.values, owner, epoch)).rowcount == 0:
            raise self._refusal(conn, row, owner, epoch)
        stored: dict[str, str] = dict(
            conn.execute(
                "SELECT path, sha256 FROM gearwatch_asset_part WHERE asset = %s", (row.asset,)
            ).fetchall()
        )
        gone = [p for p in stored if p not in row.parts]
        if gone:
            conn.execute(
                "DELETE FROM gearwatch_asset_part WHERE asset = %s AND path = ANY(%s)",
                (row.asset, gone),
            )
        changed = [
            (row.asset, path, body, digest)
            for path, (body, digest) in row.parts.items()
            if stored.get(path) != digest
        ]
        if changed:
            conn.cursor().executemany(_PART_UPSERT, changed)
        self._written_bytes += len(row.values[2]) + sum(len(c[2]) for c in changed)

    def _refusal(self, conn: _Conn, row: StoreRow, owner: str, epoch: Epoch) -> StoreError:
        """Why the upsert wrote nothing: the fence (`OwnershipLostError`) or the sequence guard."""
        now = conn.execute(
            "SELECT epoch FROM gearwatch_owner WHERE asset = %s", (owner,)
        ).fetchone()
        if now is None or int(now[0]) != epoch:
            return OwnershipLostError(
                f"{self.where}: asset {owner!r}: ownership lost (this server holds epoch {epoch}, "
                f"the database {None if now is None else now[0]}): another server or an operator "
                "took the asset over; the batch was not stored",
                owner,
            )
        stored = conn.execute(
            "SELECT last_sequence FROM gearwatch_asset_state WHERE asset = %s", (row.asset,)
        ).fetchone()
        return StoreError(
            f"{self.where}: asset {row.asset!r}: sequence number {row.values[1]} is below "
            f"the committed {None if stored is None else stored[0]}: not stored"
        )

    def write_stats(self) -> WriteStats:
        """Transactions, records and state bytes `commit` has written so far."""
        group = self._group.stats()
        with self._lock:
            return WriteStats(group.transactions, group.items, self._written_bytes)

    # -- operator changes ------------------------------------------------------

    def delete(self, asset: str) -> bool:
        """Remove the record of ``asset`` and its parts (its epoch stays, and moves on)."""
        return self._changed(asset, row_changes.delete)

    def forget_state(self, asset: str) -> bool:
        """Drop the pipeline state (and parts), keep sequence and life revolutions.

        Works on a record that fails its checksum too (it is the remedy the
        error names).
        """
        return self._changed(asset, row_changes.forget_state)

    def forget_sequence(self, asset: str) -> bool:
        """Forget the committed sequence number; the record must pass its checksum first."""
        where = self.where
        return self._changed(asset, lambda conn, key: row_changes.forget_sequence(conn, where, key))

    def _changed(self, asset: str, change: Callable[[_Conn, str], bool]) -> bool:
        """An operator's change and its epoch bump in one transaction; an owner stays the owner."""

        def work(conn: _Conn) -> tuple[bool, tuple[str, Epoch] | None]:
            done = change(conn, asset)
            return done, self._bump_for_change(conn, asset) if done else None

        done, bumped = self._run(work)
        self._moved_along(bumped)
        return bool(done)

    # -- life ------------------------------------------------------------------

    def close(self) -> None:
        """Close the session; further calls raise `StoreError`. Idempotent."""
        with self._lock:
            self._closed = True
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

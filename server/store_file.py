"""The state store's file: its errors, its one-owner lock, its schema and how it is opened.

`gearwatch.server.store` reads and writes records; this module makes sure the
file it works on is a gearwatch store of a schema it knows (creating a blank
one, upgrading version 2 to 3) and refuses anything else untouched.
"""

from __future__ import annotations

import errno
import sqlite3
from pathlib import Path

from gearwatch.common.file_lock import ExclusiveFileLock, LockHeldError

__all__ = [
    "APPLICATION_ID",
    "COLUMNS",
    "SCHEMA_VERSION",
    "StateFileLock",
    "StoreError",
    "StoreFullError",
    "StoreLockedError",
    "check_path",
    "make_parent",
    "open_store_file",
    "rollback",
    "write_error",
]

APPLICATION_ID = 0x47574154
"""``PRAGMA application_id`` of a gearwatch store: ASCII ``GWAT``."""

SCHEMA_VERSION = 3
"""``PRAGMA user_version`` this code writes; a store with a higher one is refused.

Version 1 stored an untyped state without checksum or detector fingerprints:
its baselines cannot be verified, so such a file is refused (left untouched)
with the remedy: move it aside and start on a new file (every asset learns
anew; agents resend what they still hold). Version 3 packs long float lists
(`gearwatch.server.record_codec`); a version-2 file is upgraded in place, since
its plain JSON rows are valid version-3 rows, and an older gearwatch then
refuses the file rather than misread packed lists.
"""

_SCHEMA = """
CREATE TABLE asset_state (
    asset          TEXT PRIMARY KEY NOT NULL,
    last_sequence  INTEGER,
    state          TEXT,
    sha256         TEXT NOT NULL,
    revolutions    INTEGER NOT NULL,
    updated_at     REAL NOT NULL
)
"""

_PARTS_SCHEMA = """
CREATE TABLE asset_part (
    asset  TEXT NOT NULL,
    path   TEXT NOT NULL,
    body   TEXT NOT NULL,
    PRIMARY KEY (asset, path)
)
"""
"""The large values of each asset's record (`gearwatch.server.record_codec`).

A part is written only when it changes; the asset's row names the sha256 of
every part it uses, so the row's checksum covers them and a part changed on
disk is refused like a changed row.
"""

COLUMNS = ("asset", "last_sequence", "state", "sha256", "revolutions", "updated_at")
"""The columns of ``asset_state``, in order."""

_PART_COLUMNS = ("asset", "path", "body")
_BUSY_TIMEOUT_MS = 10_000


class StoreError(Exception):
    """The state store cannot be opened, read or written; the message says why."""


class StoreFullError(StoreError):
    """A write failed for want of space: the disk, or the store's own size cap, is full.

    Nothing of the write is stored (SQLite rolled it back) and the store
    stays usable: the same write succeeds once space is freed, so the server
    tells agents to retry (UNAVAILABLE with this message) rather than fail.
    ``reason`` is the ``reason`` label of ``gearwatch_store_errors_total``.
    """

    reason = "disk_full"


class StoreLockedError(StoreError):
    """Another process holds the state file's lock (another server); the message names it."""


class StateFileLock:
    """The server's one-owner lock on ``PATH.lock`` beside the state file (`ExclusiveFileLock`).

    Parameters
    ----------
    path : Path
        The state file; the lock file is beside it.

    Raises
    ------
    StoreError
        If another process holds it: the message names the file and the holder.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lock_path = path.with_name(path.name + ".lock")
        self._lock = ExclusiveFileLock(self.lock_path)

    def acquire(self) -> None:
        """Take the lock or raise `StoreError` naming the holder."""
        try:
            self._lock.acquire()
        except LockHeldError as exc:
            raise StoreLockedError(
                f"{self.path} is in use by {exc.holder} (another gearwatch server?)"
            ) from None
        except OSError as exc:
            raise StoreError(
                f"{self.path}: cannot open the lock file {self.lock_path}: {exc}"
            ) from exc

    def release(self) -> None:
        """Drop the lock; idempotent."""
        self._lock.release()


_SQLITE_FULL = 13
_NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT})


def write_error(path: Path, exc: sqlite3.Error | OSError) -> StoreError:
    """The `StoreError` for a failed write: `StoreFullError` if it failed for want of space.

    SQLite reports a full disk, a full quota and its own ``max_page_count``
    alike, as ``SQLITE_FULL`` ("database or disk is full").
    """
    full = (isinstance(exc, OSError) and exc.errno in _NO_SPACE) or (
        isinstance(exc, sqlite3.Error)
        and (getattr(exc, "sqlite_errorcode", 0) & 0xFF) == _SQLITE_FULL
    )
    if full:
        return StoreFullError(
            f"{path}: the state store's disk is full ({exc}): nothing of this write was "
            "stored; free space on that filesystem and the agents' retries go through"
        )
    return StoreError(f"{path}: {exc}")


def rollback(conn: sqlite3.Connection) -> None:
    """Roll back the open transaction, if SQLite has not already done so.

    After ``SQLITE_FULL`` (and some I/O errors) SQLite has rolled back by
    itself, and a ``ROLLBACK`` then raises "no transaction is active", which
    would hide the error that matters.
    """
    if conn.in_transaction:
        conn.execute("ROLLBACK")


def check_path(path: Path) -> None:
    """`StoreError` unless ``path`` is a regular file or missing."""
    if path.exists() and not path.is_file():
        raise StoreError(f"{path}: not a regular file")


def make_parent(path: Path) -> None:
    """Create the folder of ``path``; `StoreError` if that fails."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"{path}: cannot create its folder: {exc}") from exc


def open_store_file(path: Path, *, max_bytes: int | None = None) -> sqlite3.Connection:
    """Open (or create) the store file ``path``: schema checked, upgraded, WAL, FULL sync.

    ``max_bytes`` caps the database file (``PRAGMA max_page_count``): a write
    that would grow it further fails `StoreFullError`, as on a full disk.
    """
    check_path(path)
    make_parent(path)
    try:
        conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=10.0)
    except (OSError, sqlite3.Error) as exc:
        raise StoreError(f"{path}: cannot open the state store: {exc}") from exc
    try:
        _prepare(path, conn)
        if max_bytes is not None:
            page = int(conn.execute("PRAGMA page_size").fetchone()[0])
            conn.execute(f"PRAGMA max_page_count={max(1, int(max_bytes) // page)}")
    except BaseException:
        conn.close()
        raise
    return conn


def _prepare(path: Path, conn: sqlite3.Connection) -> None:
    """Check (or create) the schema first: nothing is written to a foreign file."""
    try:
        if _is_blank(conn):
            _create(path, conn)
        _check_schema(path, conn)
        _check_integrity(path, conn)
        _upgrade(path, conn)
        mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"{path}: cannot use WAL journal mode (got {mode!r})")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute(f"PRAGMA busy_timeout={_BUSY_TIMEOUT_MS}")
    except sqlite3.DatabaseError as exc:
        raise StoreError(
            f"{path}: damaged, or not a gearwatch state store: {exc}. The file was "
            "left untouched: restore it from a backup, or point the state path at a new file"
        ) from exc


def _header(conn: sqlite3.Connection) -> tuple[int, int, list[str]]:
    app_id = int(conn.execute("PRAGMA application_id").fetchone()[0])
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    names = [row[0] for row in conn.execute("SELECT name FROM sqlite_master ORDER BY name")]
    return app_id, version, names


def _is_blank(conn: sqlite3.Connection) -> bool:
    return _header(conn) == (0, 0, [])


def _create(path: Path, conn: sqlite3.Connection) -> None:
    conn.execute("BEGIN IMMEDIATE")
    try:
        if _is_blank(conn):  # another process may have won the race
            conn.execute(_SCHEMA)
            conn.execute(_PARTS_SCHEMA)
            conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        conn.execute("COMMIT")
    except BaseException:
        rollback(conn)
        raise


def _check_schema(path: Path, conn: sqlite3.Connection) -> None:
    app_id, version, names = _header(conn)
    if app_id != APPLICATION_ID:
        raise StoreError(
            f"{path}: not a gearwatch state store: an SQLite database of another "
            f"application (application_id {app_id:#x}, tables {names}); "
            "it was left untouched: point the state path at a new file"
        )
    if version > SCHEMA_VERSION:
        raise StoreError(
            f"{path}: state store schema version {version} is newer than this "
            f"gearwatch supports ({SCHEMA_VERSION}): upgrade gearwatch"
        )
    columns = tuple(row[1] for row in conn.execute("PRAGMA table_info(asset_state)"))
    if version == 1:
        raise StoreError(
            f"{path}: state store schema version 1, written by an earlier gearwatch: "
            "its records carry no checksum and no detector fingerprints, so its baselines "
            "cannot be verified. It was left untouched: move it aside and start the server "
            "on a new file (every asset learns anew; agents resend what they still hold)"
        )
    if version < 1 or columns != COLUMNS:
        raise StoreError(
            f"{path}: gearwatch state store is damaged: schema version {version}, "
            f"asset_state columns {list(columns)}"
        )
    parts = tuple(row[1] for row in conn.execute("PRAGMA table_info(asset_part)"))
    if version >= 3 and parts != _PART_COLUMNS:
        raise StoreError(
            f"{path}: gearwatch state store is damaged: schema version {version}, "
            f"asset_part columns {list(parts)}"
        )


def _upgrade(path: Path, conn: sqlite3.Connection) -> None:
    """Add the parts table to a version-2 file: its rows are valid version-3 rows."""
    if _header(conn)[1] >= SCHEMA_VERSION:
        return
    conn.execute("BEGIN IMMEDIATE")
    try:
        if _header(conn)[1] < SCHEMA_VERSION:  # another process may have done it
            conn.execute(_PARTS_SCHEMA)
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        conn.execute("COMMIT")
    except BaseException:
        rollback(conn)
        raise


def _check_integrity(path: Path, conn: sqlite3.Connection) -> None:
    problems = [row[0] for row in conn.execute("PRAGMA quick_check")]
    if problems != ["ok"]:
        raise StoreError(f"{path}: state store is damaged: {'; '.join(problems[:5])}")

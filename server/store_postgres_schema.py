"""The PostgreSQL state store's database: its tables, its schema version, how it is opened.

`gearwatch.server.store_postgres` reads and writes records; this module makes
sure the database it works on holds a gearwatch store of a schema it knows
(creating the tables in a database that has none of them) and refuses
anything else untouched, like `gearwatch.server.store_file` does for a file.

The tables carry a ``gearwatch_`` prefix, so the store can live in a database
that other applications use too (a plant's historian database, say).
"""

from __future__ import annotations

from typing import Any

import psycopg
from psycopg import conninfo, errors

from gearwatch.server.store_file import StoreError, StoreFullError

__all__ = [
    "APPLICATION",
    "COLUMNS",
    "CONNECT_TIMEOUT_S",
    "IDLE_IN_TRANSACTION_S",
    "SCHEMA_VERSION",
    "connect",
    "describe",
    "write_error",
]

APPLICATION = "gearwatch-state"
"""The ``application`` of the version row: a ``gearwatch_schema`` table without it is foreign."""

SCHEMA_VERSION = 1
"""The schema version this code writes; a database with another one is refused, never read.

Version 1: `COLUMNS` as the SQLite store's version 3 (records encoded by
`gearwatch.server.record_codec`, the same text and sha256), parts with their
sha256, and the ownership table of the epoch fence.
"""

COLUMNS = ("asset", "last_sequence", "state", "sha256", "revolutions", "updated_at")
"""The columns of ``gearwatch_asset_state``, in order (those of the SQLite store)."""

CONNECT_TIMEOUT_S = 10
"""Seconds to wait for the database at connection: a server start fails with the reason then."""

IDLE_IN_TRANSACTION_S = 5
"""Seconds a store session may sit in a transaction between statements before PostgreSQL ends it.

A commit sends its statements back to back, so only a frozen process
(SIGSTOP, a VM paused) waits that long; ending its session releases the
locks its commit holds, so the next owner's `acquire` waits at most this
long behind it (see `gearwatch.server.store_postgres.ACQUIRE_WAIT_S`).
"""

_TABLES = ("gearwatch_schema", "gearwatch_asset_state", "gearwatch_asset_part", "gearwatch_owner")

_CREATE = (
    """
    CREATE TABLE gearwatch_schema (
        application TEXT PRIMARY KEY,
        version     INTEGER NOT NULL
    )
    """,
    """
    CREATE TABLE gearwatch_asset_state (
        asset          TEXT PRIMARY KEY,
        last_sequence  BIGINT,
        state          TEXT,
        sha256         TEXT NOT NULL,
        revolutions    BIGINT NOT NULL,
        updated_at     DOUBLE PRECISION NOT NULL
    )
    """,
    """
    CREATE TABLE gearwatch_asset_part (
        asset   TEXT NOT NULL,
        path    TEXT NOT NULL,
        body    TEXT NOT NULL,
        sha256  TEXT NOT NULL,
        PRIMARY KEY (asset, path)
    )
    """,
    """
    CREATE TABLE gearwatch_owner (
        asset  TEXT PRIMARY KEY,
        epoch  BIGINT NOT NULL
    )
    """,
)
"""The tables. ``gearwatch_owner`` holds each asset's epoch (by asset, not channel key).

A part's ``sha256`` column tells a commit which parts the database already
holds without reading their bodies; a load still checks every body against
the sha256 its row names, so the column is never trusted for integrity.
"""

_SCHEMA_LOCK = 0x47574154
"""Advisory lock id (``GWAT``) held while creating the tables, so two replicas starting
at once do not both create them. Only schema creation uses it, never ownership."""


def describe(url: str) -> str:
    """``url`` without its password, for messages and logs."""
    try:
        params = conninfo.conninfo_to_dict(url)
    except psycopg.ProgrammingError:
        return "postgresql://(unreadable URL)"
    host = params.get("host", "")
    port = f":{params['port']}" if params.get("port") else ""
    user = f"{params['user']}@" if params.get("user") else ""
    return f"postgresql://{user}{host}{port}/{params.get('dbname', '')}"


def write_error(where: str, exc: psycopg.Error) -> StoreError:
    """The `StoreError` of a failed write: `StoreFullError` when the database is out of space.

    ``disk_full`` (53100) and ``out_of_memory``-class errors of the server
    side leave the database usable once space is freed, like SQLite's full
    disk, so the server asks agents to retry.
    """
    if isinstance(exc, errors.DiskFull):
        return StoreFullError(f"{where}: the database is out of disk space: {exc}")
    return StoreError(f"{where}: {exc}".strip())


def connect(url: str) -> psycopg.Connection[tuple[Any, ...]]:
    """A session on ``url`` whose schema is checked (the tables created if there are none).

    Raises
    ------
    StoreError
        If the database cannot be reached, or holds a foreign or newer
        ``gearwatch_schema``, or some gearwatch tables but not the others.
    """
    where = describe(url)
    try:
        conn = psycopg.connect(
            url,
            connect_timeout=CONNECT_TIMEOUT_S,
            application_name="gearwatch",
            options=f"-c idle_in_transaction_session_timeout={IDLE_IN_TRANSACTION_S * 1000}",
        )
    except psycopg.Error as exc:
        raise StoreError(f"{where}: cannot connect to the state database: {exc}") from exc
    try:
        with conn.transaction():
            _prepare(where, conn)
    except BaseException as exc:
        conn.close()
        if isinstance(exc, psycopg.Error):
            raise StoreError(f"{where}: {exc}") from exc
        raise
    return conn


def _present(conn: psycopg.Connection[tuple[Any, ...]]) -> set[str]:
    rows = conn.execute(
        "SELECT t FROM unnest(%s::text[]) AS t WHERE to_regclass(t) IS NOT NULL", (list(_TABLES),)
    ).fetchall()
    return {row[0] for row in rows}


def _prepare(where: str, conn: psycopg.Connection[tuple[Any, ...]]) -> None:
    """Check the schema, creating every table in a database that holds none of them."""
    conn.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
    present = _present(conn)
    if not present:
        for statement in _CREATE:
            conn.execute(statement)
        conn.execute(
            "INSERT INTO gearwatch_schema (application, version) VALUES (%s, %s)",
            (APPLICATION, SCHEMA_VERSION),
        )
        return
    if "gearwatch_schema" not in present:
        raise StoreError(
            f"{where}: the database has tables named {sorted(present)} but no gearwatch_schema: "
            "not a gearwatch store (left untouched); use another database or schema"
        )
    _check_version(where, conn)
    missing = sorted(set(_TABLES) - present)
    if missing:
        raise StoreError(f"{where}: the gearwatch store is damaged: tables {missing} are missing")


def _check_version(where: str, conn: psycopg.Connection[tuple[Any, ...]]) -> None:
    try:
        rows = conn.execute(
            "SELECT application, version FROM gearwatch_schema ORDER BY application"
        ).fetchall()
    except psycopg.errors.UndefinedColumn:
        raise StoreError(
            f"{where}: gearwatch_schema is not a gearwatch version table: not a gearwatch "
            "store (left untouched)"
        ) from None
    versions = [int(v) for a, v in rows if a == APPLICATION]
    if not versions:
        raise StoreError(
            f"{where}: gearwatch_schema names no {APPLICATION!r} version (found {rows!r}): "
            "not a gearwatch store (left untouched)"
        )
    if versions[0] > SCHEMA_VERSION:
        raise StoreError(
            f"{where}: the state database has schema version {versions[0]}, newer than the "
            f"{SCHEMA_VERSION} this gearwatch knows: upgrade gearwatch (the database is left "
            "untouched)"
        )
    if versions[0] < SCHEMA_VERSION:
        raise StoreError(
            f"{where}: the state database has schema version {versions[0]}, older than "
            f"{SCHEMA_VERSION}, and no upgrade exists: left untouched"
        )

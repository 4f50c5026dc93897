"""The PostgreSQL store's rows: reading records back verified, and the operator's changes.

`gearwatch.server.store_postgres` owns the session, the fence and the group
commit; these functions run inside one of its transactions on a session it
hands them. A record is read and checked exactly as the SQLite store checks
its own (`gearwatch.server.store_rows.record_checksum`, then
`gearwatch.server.record_codec.decode_record`, which checks every part).
"""

from __future__ import annotations

import time
from typing import Any

import psycopg

from gearwatch.server.record_codec import PartChecksumError, decode_record, part_digests
from gearwatch.server.state import StateRecordError
from gearwatch.server.store_api import AssetRecord
from gearwatch.server.store_file import StoreError
from gearwatch.server.store_postgres_schema import COLUMNS
from gearwatch.server.store_rows import record_checksum

__all__ = [
    "SELECT",
    "checksum_error",
    "delete",
    "forget_sequence",
    "forget_state",
    "read_parts",
    "read_record",
]

Conn = psycopg.Connection[tuple[Any, ...]]

SELECT = ", ".join(COLUMNS)
"""The record's columns, in the order `read_record` takes them."""


def checksum_error(where: str, asset: str, what: str) -> StoreError:
    """The error of a record or part that fails its sha256, with the remedy."""
    return StoreError(
        f"{where}: asset {asset!r}: {what} fails its sha256 checksum: it was changed outside "
        "gearwatch or damaged, and is not used. Restore the database from a backup, or "
        f"forget the asset's baseline: gearwatch relearn {asset} --state URL"
    )


def read_record(where: str, row: tuple[Any, ...], parts: dict[str, str]) -> AssetRecord:
    """The record of one row and its parts' texts by path, every checksum and the state verified."""
    asset, last_sequence, text, checksum, revolutions, updated_at = row
    if record_checksum(asset, last_sequence, int(revolutions), text) != checksum:
        raise checksum_error(where, asset, "stored record")
    state = None
    if text is not None:
        try:
            state = decode_record(asset, text, parts, part_digests(parts))
        except PartChecksumError as exc:
            raise checksum_error(where, asset, str(exc).split(": ", 1)[-1]) from None
        except StateRecordError as exc:
            raise StoreError(f"{where}: {exc}") from exc
    return AssetRecord(asset, last_sequence, state, int(revolutions), float(updated_at))


def read_parts(conn: Conn, asset: str | None) -> dict[str, dict[str, str]]:
    """Stored parts' texts by key and path (of one key, or of all)."""
    where, params = ("WHERE asset = %s", (asset,)) if asset is not None else ("", ())
    out: dict[str, dict[str, str]] = {}
    sql = f"SELECT asset, path, body FROM gearwatch_asset_part {where}"
    for owner, path, body in conn.execute(sql, params).fetchall():
        out.setdefault(owner, {})[path] = body
    return out


def delete(conn: Conn, asset: str) -> bool:
    """Remove the record of ``asset`` and its parts; False if it had none."""
    conn.execute("DELETE FROM gearwatch_asset_part WHERE asset = %s", (asset,))
    removed = conn.execute("DELETE FROM gearwatch_asset_state WHERE asset = %s", (asset,))
    return removed.rowcount > 0


def forget_state(conn: Conn, asset: str) -> bool:
    """Drop the state and its parts, keep sequence and life revolutions (even if damaged)."""
    row = conn.execute(
        "SELECT last_sequence, revolutions FROM gearwatch_asset_state WHERE asset = %s FOR UPDATE",
        (asset,),
    ).fetchone()
    if row is None:
        return False
    conn.execute(
        "UPDATE gearwatch_asset_state SET state = NULL, sha256 = %s, updated_at = %s "
        "WHERE asset = %s",
        (record_checksum(asset, row[0], int(row[1]), None), time.time(), asset),
    )
    conn.execute("DELETE FROM gearwatch_asset_part WHERE asset = %s", (asset,))
    return True


def forget_sequence(conn: Conn, where: str, asset: str) -> bool:
    """Forget the committed sequence number, once the record passes its checksum.

    Re-signing a record changed outside gearwatch would make it look sound,
    so a damaged one raises `StoreError` (the remedy is `forget_state`).
    """
    row = conn.execute(
        f"SELECT {SELECT} FROM gearwatch_asset_state WHERE asset = %s FOR UPDATE",
        (asset,),
    ).fetchone()
    if row is None:
        return False
    _, last, text, checksum, revolutions, _ = row
    if record_checksum(asset, last, int(revolutions), text) != checksum:
        raise checksum_error(where, asset, "stored record")
    conn.execute(
        "UPDATE gearwatch_asset_state SET last_sequence = NULL, sha256 = %s, updated_at = %s "
        "WHERE asset = %s",
        (record_checksum(asset, None, int(revolutions), text), time.time(), asset),
    )
    return True

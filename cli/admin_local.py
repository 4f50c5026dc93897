"""The ``--state`` paths of the operator commands: a stopped server's file, or the shared database.

``--state PATH`` works on the state file directly, with the server stopped:
``relearn --state`` takes the file's lock, so it is refused while a server
holds it, while ``status --state`` only reads and works either way.
``--state postgresql://…`` names the database server replicas share
(docs/scale-out.md): ``status`` reads the whole fleet's table, and
``relearn`` forgets the asset there while the replicas run (no lock: the
forget bumps the asset's ownership epoch, so the replica streaming it has its
next commit refused and ends the stream). A ``--state`` relearn is recorded
as the local user in the audit trail `audit_file` names. The commands and
their ``--server`` paths are `gearwatch.cli.admin`'s.
"""

from __future__ import annotations

import argparse
import getpass
import socket
import sys
from contextlib import closing
from pathlib import Path

from gearwatch.cli import status_view
from gearwatch.cli.admin_confirm import confirm, no_asset
from gearwatch.server.audit import (
    RECORDS_PER_ASSET,
    Action,
    AuditStore,
    Outcome,
    audit_path_for,
    resolve_history,
)
from gearwatch.server.config import DEFAULT_AUDIT_FILE
from gearwatch.server.frames import split_channel_key
from gearwatch.server.store import StoreError, StoreLockedError
from gearwatch.server.store_api import StateStore
from gearwatch.server.store_select import describe_spec, is_database_url, open_store, state_spec

__all__ = ["audit_file", "history_stopped", "relearn_stopped", "spec", "stored_status"]


def spec(args: argparse.Namespace) -> str | Path:
    """``--state`` as the store takes it: a URL kept whole, a path made absolute."""
    return state_spec(args.state, Path.cwd())


def audit_file(args: argparse.Namespace) -> Path:
    """The audit trail of a ``--state`` action (as `StateConfig.audit_file` chooses it)."""
    if args.audit is not None:
        return Path(args.audit)
    where = spec(args)
    return Path.cwd() / DEFAULT_AUDIT_FILE if isinstance(where, str) else audit_path_for(where)


def stored_status(args: argparse.Namespace) -> list[status_view.AssetRow]:
    """The status rows of every asset in the ``--state`` store (read only, no lock taken).

    Raises
    ------
    StoreError
        If the store cannot be opened or a record cannot be read.
    """
    with closing(open_store(spec(args), exclusive=False)) as store:
        return status_view.from_records(store.load_all().values())


def history_stopped(
    args: argparse.Namespace, asset: str
) -> tuple[list[status_view.HistoryRow], int]:
    """The trail from the audit file of a ``--state`` store (`audit_file`).

    Raises
    ------
    StoreError, gearwatch.server.audit.AuditError
        If the store or the audit file cannot be read.
    """
    with closing(open_store(spec(args), exclusive=False)) as store:
        records = store.load_all().values()
        row = next((r for r in status_view.from_records(records) if r.asset == asset), None)
    path = audit_file(args)
    if not path.exists():
        return [], RECORDS_PER_ASSET
    with AuditStore(path, readonly=True) as audit:
        entries = resolve_history(audit.records(asset), status_view.snapshots(row))
    return status_view.history_from_entries(entries), RECORDS_PER_ASSET


def _local_identity() -> str:
    return f"{getpass.getuser()}@{socket.gethostname()} (gearwatch relearn --state)"


def _forget_every_channel(store: StateStore, asset: str) -> bool:
    """Forget the state of every channel of ``asset``; whether it had any.

    The other channels' rows (``ASSET#CHANNEL``) go first and the asset's own
    row, which carries its position, last, as the server's relearn does.
    """
    channels = [k for k in store.assets() if k != asset and split_channel_key(k)[0] == asset]
    for key in channels:
        store.forget_state(key)
    return store.forget_state(asset) or bool(channels)


def relearn_stopped(args: argparse.Namespace) -> int:
    """Forget the asset in the state store, recorded in the audit trail (`audit_file`).

    An SQLite file is changed under its lock (refused while a server holds
    it); a shared database while the replicas run: the forget bumps the
    asset's epoch, so its owner's next commit is refused, its stream ends and
    its agent reconnects to a replica that loads the forgotten state.
    """
    target = spec(args)
    where = describe_spec(target)
    try:
        store = open_store(target, exclusive=True)
    except StoreError as exc:
        return _relearn_failed(args, exc)
    try:
        then = "With --state no baseline is kept: this cannot be undone."
        status = _forget_confirmed(args, store, where, then)
    except StoreError as exc:
        return _relearn_failed(args, exc)
    finally:
        store.close()
    if status is not None:
        return status
    if is_database_url(target):
        print(
            f"{args.asset}: baseline forgotten in {where}; the server streaming it stops and its "
            "agent reconnects: it learns anew from its next revolutions"
        )
    else:
        print(f"{args.asset}: baseline forgotten; it learns anew when the server starts")
    return 0


def _relearn_failed(args: argparse.Namespace, exc: StoreError) -> int:
    print(f"gearwatch relearn: error: {exc}", file=sys.stderr)
    if isinstance(exc, StoreLockedError):
        print(
            f"gearwatch relearn: with the server running: gearwatch relearn {args.asset} "
            "--server HOST:PORT",
            file=sys.stderr,
        )
    return 2


def _forget_confirmed(
    args: argparse.Namespace, store: StateStore, where: str, then: str
) -> int | None:
    """Show, confirm, audit and forget; None once done, else the exit status."""
    try:
        rows = status_view.from_records(store.load_all().values())
    except StoreError as exc:  # a damaged record: the relearn is its remedy
        rows = [status_view.AssetRow(args.asset, None, 0, None)]
        then = f"Its stored state cannot be read ({exc}).\n{then}"
    row = next((r for r in rows if r.asset == args.asset), None)
    if row is None:
        return no_asset("relearn", where, args.asset)
    if not args.yes and not confirm("Relearn forgets", row, then):
        return 1
    shared = is_database_url(spec(args))
    with AuditStore(audit_file(args)) as audit:
        record = audit.begin(
            args.asset, Action.RELEARN, _local_identity(), status_view.snapshots(row)
        )
        forgotten = _forget_every_channel(store, args.asset)
        audit.finish(
            record,
            Outcome.DONE,
            f"shared database {where}" if shared else "state file of a stopped server",
        )
    if not forgotten:
        return no_asset("relearn", where, args.asset)
    return None

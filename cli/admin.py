"""``gearwatch relearn``, ``gearwatch import-baseline`` and ``gearwatch status``: operator commands.

With the server running, both talk to its Admin service (``--server``, the
default): a running server holds each asset's state in memory, so a re-learn
must go through it. With the server stopped, ``--state PATH`` works on the
state file directly: ``relearn --state`` takes the file's lock, so it is
refused while a server holds it (use ``--server``), while ``status --state``
only reads and works either way. ``--state postgresql://…`` names the
database that server replicas share (docs/scale-out.md): ``status`` reads the
whole fleet's table, and ``relearn`` forgets the asset there while the
replicas run (no lock: the forget bumps the asset's ownership epoch, so the
replica streaming it has its next commit refused and ends the stream, and the
agent reconnects to a replica that loads the forgotten state).
``relearn --state`` is also the remedy when the server refuses to start
because a detector's parameters changed or an asset's stored record fails
its checksum. ``status`` prints the same fields either way, per asset:
the last committed sequence number, the revolutions applied over the asset's
life, and each detector's phase, learning progress, S_d and C_dd
(``--json`` for scripts; `gearwatch.cli.status_view`).

``import-baseline ASSET FILE`` commissions an asset on a known-good recording:
FILE is what ``gearwatch replay --baseline-out`` wrote, checked here first
(checksum, version) and then by the running server, which refuses it, changing
nothing, if it does not fit the asset's detectors (plugin, parameters,
threshold policy, learning length) or revolution length, naming what differs.
Accepted, it is committed to the state file and the asset monitors from its
next revolution, without learning. The asset must be served and have
committed a frame (start its agent first); the file travels in one message,
within the server's ``grpc.max_message_bytes`` (16 MiB by default).

*Confirmation.* ``relearn``, ``relearn --undo`` and ``reset-numbering`` show
what they will forget (each detector's phase, S_d and C_dd; a flagged asset
loudly, as its fault would become the baseline) and ask on a terminal; a
flagged asset must be confirmed by typing its id. ``--yes`` skips the
question; without a terminal and without ``--yes`` they refuse (exit 2)
rather than wait on stdin.

*Audit and undo.* The server records every relearn, import, undo and
numbering reset (who, when, S_d before and after: ``status --history
ASSET``; a ``--state`` relearn is recorded as the local user, in the audit
file beside an SQLite state file, or for a database in ``--audit FILE``,
by default ``gearwatch-audit.sqlite`` in the current directory: each replica
and each operator's machine keeps its own trail of what it did). A relearn
or import keeps the learned baseline it replaced: ``relearn --undo ASSET``
restores it, once, while it is kept.

``reset-numbering ASSET`` forgets the asset's committed position (after its
agent's numbering restarted, or reached the top of the range): the next
frame of any number is accepted; the baseline is kept.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import grpc

from gearwatch.agent.credentials import add_security_arguments, open_channel, security_from_args
from gearwatch.cli import status_view
from gearwatch.cli.admin_confirm import confirm, no_asset, refuse_without_terminal
from gearwatch.cli.admin_local import history_stopped, relearn_stopped, stored_status
from gearwatch.common.config_file import ConfigError
from gearwatch.server.audit import AuditError
from gearwatch.server.baseline import Baseline, BaselineError, decode_baseline
from gearwatch.server.config import DEFAULT_AUDIT_FILE
from gearwatch.server.store import StoreError
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

__all__ = ["register"]

_DEADLINE = 10.0
_IMPORT_DEADLINE = 60.0
"""An import restores and commits a whole baseline (megabytes of state) before it answers."""


def register(subparsers: Any) -> None:
    """Add ``relearn`` and ``status`` to the ``gearwatch`` parser."""
    rp = subparsers.add_parser(
        "relearn",
        help="learn an asset's baseline anew (after a repair)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rp.add_argument("asset", metavar="ASSET")
    rp.add_argument(
        "--undo",
        action="store_true",
        help="restore the baseline the last relearn or import replaced (running server only)",
    )
    _yes(rp)
    _target(rp)
    rp.set_defaults(func=_relearn)
    np_ = subparsers.add_parser(
        "reset-numbering",
        help="forget an asset's committed sequence position (its baseline is kept)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    np_.add_argument("asset", metavar="ASSET")
    _yes(np_)
    _server_target(np_)
    np_.set_defaults(func=_reset_numbering)
    ip = subparsers.add_parser(
        "import-baseline",
        help="commission an asset on a baseline file (from replay --baseline-out)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ip.add_argument("asset", metavar="ASSET")
    ip.add_argument(
        "file", type=Path, metavar="FILE", help="written by gearwatch replay --baseline-out"
    )
    _server_target(ip)
    ip.set_defaults(func=_import_baseline)
    sp = subparsers.add_parser(
        "status",
        help="per asset: sequence, revolutions, phases",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _target(sp)
    sp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sp.add_argument(
        "--history",
        metavar="ASSET",
        help="print ASSET's audit trail: relearns, imports, undos, numbering resets",
    )
    sp.set_defaults(func=_status)


_SERVER_HELP = "a running server's gRPC address (default 127.0.0.1:50051)"


def _yes(p: argparse.ArgumentParser) -> None:
    p.add_argument("--yes", "-y", action="store_true", help="do not ask for confirmation (scripts)")


def _target(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--server", default="127.0.0.1:50051", metavar="HOST:PORT", help=_SERVER_HELP
    )
    group.add_argument(
        "--state",
        metavar="PATH|URL",
        help="the state file of a stopped server, or the postgresql:// database replicas share",
    )
    p.add_argument(
        "--audit",
        type=Path,
        metavar="FILE",
        help=f"with --state: the audit trail file (default: beside an SQLite file; "
        f"{DEFAULT_AUDIT_FILE} in the current directory for a database)",
    )
    add_security_arguments(p)


def _server_target(p: argparse.ArgumentParser) -> None:
    """``--server`` and the security options, for a command only a running server can serve."""
    p.add_argument("--server", default="127.0.0.1:50051", metavar="HOST:PORT", help=_SERVER_HELP)
    add_security_arguments(p)


def _stub(args: argparse.Namespace) -> tuple[grpc.Channel, ingest_pb2_grpc.AdminStub]:
    try:
        security = security_from_args(args)
    except ConfigError as exc:
        print(f"gearwatch: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    channel = open_channel(args.server, security, [])
    return channel, ingest_pb2_grpc.AdminStub(channel)  # type: ignore[no-untyped-call]


def _rpc_error(what: str, address: str, exc: grpc.RpcError) -> int:
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else str(exc)
    print(f"gearwatch {what}: {address}: {getattr(code, 'name', code)}: {details}", file=sys.stderr)
    return 1


def _server_row(stub: ingest_pb2_grpc.AdminStub, asset: str) -> status_view.AssetRow | None:
    reply = stub.Status(ingest_pb2.StatusRequest(), timeout=_DEADLINE)
    return next((r for r in status_view.from_reply(reply) if r.asset == asset), None)


def _confirmed_on_server(
    command: str, args: argparse.Namespace, stub: ingest_pb2_grpc.AdminStub, what: str, then: str
) -> int | None:
    """None to go ahead; else the exit status (declined 1, unknown asset 1)."""
    if args.yes:
        return None
    row = _server_row(stub, args.asset)
    if row is None:
        return no_asset(command, args.server, args.asset)
    return None if confirm(what, row, then) else 1


_RELEARN_THEN = (
    "A relearn forgets this baseline; every detector learns anew from the next revolutions.\n"
    "`gearwatch relearn --undo {asset}` restores it while the server keeps it."
)


def _relearn(args: argparse.Namespace) -> int:
    command = "relearn --undo" if args.undo else "relearn"
    refused = refuse_without_terminal(command, args)
    if refused is not None:
        return refused
    if args.undo:
        return _undo(args)
    if args.state is not None:
        return relearn_stopped(args)
    channel, stub = _stub(args)
    with channel:
        try:
            then = _RELEARN_THEN.format(asset=args.asset)
            status = _confirmed_on_server("relearn", args, stub, "Relearn forgets", then)
            if status is not None:
                return status
            stub.Relearn(ingest_pb2.RelearnRequest(asset=args.asset), timeout=_DEADLINE)
        except grpc.RpcError as exc:
            return _rpc_error("relearn", args.server, exc)
    print(f"{args.asset}: re-learning from the next revolution")
    return 0


def _undo(args: argparse.Namespace) -> int:
    """Restore the kept baseline through the running server."""
    if args.state is not None:
        print(
            "gearwatch relearn --undo: needs the running server (--server): it restores the "
            "kept baseline as an import does",
            file=sys.stderr,
        )
        return 2
    channel, stub = _stub(args)
    with channel:
        try:
            then = "The undo replaces it by the baseline the last relearn or import replaced."
            status = _confirmed_on_server("relearn --undo", args, stub, "An undo replaces", then)
            if status is not None:
                return status
            reply = stub.UndoRelearn(
                ingest_pb2.UndoRelearnRequest(asset=args.asset), timeout=_IMPORT_DEADLINE
            )
        except grpc.RpcError as exc:
            return _rpc_error("relearn --undo", args.server, exc)
    print(
        f"{args.asset}: baseline replaced by audit record {reply.undone_record} restored; "
        f"monitoring from the next revolution with {', '.join(reply.detectors)}"
    )
    return 0


def _reset_numbering(args: argparse.Namespace) -> int:
    refused = refuse_without_terminal("reset-numbering", args)
    if refused is not None:
        return refused
    channel, stub = _stub(args)
    with channel:
        try:
            if not args.yes:
                row = _server_row(stub, args.asset)
                if row is None:
                    return no_asset("reset-numbering", args.server, args.asset)
                position = "-" if row.committed_sequence is None else row.committed_sequence
                then = (
                    f"A numbering reset forgets its committed sequence ({position}); the "
                    "baseline is kept.\nThe agent's next frame of any number is accepted: "
                    "frames resent under old numbers would be applied again."
                )
                if not confirm("A numbering reset changes", row, then):
                    return 1
            reply = stub.ResetNumbering(
                ingest_pb2.ResetNumberingRequest(asset=args.asset), timeout=_DEADLINE
            )
        except grpc.RpcError as exc:
            return _rpc_error("reset-numbering", args.server, exc)
    was = f"sequence {reply.previous_sequence}" if reply.had_committed else "nothing committed"
    print(f"{args.asset}: numbering reset (was {was}); the next frame of any number is accepted")
    return 0


def _read_baseline(path: Path) -> tuple[bytes, Baseline]:
    """The file's exact bytes (what the server checks again) and the baseline they hold."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BaselineError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return data, decode_baseline(data, str(path))


def _import_refused(args: argparse.Namespace, size: int, exc: grpc.RpcError) -> int:
    """Say why the server refused the file; the asset's state is unchanged in every such case."""
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else str(exc)
    prefix = f"gearwatch import-baseline: {args.file}"
    if code is grpc.StatusCode.RESOURCE_EXHAUSTED:
        print(
            f"{prefix}: {size} bytes is more than {args.server} accepts in one message "
            f"({details}): raise grpc.max_message_bytes in the server's configuration",
            file=sys.stderr,
        )
    elif code in (
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.FAILED_PRECONDITION,
    ):
        print(f"{prefix}: refused by {args.server}: {details}", file=sys.stderr)
    else:
        return _rpc_error(f"import-baseline {args.file}", args.server, exc)
    print(f"{prefix}: asset {args.asset!r} is unchanged", file=sys.stderr)
    return 1


def _import_baseline(args: argparse.Namespace) -> int:
    """Check the file, send it whole, and say which detectors monitor with it."""
    try:
        data, baseline = _read_baseline(args.file)
    except BaselineError as exc:
        print(f"gearwatch import-baseline: error: {exc}", file=sys.stderr)
        return 2
    request = ingest_pb2.ImportBaselineRequest(asset=args.asset, baseline=data)
    channel, stub = _stub(args)
    with channel:
        try:
            reply = stub.ImportBaseline(request, timeout=_IMPORT_DEADLINE)
        except grpc.RpcError as exc:
            return _import_refused(args, len(data), exc)
    print(
        f"{args.asset}: baseline {args.file} imported ({baseline.describe()}); monitoring from "
        f"the next revolution with {', '.join(reply.detectors)}"
    )
    ignored = [d for d in baseline.detectors if d not in reply.detectors]
    if ignored:
        print(f"{args.asset}: not in its pipeline, ignored: {', '.join(ignored)}")
    return 0


def _status(args: argparse.Namespace) -> int:
    """Print the rows of `gearwatch.cli.status_view`, from the state file or the server."""
    if args.history is not None:
        return _history(args)
    if args.state is not None:
        try:
            rows = stored_status(args)
        except StoreError as exc:
            print(f"gearwatch status: error: {exc}", file=sys.stderr)
            return 2
    else:
        channel, stub = _stub(args)
        with channel:
            try:
                reply = stub.Status(ingest_pb2.StatusRequest(), timeout=_DEADLINE)
            except grpc.RpcError as exc:
                return _rpc_error("status", args.server, exc)
        rows = status_view.from_reply(reply)
    (status_view.print_json if args.json else status_view.print_table)(rows, sys.stdout)
    return 0


def _history(args: argparse.Namespace) -> int:
    """``status --history ASSET``: the asset's audit trail, from the server or the audit file."""
    if args.state is not None:
        try:
            rows, kept = history_stopped(args, args.history)
        except (StoreError, AuditError) as exc:
            print(f"gearwatch status --history: error: {exc}", file=sys.stderr)
            return 2
    else:
        channel, stub = _stub(args)
        with channel:
            try:
                reply = stub.History(
                    ingest_pb2.HistoryRequest(asset=args.history), timeout=_DEADLINE
                )
            except grpc.RpcError as exc:
                return _rpc_error("status --history", args.server, exc)
        rows, kept = status_view.history_from_reply(reply), reply.kept_per_asset
    if args.json:
        status_view.print_history_json(rows, sys.stdout)
    else:
        status_view.print_history(args.history, rows, kept, sys.stdout)
    return 0

"""``gearwatch relearn``, ``gearwatch import-baseline`` and ``gearwatch status``: operator commands.

With the server running, both talk to its Admin service (``--server``, the
default): a running server holds each asset's state in memory, so a re-learn
must go through it. With the server stopped, ``--state PATH`` works on the
state file directly: ``relearn --state`` takes the file's lock, so it is
refused while a server holds it (use ``--server``), while ``status --state``
only reads and works either way. ``relearn --state`` is also the remedy when
the server refuses to start because a detector's parameters changed or an
asset's stored record fails its checksum. ``status`` prints the same fields either way, per asset:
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
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import grpc

from gearwatch.agent.credentials import add_security_arguments, open_channel, security_from_args
from gearwatch.cli import status_view
from gearwatch.common.config_file import ConfigError
from gearwatch.server.baseline import Baseline, BaselineError, decode_baseline
from gearwatch.server.store import SqliteStateStore, StoreError, StoreLockedError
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
    _target(rp)
    rp.set_defaults(func=_relearn)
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
    sp.set_defaults(func=_status)


_SERVER_HELP = "a running server's gRPC address (default 127.0.0.1:50051)"


def _target(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--server", default="127.0.0.1:50051", metavar="HOST:PORT", help=_SERVER_HELP
    )
    group.add_argument(
        "--state", type=Path, metavar="PATH", help="the state file of a stopped server"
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


def _relearn(args: argparse.Namespace) -> int:
    if args.state is not None:
        try:
            with SqliteStateStore(args.state, exclusive=True) as store:
                if not store.forget_state(args.asset):
                    print(
                        f"gearwatch relearn: {args.state}: no asset {args.asset!r}", file=sys.stderr
                    )
                    return 1
        except StoreError as exc:
            print(f"gearwatch relearn: error: {exc}", file=sys.stderr)
            if isinstance(exc, StoreLockedError):
                print(
                    f"gearwatch relearn: with the server running: gearwatch relearn {args.asset} "
                    "--server HOST:PORT",
                    file=sys.stderr,
                )
            return 2
        print(f"{args.asset}: baseline forgotten; it learns anew when the server starts")
        return 0
    channel, stub = _stub(args)
    with channel:
        try:
            stub.Relearn(ingest_pb2.RelearnRequest(asset=args.asset), timeout=_DEADLINE)
        except grpc.RpcError as exc:
            return _rpc_error("relearn", args.server, exc)
    print(f"{args.asset}: re-learning from the next revolution")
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
    if args.state is not None:
        try:
            with SqliteStateStore(args.state) as store:
                rows = status_view.from_records(store.load_all().values())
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

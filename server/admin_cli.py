"""``gearwatch relearn`` and ``gearwatch status``: operator commands.

With the server running, both talk to its Admin service (``--server``, the
default): a running server holds each asset's state in memory, so a re-learn
must go through it. With the server stopped, ``--state PATH`` works on the
state file directly.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import grpc

from gearwatch.server.store import SqliteStateStore, StoreError
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

__all__ = ["register"]

_DEADLINE = 10.0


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
    sp = subparsers.add_parser(
        "status",
        help="per asset: sequence, revolutions, phases",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _target(sp)
    sp.set_defaults(func=_status)


def _target(p: argparse.ArgumentParser) -> None:
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--server",
        default="127.0.0.1:50051",
        metavar="HOST:PORT",
        help="a running server's gRPC address (default 127.0.0.1:50051)",
    )
    group.add_argument(
        "--state", type=Path, metavar="PATH", help="the state file of a stopped server"
    )


def _stub(address: str) -> tuple[grpc.Channel, ingest_pb2_grpc.AdminStub]:
    channel = grpc.insecure_channel(address)
    return channel, ingest_pb2_grpc.AdminStub(channel)  # type: ignore[no-untyped-call]


def _rpc_error(what: str, address: str, exc: grpc.RpcError) -> int:
    code = exc.code() if hasattr(exc, "code") else None
    details = exc.details() if hasattr(exc, "details") else str(exc)
    print(f"gearwatch {what}: {address}: {getattr(code, 'name', code)}: {details}", file=sys.stderr)
    return 1


def _relearn(args: argparse.Namespace) -> int:
    if args.state is not None:
        try:
            with SqliteStateStore(args.state) as store:
                if not store.forget_state(args.asset):
                    print(
                        f"gearwatch relearn: {args.state}: no asset {args.asset!r}", file=sys.stderr
                    )
                    return 1
        except StoreError as exc:
            print(f"gearwatch relearn: error: {exc}", file=sys.stderr)
            return 2
        print(f"{args.asset}: baseline forgotten; it learns anew when the server starts")
        return 0
    channel, stub = _stub(args.server)
    with channel:
        try:
            stub.Relearn(ingest_pb2.RelearnRequest(asset=args.asset), timeout=_DEADLINE)
        except grpc.RpcError as exc:
            return _rpc_error("relearn", args.server, exc)
    print(f"{args.asset}: re-learning from the next revolution")
    return 0


def _print_rows(rows: list[tuple[str, str, str, str]]) -> None:
    print(f"{'asset':<16} {'committed':>10} {'revolutions':>12}  detectors")
    for asset, committed, revolutions, detectors in rows:
        print(f"{asset:<16} {committed:>10} {revolutions:>12}  {detectors}")


def _status(args: argparse.Namespace) -> int:
    if args.state is not None:
        try:
            with SqliteStateStore(args.state) as store:
                records = store.load_all()
        except StoreError as exc:
            print(f"gearwatch status: error: {exc}", file=sys.stderr)
            return 2
        _print_rows(
            [
                (
                    r.asset,
                    "-" if r.last_sequence is None else str(r.last_sequence),
                    str(r.revolutions),
                    _stored_detectors(r.pipeline_state),
                )
                for r in records.values()
            ]
        )
        return 0
    channel, stub = _stub(args.server)
    with channel:
        try:
            reply = stub.Status(ingest_pb2.StatusRequest(), timeout=_DEADLINE)
        except grpc.RpcError as exc:
            return _rpc_error("status", args.server, exc)
    _print_rows(
        [
            (
                a.asset,
                str(a.committed_sequence) if a.has_committed else "-",
                str(a.revolutions),
                ", ".join(
                    _detector_text(d.name, d.phase, d.learning_progress, d.threshold, d.cdd)
                    for d in a.detectors
                ),
            )
            for a in reply.assets
        ]
    )
    return 0


def _detector_text(name: str, phase: str, progress: float, threshold: float, cdd: int) -> str:
    if phase == "learning":
        return f"{name} learning {100 * progress:.0f} %"
    s_d = f"{threshold:.4g}" if math.isfinite(threshold) else "?"
    return f"{name} S_d={s_d} C_dd={cdd}"


def _stored_detectors(state: dict[str, Any] | None) -> str:
    if not state:
        return "(no baseline: learns anew)"
    parts = []
    for name, entry in state.get("detectors", {}).items():
        phase = entry.get("state", {}).get("phase", "?")
        parts.append(f"{name} {phase} ({entry.get('learned', 0)} learned)")
    return ", ".join(parts)

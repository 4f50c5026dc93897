"""``gearwatch inspect ASSET``: the evidence a running server kept for an asset, as plots.

Fetches the records of the server's Admin ``Evidence`` call (what it kept,
in memory, for the asset's most recent flagged revolutions, and each
detector's score trend; ``docs/diagnostics.md``) and writes them to ``--out``
with `gearwatch.offline.inspect.write_inspection`: ``evidence.json``,
``tsa.png``, ``orders.png`` and ``trends.png``. A figure with nothing to show
(no flagged revolution with a TSA yet) is not written, and the command says
so. The connection options are those of ``gearwatch status``; the call needs
an ``admin: true`` identity when the server checks identities.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import grpc

from gearwatch.agent.credentials import add_security_arguments, open_channel, security_from_args
from gearwatch.common.config_file import ConfigError
from gearwatch.offline.inspect import PlotUnavailableError, write_inspection
from gearwatch.server.evidence import decode_records
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

__all__ = ["fetch_records", "register"]

_DEADLINE = 30.0
"""Seconds for the call: the response is up to a few MiB."""

_MAX_RECEIVE_BYTES = 64 * 1024 * 1024
"""The client's receive limit: above any response the server's ring and trends make."""


def register(subparsers: Any) -> None:
    """Add ``inspect`` to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "inspect",
        help="plots of the evidence a server kept for an asset's flagged revolutions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("asset", metavar="ASSET")
    p.add_argument(
        "--server",
        default="127.0.0.1:50051",
        metavar="HOST:PORT",
        help="a running server's gRPC address (default 127.0.0.1:50051)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="where to write (default inspect-ASSET)",
    )
    add_security_arguments(p)
    p.set_defaults(func=_inspect)


def fetch_records(args: argparse.Namespace) -> list[bytes]:
    """The asset's records from the server named by ``args`` (`grpc.RpcError` on failure)."""
    security = security_from_args(args)
    options = [("grpc.max_receive_message_length", _MAX_RECEIVE_BYTES)]
    with open_channel(args.server, security, options) as channel:
        stub = ingest_pb2_grpc.AdminStub(channel)  # type: ignore[no-untyped-call]
        request = ingest_pb2.EvidenceRequest(asset=args.asset)
        reply = stub.Evidence(request, timeout=_DEADLINE)
    return list(reply.records)


def _inspect(args: argparse.Namespace) -> int:
    out = args.out or Path(f"inspect-{args.asset}")
    try:
        records = fetch_records(args)
    except ConfigError as exc:
        print(f"gearwatch inspect: {exc}", file=sys.stderr)
        return 2
    except grpc.RpcError as exc:
        code = exc.code() if hasattr(exc, "code") else None
        details = exc.details() if hasattr(exc, "details") else str(exc)
        name = getattr(code, "name", code)
        print(f"gearwatch inspect: {args.server}: {name}: {details}", file=sys.stderr)
        return 1
    try:
        written = write_inspection(records, out)
    except PlotUnavailableError as exc:
        print(f"gearwatch inspect: wrote {out / 'evidence.json'}; {exc}", file=sys.stderr)
        return 1
    _report(decode_records(records), written)
    return 0


def _report(records: list[dict[str, Any]], written: list[Path]) -> None:
    summary = next((r for r in records if r.get("type") == "summary"), {})
    flags = sum(1 for r in records if r.get("type") == "flag")
    print(
        f"{summary.get('asset', '?')}: {flags} flagged records kept "
        f"({summary.get('flagged', 0)} flagged revolutions seen, "
        f"{summary.get('rate_limited', 0)} not captured by the rate limit, "
        f"{summary.get('evicted', 0)} evicted from the ring)"
    )
    for path in written:
        print(f"  {path}")
    if not any(p.name == "tsa.png" for p in written):
        print("  no flagged revolution with a TSA kept yet: tsa.png and orders.png not written")

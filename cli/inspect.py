"""``gearwatch inspect ASSET``: the evidence a running server kept for an asset, as plots.

Fetches the records of the server's Admin ``Evidence`` call (what it kept,
in memory, for the asset's most recent flagged revolutions, and each
detector's score trend; ``docs/diagnostics.md``) and writes them to ``--out``
with `gearwatch.offline.inspect.write_inspection`: ``evidence.json``,
``tsa.png``, ``orders.png`` and ``trends.png``. A figure with nothing to show
(no flagged revolution with a TSA yet) is not written, and the command says
so. The connection options are those of ``gearwatch status``; the call needs
an ``admin: true`` identity when the server checks identities.

``gearwatch inspect FILE --period --period-range MIN MAX [--period-teeth Z]``
instead reads a recording whose sampling rate nobody knows and estimates its
revolution period in samples (`gearwatch.agent.speed.estimate_period`: the
mesh line of a ``Z``-tooth gear, or the autocorrelation's highest peak in the
range), with its confidence (the share of the signal repeating once a
revolution) and the framing it implies: ``--period`` for the agent's file
source and ``gearwatch replay``. Exit status 0, 1 when no clear period is
found (or its confidence is below 0.2), 2 for a usage error or an unreadable
file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import grpc

from gearwatch.agent.credentials import add_security_arguments, open_channel, security_from_args
from gearwatch.agent.recordings import RecordingError, load_recording
from gearwatch.agent.speed import PeriodEstimate, estimate_period
from gearwatch.common.config_file import ConfigError
from gearwatch.offline.inspect import PlotUnavailableError, write_inspection
from gearwatch.server.evidence import decode_records
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

__all__ = ["fetch_records", "register"]

_DEADLINE = 30.0
"""Seconds for the call: the response is up to a few MiB."""

_MAX_RECEIVE_BYTES = 64 * 1024 * 1024
"""The client's receive limit: above any response the server's ring and trends make."""

LOW_CONFIDENCE = 0.2
"""Below this share of the signal repeating once a revolution, the period is not trusted."""


def register(subparsers: Any) -> None:
    """Add ``inspect`` to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "inspect",
        help="plots of the evidence a server kept for an asset's flagged revolutions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("asset", metavar="ASSET|FILE", help="an asset id, or a recording with --period")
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
    period = p.add_argument_group("a recording's revolution period (FILE --period)")
    period.add_argument(
        "--period",
        action="store_true",
        help="estimate the revolution period of the recording FILE (its rate unknown)",
    )
    add_period_arguments(period)
    period.add_argument("--channel", type=int, default=0, metavar="C", help="0-based column (0)")
    period.add_argument("--variable", metavar="NAME", help="array in a .mat file")
    add_security_arguments(p)
    p.set_defaults(func=_inspect)


def add_period_arguments(group: Any) -> None:
    """``--period-range`` and ``--period-teeth``, shared with ``gearwatch replay``."""
    group.add_argument(
        "--period-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="samples per revolution lie in this range (with --period-teeth: under an octave)",
    )
    group.add_argument(
        "--period-teeth",
        type=int,
        metavar="Z",
        help="a Z-tooth gear on the shaft: the period from its mesh line (more precise)",
    )


def period_of(
    path: Path, *, channel: int | None, variable: str | None, args: argparse.Namespace
) -> tuple[PeriodEstimate | None, int]:
    """Load ``path``, estimate its period; and its samples (`ValueError` for bad input)."""
    if args.period_range is None:
        raise ValueError(
            "--period-range MIN MAX is needed: a gear signal also repeats every tooth and every "
            "few revolutions, so the range must hold one revolution and not two"
        )
    low, high = args.period_range
    recording = load_recording(path, channel=channel, variable=variable)
    found = estimate_period(
        recording.samples, min_samples=low, max_samples=high, teeth=args.period_teeth
    )
    return found, int(recording.samples.size)


def describe_period(path: Path, found: PeriodEstimate, size: int | None = None) -> list[str]:
    """The lines ``inspect --period`` prints for an estimate."""
    why = (
        f"the mesh line stands {found.prominence:.0f} times above the band's median"
        if found.prominence is not None
        else "the share of the signal repeating once a revolution"
    )
    lines = [
        f"{path}: revolution period {found.samples:.3f} samples ({found.method}; confidence "
        f"{found.confidence:.2f}: {why}; {found.repeats:.0%} of the signal repeats once a "
        "revolution)",
        f"  samples per revolution: {found.samples:.3f} (about {round(found.samples)}); frame "
        f"with --period {found.samples:.3f} (gearwatch replay, the agent's file source), "
        "--samples-per-rev N to resample to N",
    ]
    if size is not None:
        lines.insert(1, f"  {size} samples: {size / found.samples:.1f} revolutions")
    if found.confidence < LOW_CONFIDENCE:
        lines.append(
            f"  low confidence (below {LOW_CONFIDENCE}): the signal barely repeats at this "
            "period; check the range, the channel, or give --period-teeth"
        )
    return lines


def _inspect_period(args: argparse.Namespace) -> int:
    path = Path(args.asset)
    try:
        found, size = period_of(path, channel=args.channel, variable=args.variable, args=args)
    except (RecordingError, ValueError) as exc:
        print(f"gearwatch inspect: {exc}", file=sys.stderr)
        return 2
    if found is None:
        print(
            f"gearwatch inspect: {path}: no clear mesh line of {args.period_teeth} teeth between "
            f"{args.period_range[0]:g} and {args.period_range[1]:g} samples a revolution",
            file=sys.stderr,
        )
        return 1
    for line in describe_period(path, found, size):
        print(line)
    return 1 if found.confidence < LOW_CONFIDENCE else 0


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
    if args.period:
        return _inspect_period(args)
    if args.period_range is not None or args.period_teeth is not None:
        print(
            "gearwatch inspect: --period-range and --period-teeth go with --period", file=sys.stderr
        )
        return 2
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
    """One line per channel the server holds for the asset (one line for one channel)."""
    summaries = [r for r in records if r.get("type") == "summary"] or [{}]
    for summary in summaries:
        channel = summary.get("channel") or ""
        flags = sum(
            1 for r in records if r.get("type") == "flag" and (r.get("channel") or "") == channel
        )
        where = f" channel {channel}" if channel else ""
        print(
            f"{summary.get('asset', '?')}{where}: {flags} flagged records kept "
            f"({summary.get('flagged', 0)} flagged revolutions seen, "
            f"{summary.get('rate_limited', 0)} not captured by the rate limit, "
            f"{summary.get('evicted', 0)} evicted from the ring)"
        )
    for path in written:
        print(f"  {path}")
    if not any(p.name == "tsa.png" for p in written):
        print("  no flagged revolution with a TSA kept yet: tsa.png and orders.png not written")

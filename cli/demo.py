"""``gearwatch demo``: a server and three simulated gearboxes, one of which develops a spall.

Everything is real: the agents stream over gRPC on loopback, the server
commits to a SQLite state file, and the live table is read back from the
server's own ``/metrics`` endpoint, which Prometheus can scrape while the
demo runs. Time is accelerated: by default one simulated day (50 revolutions,
one reading of the paper's bench) passes per second, the first day is the
learning period, and the spall of ``gearbox-02`` starts on day 6.

The addresses are printed first; a default one already in use falls back to a
free port, with a notice. On a terminal the table is redrawn in place; piped,
the table and a summary (flagged revolutions per gearbox) come at the end.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

from gearwatch.server.pipeline_config import ConfigError
from gearwatch.server.store import StoreError
from gearwatch.tools.demo import run_demo

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``demo`` subcommand to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "demo",
        help="a server and three simulated gearboxes, live",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="SECONDS",
        help="stop after this long (default: run until Ctrl-C)",
    )
    p.add_argument(
        "--days-per-second",
        type=float,
        default=1.0,
        metavar="D",
        help="simulated days per second (default 1)",
    )
    p.add_argument(
        "--grpc-listen",
        default="127.0.0.1:50051",
        metavar="HOST:PORT",
        help="gRPC address (default 127.0.0.1:50051, a free port if it is taken)",
    )
    p.add_argument(
        "--metrics-listen",
        default="127.0.0.1:9109",
        metavar="HOST:PORT",
        help="metrics endpoint (default 127.0.0.1:9109, a free port if it is taken)",
    )
    p.add_argument(
        "--state",
        type=Path,
        metavar="PATH",
        help="state file (default: a fresh one in a temporary folder)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        if args.state is not None:
            return run_demo(
                duration=args.duration,
                days_per_second=args.days_per_second,
                grpc_listen=args.grpc_listen,
                metrics_listen=args.metrics_listen,
                state=args.state,
            )
        with tempfile.TemporaryDirectory(prefix="gearwatch-demo-") as folder:
            return run_demo(
                duration=args.duration,
                days_per_second=args.days_per_second,
                grpc_listen=args.grpc_listen,
                metrics_listen=args.metrics_listen,
                state=Path(folder) / "state.sqlite",
            )
    except (ConfigError, StoreError, OSError) as exc:
        print(f"gearwatch demo: error: {exc}", file=sys.stderr)
        return 2

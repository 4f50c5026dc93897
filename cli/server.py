"""``gearwatch server`` / ``gearwatch-server``: run the server until SIGTERM.

Configuration comes from ``--config YAML`` (see configs/server.example.yaml);
the flags override it for scripting. ``--state`` takes an SQLite file's path
or a ``postgresql://`` URL (a database the replicas behind a balancer share,
docs/scale-out.md). A bad configuration or an unusable state store stops the
server before it listens, with a message naming the file (or the database,
never its password) and the problem (exit status 2).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gearwatch.cli.parsing import CommandParser
from gearwatch.server.app import ServerApp, serve_until_signalled
from gearwatch.server.config import load_server_config
from gearwatch.server.pipeline_config import ConfigError
from gearwatch.server.plugin_host import PluginError
from gearwatch.server.store import StoreError

__all__ = ["add_arguments", "register", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The server's options (shared by ``gearwatch server`` and ``gearwatch-server``)."""
    p.add_argument("--config", type=Path, metavar="YAML", help="server configuration file")
    p.add_argument("--grpc-listen", metavar="HOST:PORT", help="agent-facing gRPC address")
    p.add_argument("--metrics-listen", metavar="HOST:PORT", help="Prometheus endpoint address")
    p.add_argument(
        "--state",
        metavar="PATH|URL",
        help="state store: an SQLite file, or a postgresql:// database shared by replicas "
        "(overrides state.path/state.url of the file)",
    )
    p.add_argument(
        "--grace",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="time open streams get to finish on SIGTERM (default 10)",
    )


def register(subparsers: Any) -> None:
    """Add the ``server`` subcommand to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "server",
        help="run the gearwatch server",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Load the configuration and serve until signalled."""
    try:
        config = load_server_config(
            args.config,
            {
                "grpc_listen": args.grpc_listen,
                "metrics_listen": args.metrics_listen,
                "state": args.state,
            },
        )
        serve_until_signalled(ServerApp(config), grace=args.grace)
    except (ConfigError, StoreError, PluginError, OSError) as exc:
        print(f"gearwatch server: error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``gearwatch-server``."""
    parser = CommandParser(
        prog="gearwatch-server",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    return run(args)

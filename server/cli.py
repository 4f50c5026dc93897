"""The ``gearwatch`` command: one entry point, one module per subcommand.

Each subcommand module exposes ``register(subparsers)``, which adds its parser
and sets ``func``; this module only assembles them, so commands stay
independent of each other.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from gearwatch.agent import cli as agent_cli
from gearwatch.agent import simulate_cli
from gearwatch.server import (
    admin_cli,
    certs_cli,
    demo,
    plugins_cli,
    replay_cli,
    server_cli,
    soak_cli,
)
from gearwatch.server.evaluation import cli as evaluate_cli

__all__ = ["build_parser", "main"]

_COMMANDS = (
    demo,
    simulate_cli,
    replay_cli,
    evaluate_cli,
    plugins_cli,
    server_cli,
    agent_cli,
    admin_cli,
    certs_cli,
    soak_cli,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``gearwatch`` parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="gearwatch",
        description="Model-based gear fault detection: C_dd from an optimal filter.",
    )
    parser.add_argument(
        "--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _COMMANDS:
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``gearwatch``; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    return int(args.func(args))


def server_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``gearwatch-server`` (the same as ``gearwatch server``)."""
    return server_cli.main(argv)


if __name__ == "__main__":
    sys.exit(main())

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

from gearwatch.cli import (
    admin,
    agent,
    certs,
    demo,
    evaluate,
    inspect,
    plugins,
    replay,
    rules,
    server,
    simulate,
    soak,
)
from gearwatch.cli.parsing import CommandParser, exit_on_broken_pipe

__all__ = ["build_parser", "main"]

_COMMANDS = (
    demo,
    simulate,
    replay,
    evaluate,
    plugins,
    server,
    agent,
    admin,
    inspect,
    certs,
    soak,
    rules,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``gearwatch`` parser with every subcommand registered."""
    parser = CommandParser(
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
    """Run ``gearwatch``; returns the exit status (141 when stdout's reader went away)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    return exit_on_broken_pipe(lambda: int(args.func(args)))


if __name__ == "__main__":
    sys.exit(main())

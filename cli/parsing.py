"""The argument parser every ``gearwatch`` command is built on.

argparse's sub-commands hand the flags they do not know back to the top-level
parser, which then prints the top-level usage: ``gearwatch replay x.npy
--bogus`` would answer with ``usage: gearwatch COMMAND``, which says nothing
about replay. `CommandParser` makes each parser refuse its own unknown flags
with its own usage, and gives every one of them ``--version``.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Any

__all__ = ["CommandParser", "exit_on_broken_pipe", "package_version"]


def package_version() -> str:
    """The installed distribution's version (``unknown`` when run from an uninstalled tree)."""
    try:
        return metadata.version("gearwatch")
    except metadata.PackageNotFoundError:
        return "unknown"


class CommandParser(argparse.ArgumentParser):
    """An `argparse.ArgumentParser` with ``--version`` that rejects unknown flags itself.

    Sub-parsers created from it (``add_subparsers().add_parser``) are of the
    same class, so the rule holds at every level (``gearwatch certs ca``).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.add_argument(
            "--version",
            action="version",
            version=f"%(prog)s {package_version()}",
            help="print the version and exit",
        )

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """Parse, and fail with this parser's usage if anything is left over."""
        parsed, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return parsed, extras


def exit_on_broken_pipe(run: Callable[[], int]) -> int:
    """Run ``run``; a reader that went away (``| head``) ends it quietly.

    Python's own advice (the ``signal`` module docs, "Note on SIGPIPE"):
    point stdout at ``/dev/null`` so the flush at exit cannot raise again,
    and exit as a command killed by SIGPIPE would, 128 + 13.
    """
    try:
        status = run()
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    return status

"""``gearwatch evaluate``: run the detectors on the public recordings and write the report.

Reads the data sets from ``--data`` (default ``$GEARWATCH_SHARED_DATA``, else
``../shared/data`` from the current folder), replays every case, and writes
``README.md`` with tables and PNG figures to the folder ``OUT`` it is given
(the repository's own report is ``gearwatch evaluate docs/evaluation``, run
from the checkout). Every registered built-in detector is compared, each at
its own default threshold policy, and the simulated bench runs ten seeds
(about a minute and a half in all on two cores; ``--quick`` takes a slice).
Progress, one line per case, goes to stderr. A data set whose folder is
missing is skipped with a note in the report, unless it was asked for with
``--only``, which makes it an error.

Exit status: 0 on success, 2 for a usage error, missing data asked for, or
missing matplotlib.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from gearwatch.agent.recordings import RecordingError
from gearwatch.offline.evaluation.datasets import DATASETS, DataMissingError
from gearwatch.offline.evaluation.plots import PlotUnavailableError, pyplot
from gearwatch.offline.evaluation.report import write_report
from gearwatch.offline.evaluation.suite import run_evaluation

__all__ = ["DATA_ENV", "default_data_dir", "register"]

DATA_ENV = "GEARWATCH_SHARED_DATA"
"""Environment variable naming the shared data folder."""


def default_data_dir() -> Path:
    """``$GEARWATCH_SHARED_DATA``, else ``../shared/data`` from the current folder.

    Never a path found from the installed package: an installed gearwatch has
    no checkout around it to look beside.
    """
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    return Path.cwd().parent / "shared" / "data"


def _only(value: str) -> list[str]:
    keys = [k.strip() for k in value.split(",") if k.strip()]
    unknown = [k for k in keys if k not in DATASETS]
    if unknown or not keys:
        raise argparse.ArgumentTypeError(
            f"unknown data set(s) {', '.join(unknown) or '(none given)'}; "
            f"choose from {','.join(DATASETS)}"
        )
    return keys


def register(subparsers: Any) -> None:
    """Add the ``evaluate`` subcommand to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "evaluate",
        help="evaluate the detectors on public recordings, write a report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help=f"shared data folder (default ${DATA_ENV}, else ../shared/data)",
    )
    p.add_argument("out", type=Path, metavar="OUT", help="folder the report is written to")
    p.add_argument(
        "--only",
        type=_only,
        metavar="LIST",
        help=f"comma-separated data sets (default all: {','.join(DATASETS)})",
    )
    p.add_argument(
        "--quick", action="store_true", help="a slice of each real data set (a smoke run)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_run)


def _command(args: argparse.Namespace) -> str:
    words = ["gearwatch evaluate", str(args.out)]
    if args.only:
        words.append(f"--only {','.join(args.only)}")
    if args.quick:
        words.append("--quick")
    return " ".join(words)


def _run(args: argparse.Namespace) -> int:
    def progress(line: str) -> None:
        if not args.quiet:
            print(f"gearwatch evaluate: {line}", file=sys.stderr, flush=True)

    start = time.perf_counter()
    root = args.data or default_data_dir()
    try:
        pyplot()
        evaluation = run_evaluation(
            args.only or DATASETS,
            root,
            quick=args.quick,
            require=args.only is not None,
            progress=progress,
        )
        path = write_report(evaluation, args.out, command=_command(args))
    except (DataMissingError, RecordingError, PlotUnavailableError) as exc:
        print(f"gearwatch evaluate: error: {exc}", file=sys.stderr)
        return 2
    progress(
        f"report written to {path} (replays {evaluation.seconds:.0f} s, "
        f"{time.perf_counter() - start:.0f} s in all)"
    )
    return 0

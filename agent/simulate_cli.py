"""``gearwatch simulate``: write a simulated gearbox life as daily recordings.

One ``.npy`` file per day (float32, angularly sampled: ``samples_per_rev``
samples per pinion revolution), like the paper's bench: one reading of 50
revolutions a day, a spall from day 6. ``--healthy`` writes the same gearbox,
with the same drift, that never develops a fault. A ``simulation.json`` beside
the files records the parameters.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator

__all__ = ["register", "write_run"]


def register(subparsers: Any) -> None:
    """Add the ``simulate`` subcommand to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "simulate",
        help="write simulated gearbox recordings",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", type=Path, metavar="DIR", help="folder for day01.npy, day02.npy, …")
    p.add_argument("--days", type=int, default=12, help="days of life (default 12)")
    p.add_argument(
        "--revolutions", type=int, default=50, help="revolutions per daily reading (default 50)"
    )
    p.add_argument("--spall-day", type=float, default=6.0, help="day the spall starts (default 6)")
    p.add_argument("--healthy", action="store_true", help="no fault, ever")
    p.add_argument(
        "--gain-step",
        nargs=2,
        type=float,
        metavar=("DAY", "FACTOR"),
        help="re-mount the sensor on DAY with sensitivity × FACTOR",
    )
    p.add_argument("--samples-per-rev", type=int, default=1200, help="default 1200")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_run)


def _save_atomic(path: Path, array: np.ndarray) -> None:
    """Write via a temporary file and rename, so a reader never sees half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npy")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.save(fh, array)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_run(
    out: Path, model: GearboxModel, *, days: int, revolutions: int, seed: int, quiet: bool = True
) -> list[Path]:
    """Write ``days`` readings of ``revolutions`` revolutions each to ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    sim = GearboxSimulator(model, seed=seed)
    paths = []
    for day in range(1, days + 1):
        path = out / f"day{day:02d}.npy"
        _save_atomic(path, sim.revolutions(revolutions, float(day)).astype(np.float32).ravel())
        paths.append(path)
        if not quiet:
            print(f"[{day}/{days}] {path}", file=sys.stderr)
    meta = {
        "model": dataclasses.asdict(model),
        "days": days,
        "revolutions_per_day": revolutions,
        "seed": seed,
        "samples_per_rev": model.samples_per_rev,
    }
    (out / "simulation.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return paths


def _run(args: argparse.Namespace) -> int:
    try:
        if args.days < 1 or args.revolutions < 1:
            raise ValueError("--days and --revolutions must be positive")
        step_day, step = args.gain_step if args.gain_step else (None, 1.0)
        model = GearboxModel(
            samples_per_rev=args.samples_per_rev,
            spall_onset_day=None if args.healthy else args.spall_day,
            gain_step_day=step_day,
            gain_step=step,
        )
        write_run(
            args.out,
            model,
            days=args.days,
            revolutions=args.revolutions,
            seed=args.seed,
            quiet=args.quiet,
        )
    except (ValueError, OSError) as exc:
        print(f"gearwatch simulate: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.days} days to {args.out}; try: gearwatch compare {args.out}/day*.npy "
        f"--samples-per-rev {args.samples_per_rev}",
        file=sys.stderr,
    )
    return 0

"""Run gearwatch's performance benchmarks; print the table and save JSON, plot and profile.

Usage::

    python benchmarks/run.py [--quick] [--out benchmarks/results.json] [--only NAMES]

Every figure is measured against a baseline in the same run (see
``benchmarks/README.md``). Beside the JSON file go ``<stem>_scaling.png`` (how
throughput and memory grow with the fleet) and ``<stem>_profile.txt`` (where
the server's time goes, written when a target is missed). The full run takes
about ten minutes on two cores; ``--quick`` about one, with smaller fleets
and shorter windows (its figures are for checking the machinery, not for
quoting).
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bench_commit
import bench_detectors
import bench_latency
import bench_memory
import bench_profile
import bench_scaling
import bench_server
from _machine import machine_info, source_tree, spare_cpus
from _report import notes, render, rows

__all__ = ["BENCHMARKS", "main"]

BENCHMARKS = ("detectors", "memory", "commit", "server", "latency", "scaling", "profile")
"""In the order they run; the profile runs last, and only if a target was missed."""

_HERE = Path(__file__).resolve().parent


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="gearwatch performance benchmarks")
    parser.add_argument("--quick", action="store_true", help="small fleets, short windows")
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON file (default benchmarks/results.json)"
    )
    parser.add_argument(
        "--only",
        default=",".join(BENCHMARKS),
        help=f"comma-separated subset of {','.join(BENCHMARKS)}",
    )
    args = parser.parse_args(argv)
    args.only = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = sorted(set(args.only) - set(BENCHMARKS))
    if unknown:
        parser.error(f"--only: unknown benchmarks {unknown} (known: {', '.join(BENCHMARKS)})")
    if args.out is None:
        args.out = _HERE / ("results-quick.json" if args.quick else "results.json")
    return args


def _missed(results: dict[str, Any]) -> bool:
    """True if a throughput or latency target was missed (the profile explains those)."""
    server = results.get("server", {})
    latency = results.get("latency", {})
    return server.get("target_met") is False or any(
        latency.get(name, {}).get("target_met") is False for name in bench_latency.LOADS
    )


def _timed(name: str, job: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
    started = time.monotonic()
    result = job()
    result["wall_seconds"] = round(time.monotonic() - started, 1)
    return result


def _run(args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    cpus = spare_cpus()
    q = args.quick
    out = args.out
    results: dict[str, Any] = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "quick": q,
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(workdir),
        "source": source_tree(_HERE),
        "cpus": {"server": cpus[0], "agents": cpus[1]},
    }
    jobs: dict[str, Callable[[], dict[str, Any]]] = {
        "detectors": lambda: bench_detectors.run(quick=q, cpu=cpus[0]),
        "memory": lambda: bench_memory.run(quick=q, workdir=workdir),
        "commit": lambda: bench_commit.run(quick=q, workdir=workdir),
        "server": lambda: bench_server.run(quick=q, workdir=workdir, cpus=cpus),
        "latency": lambda: bench_latency.run(quick=q, workdir=workdir, cpus=cpus),
        "scaling": lambda: bench_scaling.run(quick=q, workdir=workdir, cpus=cpus),
        "profile": lambda: bench_profile.run(
            quick=q, workdir=workdir, cpus=cpus, text_path=out.with_name(f"{out.stem}_profile.txt")
        ),
    }
    for name in BENCHMARKS:
        if name not in args.only:
            continue
        if name == "profile" and not (_missed(results) or args.only == ["profile"]):
            continue
        results[name] = _timed(name, jobs[name])
        if name == "scaling":
            plot = out.with_name(f"{out.stem}_scaling.png")
            bench_scaling.plot(results[name], plot)
            results[name]["plot"] = str(plot)
    results["load_average_end"] = machine_info(workdir)["load_average"]
    return results


def main(argv: list[str] | None = None) -> int:
    """Run the chosen benchmarks, print the table and notes, write the JSON file."""
    args = _parse(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="gearwatch-bench-"))
    started = time.monotonic()
    try:
        results = _run(args, workdir)
    except BaseException:
        print(f"benchmark failed; server logs and stores kept in {workdir}", file=sys.stderr)
        raise
    shutil.rmtree(workdir, ignore_errors=True)
    results["wall_seconds"] = round(time.monotonic() - started, 1)
    table = rows(results)
    results["table"] = [row.as_dict() for row in table]
    machine = results["machine"]
    print(
        f"\n{machine['cpu_model']}, {machine['cores_usable']} cores usable, Python "
        f"{machine['python']}, numpy {machine['numpy']}, load average "
        f"{machine['load_average']} → {results['load_average_end']}, "
        f"fsync {machine['state_disk_fsync_ms']} ms; tree {results['source']['git_head']} "
        f"+ {results['source']['changed_files']} changed files; {results['wall_seconds']:.0f} s\n"
    )
    print(render(table))
    text = notes(results)
    if text:
        print("\n" + text)
    args.out.write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
    print(f"\nresults: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

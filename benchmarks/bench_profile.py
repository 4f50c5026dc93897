"""Where the server's time goes under load: a CPU profile of every server thread.

The server process runs with ``--profile`` (one cProfile per thread, timed by
the thread's own CPU clock, see `_server_process`) while the benchmark agents
keep it busy; the merged profile is written as text beside the results (top
functions by own time and by cumulative time), and the time is sorted into
buckets along the data path: gRPC deserialisation and decoding, the detectors
one by one, saving their state, the store commit (JSON encoding, SQLite and
its fsync's CPU), the results board, and the rest. The profiler slows Python
code (a few microseconds per call), so the shares are what to read, not the
absolute times; the profiled server's CPU seconds, from ``/proc``, give the
total the shares are of.
"""

from __future__ import annotations

import io
import marshal
import pstats
from pathlib import Path
from typing import Any

from _fleet import asset_names, revolutions, seed_store
from _loadgen import Load, run_load, summary
from _machine import load_average, pinned
from _server_process import ServerProcess

__all__ = ["BUCKETS", "run"]

BUCKETS: dict[str, tuple[tuple[str, str], ...]] = {
    "detector optimal_filter (score)": (("optimal_filter/detector.py", "score_block"),),
    "detector kurtosis (score)": (("kurtosis.py", "score_block"),),
    "detector cepstrum (score)": (("cepstrum.py", "score_block"),),
    "detectors: every score() (the three above + base-class checks)": (
        ("plugins/base.py", "score"),
    ),
    "pipeline: sensor-fault screen (before the detectors)": (
        ("server/sensor_faults/screen.py", "screen"),
    ),
    "  sensor faults: flat-line and clipping checks": (
        ("server/sensor_faults/screen.py", "static_faults"),
    ),
    "  sensor faults: encoder-slip tracker": (("server/sensor_faults/encoder_slip.py", "observe"),),
    "pipeline: process (screen + all detectors)": (("server/pipeline.py", "process"),),
    "detectors: save_state": (("server/pipeline.py", "save_state"),),
    "store: commit (encoding + SQLite + fsync)": (("server/store.py", "commit"),),
    "store: encoding of the state": (("server/store_rows.py", "_encode_state"),),
    "store: one transaction (SQLite + fsync)": (("server/store.py", "_write_group"),),
    "results board: record": (("server/metrics_board.py", "record"),),
    "evidence: observe": (("server/evidence.py", "observe"),),
    "ingest: apply (pipeline + state + commit + board)": (("server/ingest.py", "apply"),),
    "frames: validate and decode": (("server/frames.py", "check_batch"),),
    "servicer: one batch (decode + apply + ack)": (
        ("server/grpc_service.py", "_batch"),
        ("server/ingest_stream.py", "_batch"),
    ),
}
"""Label → the (file suffix, function) pairs whose cumulative time the bucket reports.

A bucket lists each place its function has lived (the servicer's batch moved
to ``ingest_stream.py`` with the ``grpc.aio`` server), so it reads either tree.
"""

_TOP = 30


def _cumulative(stats: pstats.Stats, places: tuple[tuple[str, str], ...]) -> float:
    table: dict[tuple[str, int, str], tuple[Any, ...]] = stats.stats  # type: ignore[attr-defined]
    return float(
        sum(
            row[3]
            for (filename, _, name), row in table.items()
            if any(name == function and filename.endswith(suffix) for suffix, function in places)
        )
    )


def _total(stats: pstats.Stats) -> float:
    table: dict[tuple[str, int, str], tuple[Any, ...]] = stats.stats  # type: ignore[attr-defined]
    return float(sum(row[2] for row in table.values()))


def _text(stats: pstats.Stats, header: str) -> str:
    out = io.StringIO()
    out.write(header)
    for order in ("tottime", "cumulative"):
        out.write(f"\n==== top {_TOP} by {order} ====\n")
        stats.stream = out  # type: ignore[attr-defined]
        stats.sort_stats(order).print_stats(_TOP)
    return out.getvalue()


def run(
    *,
    quick: bool,
    workdir: Path,
    cpus: tuple[int | None, int | None],
    text_path: Path,
    pipeline: str = "all",
    batch: int = 16,
) -> dict[str, Any]:
    """Profile the server under load; write the text to ``text_path``; return the buckets."""
    assets, warmup, duration = (2, 0.3, 1.5) if quick else (8, 1.0, 6.0)
    names = asset_names(assets)
    state = workdir / "profile.sqlite"
    seed_store(state, pipeline, names)
    raw = workdir / "server.pstats"
    payloads = [row.tobytes() for row in revolutions(64)]
    server_cpu, agent_cpu = cpus
    log = workdir / "profile.log"
    with ServerProcess(state, pipeline, log=log, cpu=server_cpu, profile=raw) as server:
        with pinned(agent_cpu):
            load = Load(server.grpc_target, names, batch, payloads, in_flight=4)
            window = run_load(load, warmup=warmup, duration=duration, probe=server.cpu_seconds)
        total_cpu = server.cpu_seconds()
    stats = pstats.Stats(str(_write_pstats(raw)))
    profiled = _total(stats)
    buckets = {label: _cumulative(stats, where) for label, where in BUCKETS.items()}
    shares = {label: seconds / profiled for label, seconds in buckets.items()}
    header = (
        f"gearwatch server profile: pipeline {pipeline}, {batch} revolutions per message, "
        f"{assets} agent streams, {duration:g} s window; load average {load_average()}\n"
        f"server CPU over the whole run {total_cpu:.2f} s (from /proc), "
        f"profiled thread CPU {profiled:.2f} s (cProfile, thread_time clock)\n"
        "\nCumulative share of the profiled CPU, along the data path:\n"
        + "".join(f"  {share:6.1%}  {label}\n" for label, share in shares.items())
    )
    text_path.write_text(_text(stats, header))
    return {
        "pipeline": pipeline,
        "batch": batch,
        "window": summary(window),
        "server_cpu_seconds_whole_run": total_cpu,
        "profiled_cpu_seconds": profiled,
        "shares": shares,
        "text": str(text_path),
    }


def _write_pstats(raw: Path) -> Path:
    """Check the server's merged profile is a pstats table (pstats reads it from the path)."""
    table = marshal.loads(raw.read_bytes())
    if not isinstance(table, dict) or not table:
        raise RuntimeError(f"{raw}: the server wrote no profile")
    return raw

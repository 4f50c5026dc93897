"""Benchmark 2: revolutions per second per core through the whole server, over real gRPC.

A `ServerApp` runs in its own process pinned to one CPU; the benchmark agents
(`_loadgen`, one stream per asset) run in this process on the other CPU. Each
asset's stream keeps a few messages in flight, so the server always has work.
The figure is the revolutions acknowledged in the measurement window divided
by the CPU seconds the server process used in that window (every thread, from
``/proc/<pid>/stat``): revolutions per second on one core, whatever else runs
on the machine. The wall-clock rate is reported beside it.

Every configuration is measured in the same run, the repeats interleaved
across configurations, against three baselines: the
same server whose pipeline is the no-op detector (what transport, decoding,
commit and bookkeeping cost without any detector), the optimal filter
alone, and a bare ``grpc.aio`` server on the same wire that only decodes each
batch (one ``frombuffer`` per frame) and acks it (`_server_process._BareIngest`:
what Python gRPC and protobuf cost, the floor of any Python server); and each
pipeline at 1, 16 and 64 revolutions per message, with 1 as the baseline of
batching. Issue #12 asks of the default pipeline at 16 revolutions per
message ≥ 20,000 revolutions per CPU second, ≥ 0.8× the no-op server and
≥ 0.25× the bare server (`ISSUE_12`); the ratios at 16 and 64 are reported.
From the no-op server at 1 and 64 revolutions per message the fixed cost per
message and the cost per revolution are solved
(cost(b) = message / b + revolution), which says where batching stops helping.
"""

from __future__ import annotations

import contextlib
import statistics
from pathlib import Path
from typing import Any

from _fleet import asset_names, revolutions, seed_store
from _loadgen import Load, run_load, summary
from _machine import load_average, pinned
from _server_process import ServerProcess

__all__ = ["ISSUE_12", "TARGET", "run"]

TARGET = 33_000.0
"""Revolutions per second on one core with the default pipeline (2,000 gearboxes at 20 kHz)."""

ISSUE_12 = {"revolutions_per_cpu_second": 20_000.0, "vs_noop": 0.8, "vs_bare": 0.25}
"""What issue #12 asks of the default pipeline at 16 revolutions per message."""

PIPELINES = ("noop", "optimal_filter", "all")
BARE = "bare"
"""The bare ``grpc.aio`` decode-and-ack server, measured like a pipeline."""
BATCHES = (1, 16, 64)


def _measure(
    workdir: Path,
    *,
    assets: int,
    repeats: int,
    warmup: float,
    duration: float,
    cpus: tuple[int | None, int | None],
) -> list[dict[str, Any]]:
    """Every (pipeline, batch) once per repeat, interleaved, each server in its own process.

    The three servers run side by side (pinned to the same CPU; an idle one
    costs nothing), so that a change of the machine's load during the run
    touches every configuration alike instead of the last pipeline measured.
    """
    names = asset_names(assets)
    payloads = [row.tobytes() for row in revolutions(64)]
    server_cpu, agent_cpu = cpus
    runs: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        servers = {}
        for pipeline in PIPELINES:
            state = workdir / f"throughput-{pipeline}.sqlite"
            seed_store(state, pipeline, names)
            log = workdir / f"throughput-{pipeline}.log"
            servers[pipeline] = stack.enter_context(
                ServerProcess(state, pipeline, log=log, cpu=server_cpu)
            )
        servers[BARE] = stack.enter_context(
            ServerProcess(
                workdir / "throughput-bare.unused",
                "noop",
                log=workdir / "throughput-bare.log",
                cpu=server_cpu,
                bare=True,
            )
        )
        stack.enter_context(pinned(agent_cpu))
        for repeat in range(repeats):
            for pipeline, server in servers.items():
                for batch in BATCHES:
                    load = Load(server.grpc_target, names, batch, payloads, in_flight=4)
                    window = run_load(
                        load, warmup=warmup, duration=duration, probe=server.cpu_seconds
                    )
                    row = {"pipeline": pipeline, "batch": batch, "repeat": repeat}
                    row.update(summary(window))
                    row["load_average"] = load_average()
                    runs.append(row)
    return runs


def _medians(runs: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    keys = ("revolutions_per_cpu_second", "revolutions_per_second", "server_cpu_utilisation")
    out: dict[str, dict[str, dict[str, float]]] = {}
    for pipeline in (*PIPELINES, BARE):
        for batch in BATCHES:
            rows = [r for r in runs if r["pipeline"] == pipeline and r["batch"] == batch]
            if rows:
                out.setdefault(pipeline, {})[str(batch)] = {
                    k: statistics.median(r[k] for r in rows) for k in keys
                }
    return out


def _costs(medians: dict[str, dict[str, dict[str, float]]]) -> dict[str, float]:
    """Microseconds of server CPU per message and per revolution, and per revolution of detectors.

    From cost(b) = m / b + r at b = 1 and b = 64 of the no-op server; the
    detectors' cost is the all-detector server's minus the no-op's at 64.
    """
    noop = medians["noop"]
    c1 = 1e6 / noop["1"]["revolutions_per_cpu_second"]
    c64 = 1e6 / noop["64"]["revolutions_per_cpu_second"]
    per_revolution = (64 * c64 - c1) / 63
    per_message = c1 - per_revolution
    detectors = 1e6 / medians["all"]["64"]["revolutions_per_cpu_second"] - c64
    return {
        "noop_us_per_message": per_message,
        "noop_us_per_revolution": per_revolution,
        "detectors_us_per_revolution": detectors,
    }


def _issue_12(rate: dict[str, dict[str, float]]) -> dict[str, Any]:
    """The default pipeline at 16 and 64 rev/msg against issue #12's three bars, same run."""
    out: dict[str, Any] = {"asked_at_16": ISSUE_12}
    for batch in ("16", "64"):
        all_, noop, bare = rate["all"][batch], rate["noop"][batch], rate[BARE][batch]
        out[batch] = {
            "all_revolutions_per_cpu_second": all_,
            "noop_revolutions_per_cpu_second": noop,
            "bare_revolutions_per_cpu_second": bare,
            "all_vs_noop": all_ / noop,
            "all_vs_bare": all_ / bare,
            "all_us_per_revolution": 1e6 / all_,
            "noop_us_per_revolution": 1e6 / noop,
            "bare_us_per_revolution": 1e6 / bare,
        }
    at_16 = out["16"]
    out["met_at_16"] = (
        at_16["all_revolutions_per_cpu_second"] >= ISSUE_12["revolutions_per_cpu_second"]
        and at_16["all_vs_noop"] >= ISSUE_12["vs_noop"]
        and at_16["all_vs_bare"] >= ISSUE_12["vs_bare"]
    )
    return out


def run(*, quick: bool, workdir: Path, cpus: tuple[int | None, int | None]) -> dict[str, Any]:
    """Every pipeline at every batch size; medians, ratios to the baselines, target check."""
    assets, repeats, warmup, duration = (2, 1, 0.3, 1.0) if quick else (8, 3, 0.7, 3.0)
    runs = _measure(
        workdir, assets=assets, repeats=repeats, warmup=warmup, duration=duration, cpus=cpus
    )
    medians = _medians(runs)
    rate = {
        p: {b: v["revolutions_per_cpu_second"] for b, v in m.items()} for p, m in medians.items()
    }
    best = max(rate["all"].values())
    return {
        "issue_12": _issue_12(rate),
        "assets": assets,
        "messages_in_flight_per_stream": 4,
        "server_cpu": cpus[0],
        "agents_cpu": cpus[1],
        "repeats": repeats,
        "window_seconds": duration,
        "median": medians,
        "ratio_all_vs_noop": {b: rate["all"][b] / rate["noop"][b] for b in rate["all"]},
        "ratio_all_vs_optimal_filter": {
            b: rate["all"][b] / rate["optimal_filter"][b] for b in rate["all"]
        },
        "ratio_all_vs_bare": {b: rate["all"][b] / rate[BARE][b] for b in rate["all"]},
        "ratio_noop_vs_bare": {b: rate["noop"][b] / rate[BARE][b] for b in rate["noop"]},
        "ratio_vs_1_per_message": {
            p: {b: r[b] / r["1"] for b in r if b != "1"} for p, r in rate.items()
        },
        "cpu_costs": _costs(medians),
        "target_revolutions_per_cpu_second": TARGET,
        "best_all_detectors": best,
        "target_met": best >= TARGET,
        "runs": runs,
    }

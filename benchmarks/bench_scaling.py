"""Benchmark 5: how throughput and memory grow from 1 to 5,000 assets (with a plot).

For each fleet size a fresh server (pinned to one CPU, the default pipeline)
restores that many monitoring assets from a seeded store, and one stream per
asset sends 16-revolution messages as fast as acks allow (one in flight per
stream). Reported per fleet size: revolutions per server CPU second; how long
the server took to start (restoring every asset); and the server process's
resident memory per asset, relative to a server started with no asset at all,
at three moments: after the restore (state and bookkeeping), once every
asset's stream is open and welcomed but idle (adding a gRPC call and a pool
thread per stream), and at the end of the saturated window (adding what is
queued: one 16-revolution message per stream, received or being processed).
The plot (``scaling.png``) shows throughput and memory against the fleet
size, with the targets.

`start` measures the start alone for 1,000 and 5,000 restored assets: the
server process's ``ServerApp.start`` (its ``start_seconds``), and in the same
run, in this process on the same store, the two ways of serving a stored
fleet: restoring every asset's pipelines from its whole record (what a start
did before, `ServedAssets.get` of each) and serving it from its rows'
summaries (`ServedAssets.open_stored`, detectors restored on first use).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from _fleet import asset_names, plugin_host, revolutions, seed_store, server_config
from _loadgen import Load, run_load, summary
from _machine import load_average, pinned
from _server_process import ServerProcess
from prometheus_client import CollectorRegistry

from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.served_assets import ServedAssets
from gearwatch.server.store import SqliteStateStore

__all__ = ["TARGET_START_SECONDS", "plot", "run", "start"]

BATCH = 16
TARGET_REVOLUTIONS = 33_000.0
TARGET_BYTES = 50_000.0
TARGET_START_SECONDS = 1.0


def _point(
    count: int,
    workdir: Path,
    payloads: list[bytes],
    cpus: tuple[int | None, int | None],
    quick: bool,
) -> dict[str, Any]:
    names = asset_names(count)
    state = workdir / f"scaling-{count}.sqlite"
    seed_store(state, "all", names)
    server_cpu, agent_cpu = cpus
    log = workdir / f"scaling-{count}.log"
    warmup, duration = (0.5, 1.0) if quick else (1.5, 3.0)
    with (
        ServerProcess(state, "all", log=log, cpu=server_cpu, max_workers=count + 16) as server,
        pinned(agent_cpu),
    ):
        restored_rss = server.rss_bytes()
        connected_rss: list[int] = []
        streaming_rss: list[int] = []

        def probe() -> float:
            streaming_rss.append(server.rss_bytes())
            return server.cpu_seconds()

        load = Load(server.grpc_target, names, BATCH, payloads, in_flight=1, drain=False)
        window = summary(
            run_load(
                load,
                warmup=warmup,
                duration=duration,
                probe=probe,
                on_connected=lambda: connected_rss.append(server.rss_bytes()),
            )
        )
        start_seconds = server.start_seconds
    state.unlink()
    return {
        "assets": count,
        "revolutions_per_cpu_second": window["revolutions_per_cpu_second"],
        "revolutions_per_second": window["revolutions_per_second"],
        "server_cpu_utilisation": window["server_cpu_utilisation"],
        "server_start_seconds": start_seconds,
        "rss_restored_bytes": restored_rss,
        "rss_connected_bytes": connected_rss[0],
        "rss_streaming_bytes": max(streaming_rss),
        "load_average": load_average(),
    }


def _empty_rss(workdir: Path, cpu: int | None) -> int:
    state = workdir / "scaling-empty.sqlite"
    with ServerProcess(state, "all", log=workdir / "scaling-empty.log", cpu=cpu) as server:
        return server.rss_bytes()


def run(*, quick: bool, workdir: Path, cpus: tuple[int | None, int | None]) -> dict[str, Any]:
    """Every fleet size in turn; memory per asset relative to an empty server."""
    sizes = (1, 10, 50) if quick else (1, 10, 100, 1000, 5000)
    payloads = [row.tobytes() for row in revolutions(64)]
    empty = _empty_rss(workdir, cpus[0])
    points = [_point(n, workdir, payloads, cpus, quick) for n in sizes]
    for p in points:
        n = p["assets"]
        for key in ("restored", "connected", "streaming"):
            p[f"rss_{key}_bytes_per_asset"] = (p[f"rss_{key}_bytes"] - empty) / n
    return {
        "batch": BATCH,
        "empty_server_rss_bytes": empty,
        "points": points,
        "start": start(quick=quick, workdir=workdir, cpu=cpus[0]),
    }


def _served(state: Path) -> tuple[ServedAssets, SqliteStateStore]:
    store = SqliteStateStore(state)
    config = server_config(state, "all")
    return ServedAssets(config, store, ServerMetrics(CollectorRegistry()), plugin_host()), store


def _whole_restore_seconds(state: Path, names: list[str]) -> float:
    """Seconds to restore every asset's pipelines from its whole record (the start before)."""
    served, store = _served(state)
    try:
        started = time.perf_counter()
        for name in names:
            served.get(name)
        return time.perf_counter() - started
    finally:
        store.close()


def _summary_start_seconds(state: Path) -> float | None:
    """Seconds to serve the fleet from its rows' summaries (None: the store cannot give them)."""
    served, store = _served(state)
    try:
        load_summaries = getattr(store, "load_summaries", None)
        if load_summaries is None:
            return None
        started = time.perf_counter()
        served.open_stored(load_summaries(), configured=())
        return time.perf_counter() - started
    finally:
        store.close()


def start(*, quick: bool, workdir: Path, cpu: int | None = None) -> dict[str, Any]:
    """The start with 1,000 and 5,000 restored assets: the server's, and both paths in-process."""
    points = []
    for count in (100, 500) if quick else (1000, 5000):
        names = asset_names(count)
        state = workdir / f"start-{count}.sqlite"
        seed_store(state, "all", names)
        log = workdir / f"start-{count}.log"
        with ServerProcess(state, "all", log=log, cpu=cpu) as server:
            server_start = server.start_seconds
        points.append(
            {
                "assets": count,
                "server_start_seconds": server_start,
                "whole_restore_seconds": _whole_restore_seconds(state, names),
                "summary_start_seconds": _summary_start_seconds(state),
                "load_average": load_average(),
            }
        )
        state.unlink()
    return {"target_seconds": TARGET_START_SECONDS, "points": points}


def plot(result: dict[str, Any], path: Path) -> None:
    """Throughput and memory per asset against the fleet size, with the targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = result["points"]
    sizes = [p["assets"] for p in points]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    left.plot(sizes, [p["revolutions_per_cpu_second"] for p in points], "o-", label="measured")
    left.axhline(TARGET_REVOLUTIONS, color="tab:red", ls="--", label="target 33,000")
    left.set(
        xscale="log",
        yscale="log",
        xlabel="assets streaming",
        ylabel="revolutions per server CPU second",
        title=f"Throughput, every stream busy: 3 detectors, {BATCH} rev/msg",
    )
    left.legend()
    for key, label in (
        ("rss_restored_bytes_per_asset", "restored: state + bookkeeping"),
        ("rss_connected_bytes_per_asset", "+ stream open: gRPC call, pool thread"),
        ("rss_streaming_bytes_per_asset", "+ saturated: a 16-rev message queued"),
    ):
        right.plot(sizes, [max(p[key], 1.0) / 1e3 for p in points], "o-", label=label)
    right.axhline(TARGET_BYTES / 1e3, color="tab:red", ls="--", label="target 50 kB")
    right.set(
        xscale="log",
        yscale="log",
        xlabel="assets",
        ylabel="server RSS per asset (kB)",
        title="Memory per asset (vs an empty server)",
    )
    right.legend()
    figure.savefig(path, dpi=110)
    plt.close(figure)

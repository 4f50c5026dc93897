"""Benchmark 3: latency from a frame's send to its metric, with 1,000 simulated assets.

What is measured, per message: from the moment the agent writes the
FrameBatch to its stream to the moment its Ack arrives back (both on the
agent's monotonic clock). The server updates the results board (what
``/metrics`` exposes) before it commits and acks, so when the Ack arrives the
frame's results are already visible to a scrape: send → ack is an upper bound
of send → metric, and it includes decoding, the detectors, the durable commit
(with its fsync) and the way back. A scraper polls
``gearwatch_last_revolution_timestamp_seconds`` during the window (the agents
stamp each frame with its send time) and checks that every frame acked before
a scrape started is on that scrape: the bound is verified, not assumed. It
scrapes every 5 s, as a Prometheus with a short interval would (in a run of
its own, as the scrapes slow the frames down): a scrape
costs the server real CPU at this fleet size (the exposition of every asset
is built, then filtered), so scraping faster would measure the scraper. The
server's own ``gearwatch_processing_latency_seconds`` histogram (from the
start of `Ingest.apply` to its end, without gRPC) is reported beside it, and
the wall time and server CPU of one full ``/metrics`` scrape of the fleet.

Each asset sends on a schedule, as a gearbox does; two loads:

* ``within_capacity``: the fleet sends half of what this server sustains
  (measured first, in the same run, with 8 of the assets sending as fast as
  acks allow): the latency of a server that keeps up, what the target is
  about; ``within_capacity_scraped`` is the same load with the scraper
  running, which shows what building the exposition costs the frames;
* ``nominal``: every gearbox at 1000 rpm (16.7 revolutions per second,
  1200 samples per revolution, 8 revolutions per message: the agent's
  0.5 s latency bound at that speed), one message in flight per stream. If
  the server cannot keep up, the latency is the queue's (it grows with the
  run), and the report says so with the throughput achieved.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from _fleet import asset_names, revolutions, seed_store
from _loadgen import Load, Window, run_load, summary
from _machine import load_average, pinned
from _scrape import Scraper, bucket_quantile, fetch, histogram_buckets
from _server_process import ServerProcess

__all__ = ["LOADS", "TARGET_P99_MS", "run"]

TARGET_P99_MS = 100.0
NOMINAL_RPM = 1000.0
REVOLUTIONS_PER_MESSAGE = 8
"""The agent batches 16 with a 0.5 s bound: at 1000 rpm a message leaves every 8 revolutions."""

LOADS = ("within_capacity", "within_capacity_scraped", "nominal")
"""The scheduled runs, in the order they run (the saturated one last: it leaves a queue)."""

_PROBE_ASSETS = 8
_SCRAPE_INTERVAL_SECONDS = 5.0
_HISTOGRAM = "gearwatch_processing_latency_seconds"
_TIMESTAMP_FAMILY = "gearwatch_last_revolution_timestamp_seconds"


def _scrape_check(window: Window, scraper: Scraper) -> dict[str, int]:
    """Count (scrape, asset) pairs where a frame acked before the scrape began was missing."""
    checked = missing = 0
    for scrape in scraper.scrapes:
        for asset, acks in window.acks.items():
            before = [stamp for acked, stamp in acks if acked < scrape.started]
            if not before:
                continue
            checked += 1
            if scrape.values.get(asset, float("-inf")) < before[-1] / 1e9 - 1e-6:
                missing += 1
    return {"scrapes": len(scraper.scrapes), "checked": checked, "missing": missing}


def _server_histogram(server: ServerProcess) -> dict[float, float]:
    text, _ = fetch(server.metrics_url, (f"{_HISTOGRAM}_bucket",))
    return histogram_buckets(text, _HISTOGRAM)


def _scheduled(
    server: ServerProcess, load: Load, *, warmup: float, duration: float, scrape: bool
) -> dict[str, Any]:
    """One scheduled run, with or without the scraper, and the server histogram around it."""
    interval = min(_SCRAPE_INTERVAL_SECONDS, duration / 3)
    scraper = Scraper(server.metrics_url, _TIMESTAMP_FAMILY, interval=interval)
    before = _server_histogram(server)
    if scrape:
        scraper.start()
    try:
        window = run_load(
            load, warmup=warmup, duration=duration, probe=server.cpu_seconds, keep_acks=scrape
        )
    finally:
        scraper.stop()
    after = _server_histogram(server)
    offered = len(load.assets) * (load.rate_per_asset or 0.0)
    result = summary(window)
    result.update(
        {
            "offered_revolutions_per_second": offered,
            "kept_up": window.late_sends == 0 and result["revolutions_per_second"] > 0.95 * offered,
            "scrape_interval_seconds": interval if scrape else None,
            "scrape_check": _scrape_check(window, scraper) if scrape else None,
            "server_processing_p50_ms_at_most": _ms(bucket_quantile(before, after, 0.50)),
            "server_processing_p99_ms_at_most": _ms(bucket_quantile(before, after, 0.99)),
        }
    )
    return result


def _full_scrape(server: ServerProcess) -> dict[str, float]:
    """Wall time, server CPU and size of one unfiltered scrape of the whole fleet."""
    cpu = server.cpu_seconds()
    text, seconds = fetch(server.metrics_url)
    return {
        "seconds": seconds,
        "server_cpu_seconds": server.cpu_seconds() - cpu,
        "bytes": len(text.encode()),
    }


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else 1e3 * seconds


def run(*, quick: bool, workdir: Path, cpus: tuple[int | None, int | None]) -> dict[str, Any]:
    """Capacity probe, then the two scheduled loads; p50/p99 and the target check."""
    assets, warmup, duration = (20, 0.5, 2.0) if quick else (1000, 2.0, 10.0)
    names = asset_names(assets)
    state = workdir / "latency.sqlite"
    seed_store(state, "all", names)
    payloads = [row.tobytes() for row in revolutions(64)]
    server_cpu, agent_cpu = cpus
    out: dict[str, Any] = {"assets": assets, "load_average_before": load_average()}
    log = workdir / "latency.log"
    with (
        ServerProcess(state, "all", log=log, cpu=server_cpu, max_workers=assets + 16) as server,
        pinned(agent_cpu),
    ):
        out["server_start_seconds"] = server.start_seconds
        batch = REVOLUTIONS_PER_MESSAGE
        probe = Load(server.grpc_target, names[:_PROBE_ASSETS], batch, payloads, in_flight=4)
        capacity = summary(
            run_load(probe, warmup=warmup, duration=duration / 2, probe=server.cpu_seconds)
        )
        out["capacity"] = capacity
        rate = capacity["revolutions_per_second"] * 0.5 / assets
        load = Load(server.grpc_target, names, batch, payloads, rate_per_asset=rate, in_flight=4)
        for name, scrape in (("within_capacity", False), ("within_capacity_scraped", True)):
            out[name] = _scheduled(server, load, warmup=warmup, duration=duration, scrape=scrape)
        out["full_scrape"] = _full_scrape(server)  # idle now: the queue drained
        load = Load(
            server.grpc_target,
            names,
            batch,
            payloads,
            rate_per_asset=NOMINAL_RPM / 60.0,
            in_flight=1,
            drain=False,
        )
        out["nominal"] = _scheduled(
            server, load, warmup=warmup, duration=duration / 2, scrape=False
        )
    out["target_p99_ms"] = TARGET_P99_MS
    for name in LOADS:
        p99 = out[name]["latency_p99_ms"]
        out[name]["target_met"] = p99 is not None and p99 < TARGET_P99_MS
    out["load_average_after"] = load_average()
    return out

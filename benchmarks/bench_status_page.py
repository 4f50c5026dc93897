"""Benchmark: the status page at ``/`` of a 1,000-asset server, against a /metrics scrape of it.

A results board of ``--assets`` monitoring assets with the default pipeline's
four detectors (every value set, a sixth of them flagged), served by the real
metrics endpoint with its status page, on loopback. Measured, as CPU seconds
of this process (server and client threads alike, `time.process_time`),
medians of ``--repeats``:

* **sample**: one sample of the fleet (``status()`` rows plus a restricted
  collect of the registry by metric name, and one point of every trend), what
  the page's thread does every 10 s;
* **render**: the fleet table of all the assets on one page, and of the first
  page of `ASSETS_PER_PAGE` (what ``/`` serves), fresh after a sample;
* **cached**: ``GET /`` again within the same sample (what every further
  reader or a refresh before the next sample costs);
* **asset page**: ``GET /asset/ID`` of an asset whose evidence ring is full
  (32 records with a 1,200-sample TSA and its order spectrum each).

**Baseline in the same run**: ``GET /metrics`` of the same fleet (the board's
cached exposition, what Prometheus costs every scrape). Each figure is
printed with its ratio to it.

    python benchmarks/bench_status_page.py [--assets 1000] [--repeats 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.evidence import encode_record, plain
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.metrics_http import start_metrics_http
from gearwatch.server.pipeline import Scored
from gearwatch.server.status_page import ASSETS_PER_PAGE, StatusPage

__all__ = ["run"]

DETECTORS = ("optimal_filter", "kurtosis", "cepstrum", "gear_health")
SAMPLES_PER_REV = 1200


def _results(i: int, flagged: bool) -> DetectorResults:
    score = 1.0 + (i % 97) / 10.0
    return DetectorResults(
        phase=Phase.MONITORING,
        score=np.array([score]),
        threshold=5.0,
        cdd=np.array([int(flagged)], dtype=np.int8),
        extras={"residual_variance": np.array([score])},
        severity=np.array([score / 5.0]),
    )


def _evidence_ring(asset: str) -> list[bytes]:
    """A full ring: summary, 32 flag records with TSA evidence, one trend per detector."""
    rng = np.random.default_rng(0)
    tsa = np.sin(np.linspace(0, 40 * np.pi, SAMPLES_PER_REV)) + 0.1 * rng.standard_normal(
        SAMPLES_PER_REV
    )
    evidence = plain(
        {
            "kind": "tsa",
            "tsa": tsa,
            "residual": tsa * 0.1,
            "difference": tsa * 0.05,
            "orders": np.abs(np.fft.rfft(tsa))[: SAMPLES_PER_REV // 2] / SAMPLES_PER_REV,
            "mesh_orders": [20, 40, 60],
        }
    )
    summary = {"type": "summary", "asset": asset, "flagged": 900, "max_records": 32}
    flags = [
        {
            "type": "flag",
            "asset": asset,
            "detector": DETECTORS[k % 4],
            "revolution": 256 * k,
            "timestamp": time.time() - 60 * (32 - k),
            "score": 9.0,
            "threshold": 5.0,
            "severity": 1.8,
            "evidence_revolution": 256 * k,
            "evidence": evidence,
        }
        for k in range(32)
    ]
    trends = [
        {
            "type": "trend",
            "detector": d,
            "revolution": list(range(0, 512 * 16, 16)),
            "score": plain(rng.random(512) * 8),
            "threshold": [5.0] * 512,
            "cdd": [0] * 512,
        }
        for d in DETECTORS
    ]
    return [encode_record(r) for r in (summary, *flags, *trends)]


class _Fleet:
    """A `StatusSource` over a board of ``count`` assets: its rows, and one full evidence ring."""

    def __init__(self, count: int) -> None:
        self.metrics = ServerMetrics(CollectorRegistry())
        self.rows: list[AssetStatusData] = []
        now = time.time()
        for i in range(count):
            asset = f"gearbox-{i:05d}"
            flagged = i % 6 == 0
            self.metrics.board.ensure_asset(asset, DETECTORS)
            scored = [Scored(d, 0, _results(i, flagged)) for d in DETECTORS]
            self.metrics.board.record(asset, scored, [], 10_000, now)
            detectors = tuple(
                DetectorStatusData(d, "monitoring", 1.0, 5.0, int(flagged)) for d in DETECTORS
            )
            self.rows.append(AssetStatusData(asset, 10_000, 10_000, detectors))
        self.ring = _evidence_ring(self.rows[0].asset)

    def status(self) -> list[AssetStatusData]:
        return list(self.rows)

    def evidence(self, asset: str) -> list[bytes] | None:
        return self.ring if asset == self.rows[0].asset else []


def _cpu(job: Callable[[], object], repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        started = time.process_time()
        out = job()
        times.append(time.process_time() - started)
    return statistics.median(times), out


def _fresh_render(target: StatusPage) -> tuple[float, bytes]:
    """CPU seconds and bytes of the first fleet page rendered right after a new sample."""
    target.sample()
    started = time.process_time()
    body = target.fleet(1)
    return time.process_time() - started, body


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=60) as response:
        body: bytes = response.read()
    return body


def run(*, assets: int = 1000, repeats: int = 5) -> dict[str, Any]:
    """The figures, in CPU seconds and bytes, with their ratios to a /metrics scrape."""
    fleet = _Fleet(assets)
    page = StatusPage(fleet.metrics.registry, version="bench", sample_seconds=3600.0)
    whole = StatusPage(
        fleet.metrics.registry, version="bench", sample_seconds=3600.0, per_page=assets
    )
    server, port = start_metrics_http(
        "127.0.0.1:0", fleet.metrics.registry, board=fleet.metrics.collector, status=page
    )
    base = f"http://127.0.0.1:{port}/"
    load_before = os.getloadavg()
    try:
        page.attach(fleet)
        whole._source = fleet  # sampled by hand below
        scrape, metrics_body = _cpu(lambda: _get(base + "metrics"), repeats)
        sample, _ = _cpu(page.sample, repeats)

        renders_all = [_fresh_render(whole) for _ in range(repeats)]
        renders_page = [_fresh_render(page) for _ in range(repeats)]
        all_body, page_body = renders_all[-1][1], renders_page[-1][1]
        _get(base)
        cached, _ = _cpu(lambda: _get(base), repeats)
        asset_url = base + f"asset/{fleet.rows[0].asset}"

        def asset_fresh() -> bytes:
            page._assets.clear()  # as after a new sample
            return _get(asset_url)

        asset_cpu, asset_body = _cpu(asset_fresh, repeats)
    finally:
        page.stop()
        server.stop()
    assert isinstance(metrics_body, bytes) and isinstance(asset_body, bytes)
    render_all = statistics.median(seconds for seconds, _ in renders_all)
    render_page = statistics.median(seconds for seconds, _ in renders_page)
    return {
        "assets": assets,
        "detectors_per_asset": len(DETECTORS),
        "repeats": repeats,
        "metrics_scrape_cpu_seconds": scrape,
        "metrics_scrape_bytes": len(metrics_body),
        "sample_cpu_seconds": sample,
        "render_all_assets_cpu_seconds": render_all,
        "render_all_assets_bytes": len(all_body),
        "render_first_page_cpu_seconds": render_page,
        "render_first_page_bytes": len(page_body),
        "assets_per_page": ASSETS_PER_PAGE,
        "cached_page_cpu_seconds": cached,
        "asset_page_cpu_seconds": asset_cpu,
        "asset_page_bytes": len(asset_body),
        "evidence_ring_bytes": sum(map(len, fleet.ring)),
        "trend_bytes": page.trends.nbytes(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
    }


def _print(r: dict[str, Any]) -> None:
    scrape = r["metrics_scrape_cpu_seconds"]

    def line(name: str, seconds: float, size: int | None = None) -> None:
        shown = "" if size is None else f", {size / 1000:,.0f} kB"
        print(
            f"{name:<44} {seconds * 1000:8.1f} ms CPU{shown:>12}  {seconds / scrape:6.2f}× a scrape"
        )

    print(
        f"{r['assets']:,} assets × {r['detectors_per_asset']} detectors, "
        f"medians of {r['repeats']}, load {r['load_average_before'][0]:.1f}"
    )
    line("baseline: GET /metrics", scrape, r["metrics_scrape_bytes"])
    line("sample (status, /metrics?name[]=, trends)", r["sample_cpu_seconds"])
    line(
        f"render: all {r['assets']:,} assets on one page",
        r["render_all_assets_cpu_seconds"],
        r["render_all_assets_bytes"],
    )
    line(
        f"render: first page ({r['assets_per_page']} assets)",
        r["render_first_page_cpu_seconds"],
        r["render_first_page_bytes"],
    )
    line("GET / again within the sample (cached)", r["cached_page_cpu_seconds"])
    line("GET /asset/ID, full evidence ring", r["asset_page_cpu_seconds"], r["asset_page_bytes"])
    print(
        f"trend rings: {r['trend_bytes'] / r['assets'] / 1000:.1f} kB per asset (allocated in "
        f"full); the asset page's evidence ring: {r['evidence_ring_bytes'] / 1e6:.1f} MB"
    )


def main() -> None:
    """Parse the options, run, print, and optionally write the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--assets", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = parser.parse_args()
    results = run(assets=args.assets, repeats=args.repeats)
    _print(results)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

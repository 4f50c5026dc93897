"""Benchmark 4: memory per asset: detector state and server bookkeeping, in memory and on disk.

The server's ingest (`Ingest`, with its state store, results board and plugin
host, as `ServerApp` builds it) restores a fleet of monitoring assets from a
seeded store, and then takes one 16-revolution block per asset, so every
detector holds what it holds in steady state (the cepstrum its window of past
revolutions, the filters their memory, the board each asset's latest values).
``tracemalloc`` counts the Python and numpy memory allocated from before the
ingest was built to after the blocks, divided by the number of assets; the
allocation sites are grouped into detector state (``plugins/``), server
bookkeeping (``server/``) and the rest (the JSON decoder's lists and dicts the
state keeps, numpy internals), and the server's share is split by part: the
evidence store (``server/evidence*.py``: trends and flagged records), the
sensor-fault checks (``server/sensor_faults/``), the metrics board and its
rendered lines (``server/metrics*``), and the pipelines, slots and served
assets. The same is measured in the same run for the no-op
pipeline: what an asset costs the server whatever its detectors.

The evidence is measured a second time once its trends are full (in the
evidence store alone, fed as the server feeds it, `EVIDENCE_BLOCKS` blocks
per asset): a trend grows to its share of the fleet budget
(`gearwatch.server.evidence.FLEET_TREND_BYTES`) and then halves, so that is
the evidence's steady state, where one block is its state at start.

The persisted state per asset is what the store writes for it (its row and
parts, `gearwatch.server.record_codec`). A gRPC stream per connected agent is
not counted here: the scaling benchmark measures the whole server process's
resident memory per connected asset.
"""

from __future__ import annotations

import gc
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from _fleet import asset_names, plugin_host, revolutions, seed_store, server_config
from prometheus_client import CollectorRegistry

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.evidence import EvidenceStore
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import Scored
from gearwatch.server.store import SqliteStateStore

__all__ = ["TARGET_BYTES", "run"]

TARGET_BYTES = 50_000
BLOCK = 16
EVIDENCE_BLOCKS = 2 * 512 // BLOCK
"""Blocks after which a trend sampling every revolution has filled 512 samples and halved."""
_TOP = 8


def _group(filename: str) -> str:
    if "/plugins/" in filename:
        return "detector_state"
    if "/server/" in filename:
        return "server_bookkeeping"
    return "other"


def _server_part(filename: str) -> str | None:
    """The part of the server an allocation site is in (None: not the server's)."""
    if "/server/" not in filename or "/plugins/" in filename:
        return None
    if "/server/evidence" in filename:
        return "evidence"
    if "/server/sensor_faults/" in filename:
        return "sensor_faults"
    if "/server/metrics" in filename:
        return "metrics"
    return "pipelines_and_served_assets"


def _frames(asset: str, first: int, samples: np.ndarray) -> list[ValidFrame]:
    now = time.time()
    return [
        ValidFrame(asset=asset, sequence=first + i, timestamp=now, speed_rpm=1000.0, samples=row)
        for i, row in enumerate(samples)
    ]


def _measure(pipeline: str, count: int, workdir: Path) -> dict[str, Any]:
    """Traced bytes per asset after restore + one block each, split by part."""
    names = asset_names(count)
    state = workdir / f"memory-{pipeline}.sqlite"
    persisted = seed_store(state, pipeline, names)
    samples = revolutions(BLOCK, seed=2).astype(np.float64)
    for row in samples:
        row.flags.writeable = False
    config = server_config(state, pipeline)
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    traced_before = tracemalloc.get_traced_memory()[0]
    store = SqliteStateStore(state)
    ingest = Ingest(config, store, ServerMetrics(CollectorRegistry()), plugin_host())
    for name in names:
        committed = ingest.open_assets([name])[name]
        first = 0 if committed is None else committed + 1
        ingest.apply(name, _frames(name, first, samples))
    gc.collect()
    traced = tracemalloc.get_traced_memory()[0] - traced_before
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    groups: dict[str, float] = {}
    server: dict[str, float] = {}
    for stat in after.compare_to(before, "filename"):
        filename = stat.traceback[0].filename
        key = _group(filename)
        groups[key] = groups.get(key, 0.0) + stat.size_diff / count
        part = _server_part(filename)
        if part is not None:
            server[part] = server.get(part, 0.0) + stat.size_diff / count
    lines = [
        {
            "where": f"{s.traceback[0].filename}:{s.traceback[0].lineno}",
            "bytes": s.size_diff / count,
        }
        for s in after.compare_to(before, "lineno")[:_TOP]
    ]
    ingest.close()
    store.close()
    state.unlink()
    return {
        "traced_bytes_per_asset": traced / count,
        "by_group_bytes_per_asset": groups,
        "server_bytes_per_asset": server,
        "top_lines_bytes_per_asset": lines,
        "persisted_state_bytes_per_asset": persisted,
    }


def _evidence_filled(count: int) -> dict[str, Any]:
    """The evidence store's trend bytes per asset after one block, and once the trends are full.

    Four detectors' rows with eight extras each (the most a trend follows),
    one 16-revolution block per asset, then `EVIDENCE_BLOCKS` in all. The
    trends sample every revolution here (``trend_every=1``) so they fill in
    64 blocks rather than 512; a full trend holds the same bytes at any
    spacing: its share of the fleet budget.
    """
    store = EvidenceStore(trend_every=1)
    detectors = ("optimal_filter", "kurtosis", "cepstrum", "gear_health")
    slots = [SimpleNamespace(name=name, plugin=name, detector=None) for name in detectors]
    score = np.random.default_rng(3).uniform(0.5, 1.5, BLOCK)
    results = DetectorResults(
        phase=Phase.MONITORING,
        score=score,
        threshold=2.0,
        cdd=np.zeros(BLOCK, dtype=np.int8),
        extras={f"x{k}": score * k for k in range(8)},
    )

    def feed(blocks: range) -> float:
        for b in blocks:
            pipeline = SimpleNamespace(slots=slots, revolutions=(b + 1) * BLOCK)
            scored = [Scored(name, b * BLOCK, results) for name in detectors]
            for i in range(count):
                store.observe(f"gb-{i}", pipeline, scored)  # type: ignore[arg-type]
        return store.memory()["trend_bytes"] / count

    return {
        "after_one_block_trend_bytes_per_asset": feed(range(1)),
        "filled_trend_bytes_per_asset": feed(range(1, EVIDENCE_BLOCKS)),
        "fleet_trend_bytes": store.fleet_trend_bytes,
    }


def run(*, quick: bool, workdir: Path) -> dict[str, Any]:
    """Traced memory per asset, default and no-op pipelines; the evidence once filled."""
    count = 50 if quick else 1000
    default = _measure("all", count, workdir)
    noop = _measure("noop", count, workdir)
    per_asset = default["traced_bytes_per_asset"]
    return {
        "assets": count,
        **default,
        "noop_pipeline": noop,
        "evidence": _evidence_filled(count),
        "target_bytes": TARGET_BYTES,
        "target_met": per_asset < TARGET_BYTES,
    }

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
state keeps, numpy internals). The persisted state per asset is what the store
writes for it (its row and parts, `gearwatch.server.record_codec`). A gRPC
stream per connected agent (a pool thread and its call) is not counted here:
the scaling benchmark measures the whole server process's resident memory per
connected asset.
"""

from __future__ import annotations

import gc
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
from _fleet import asset_names, plugin_host, revolutions, seed_store, server_config
from prometheus_client import CollectorRegistry

from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.store import SqliteStateStore

__all__ = ["TARGET_BYTES", "run"]

TARGET_BYTES = 50_000
BLOCK = 16
_TOP = 8


def _group(filename: str) -> str:
    if "/plugins/" in filename:
        return "detector_state"
    if "/server/" in filename:
        return "server_bookkeeping"
    return "other"


def _frames(asset: str, first: int, samples: np.ndarray) -> list[ValidFrame]:
    now = time.time()
    return [
        ValidFrame(asset=asset, sequence=first + i, timestamp=now, speed_rpm=1000.0, samples=row)
        for i, row in enumerate(samples)
    ]


def run(*, quick: bool, workdir: Path) -> dict[str, Any]:
    """Traced memory per asset after restore + one block each; persisted bytes per asset."""
    count = 50 if quick else 1000
    names = asset_names(count)
    state = workdir / "memory.sqlite"
    persisted = seed_store(state, "all", names)
    samples = revolutions(BLOCK, seed=2).astype(np.float64)
    for row in samples:
        row.flags.writeable = False
    config = server_config(state, "all")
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
    for stat in after.compare_to(before, "filename"):
        key = _group(stat.traceback[0].filename)
        groups[key] = groups.get(key, 0.0) + stat.size_diff / count
    lines = [
        {
            "where": f"{s.traceback[0].filename}:{s.traceback[0].lineno}",
            "bytes": s.size_diff / count,
        }
        for s in after.compare_to(before, "lineno")[:_TOP]
    ]
    store.close()
    per_asset = traced / count
    return {
        "assets": count,
        "traced_bytes_per_asset": per_asset,
        "by_group_bytes_per_asset": groups,
        "top_lines_bytes_per_asset": lines,
        "persisted_state_bytes_per_asset": persisted,
        "target_bytes": TARGET_BYTES,
        "target_met": per_asset < TARGET_BYTES,
    }

"""Benchmark 6: what a committed batch writes, and how many assets share one fsync.

The server's `Ingest` (exclusive SQLite store, as `ServerApp` opens it) restores a
seeded fleet of monitoring assets; then 8 threads (streams) each feed their
share of the assets 16-revolution blocks of fresh simulated revolutions, as
fast as the commits allow. The store's own counters
(`SqliteStateStore.write_stats`) give the bytes of state written per asset and
batch (the row and whichever parts changed: `gearwatch.server.record_codec`)
and the records per transaction (the group commit: one fsync each).
**Baseline in the same run**: the bytes of the same record written whole as
schema 2 did (`AssetState.to_json`, one row per commit). Measured for the
default pipeline, the optimal filter alone and the no-op pipeline.
**Target**: ≤ 2 kB per asset and batch in the default pipeline (issue #12).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from _fleet import asset_names, plugin_host, revolutions, seed_store, server_config
from numpy.typing import NDArray
from prometheus_client import CollectorRegistry

from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.store import SqliteStateStore

__all__ = ["TARGET_BYTES", "run"]

TARGET_BYTES = 2_000
BLOCK = 16
STREAMS = 8
PIPELINES = ("all", "optimal_filter", "noop")


def _feed(ingest: Ingest, assets: Sequence[str], pool: NDArray[np.float64], batches: int) -> None:
    """Each asset of ``assets`` takes ``batches`` blocks, in turn, like one agent stream."""
    position = {a: (ingest.open_assets([a])[a] or 0) + 1 for a in assets}
    for b in range(batches):
        rows = pool[(b * BLOCK) % (len(pool) - BLOCK) :][:BLOCK]
        for asset in assets:
            now = time.time()
            first = position[asset]
            frames = [ValidFrame(asset, first + i, now, 1000.0, row) for i, row in enumerate(rows)]
            ingest.apply(asset, frames)
            position[asset] = first + BLOCK


def _measure(pipeline: str, count: int, batches: int, workdir: Path) -> dict[str, Any]:
    names = asset_names(count)
    path = workdir / f"commit-{pipeline}.sqlite"
    seed_store(path, pipeline, names)
    pool = revolutions(BLOCK * (batches + 1), seed=3).astype(np.float64)
    with SqliteStateStore(path, exclusive=True) as store:
        ingest = Ingest(
            server_config(path, pipeline), store, ServerMetrics(CollectorRegistry()), plugin_host()
        )
        before = store.write_stats()
        started = time.process_time()
        shares = [names[i::STREAMS] for i in range(STREAMS)]
        threads = [threading.Thread(target=_feed, args=(ingest, s, pool, batches)) for s in shares]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        cpu = time.process_time() - started
        after = store.write_stats()
        record = store.load(names[0])
    assert record is not None and record.state is not None
    records = after.records - before.records
    written = after.state_bytes - before.state_bytes
    return {
        "assets": count,
        "batches_per_asset": batches,
        "records": records,
        "transactions": after.transactions - before.transactions,
        "records_per_transaction": records / max(1, after.transactions - before.transactions),
        "bytes_per_asset_batch": written / records,
        "whole_record_bytes": len(record.state.to_json().encode()),
        "cpu_us_per_revolution": cpu / (records * BLOCK) * 1e6,
    }


def run(*, quick: bool, workdir: Path) -> dict[str, Any]:
    """Bytes per asset and batch and records per fsync, for each pipeline."""
    count, batches = (16, 3) if quick else (64, 8)
    results = {p: _measure(p, count, batches, workdir) for p in PIPELINES}
    written = results["all"]["bytes_per_asset_batch"]
    return {
        "pipelines": results,
        "target_bytes": TARGET_BYTES,
        "target_met": written <= TARGET_BYTES,
    }

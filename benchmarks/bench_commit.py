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

What the default pipeline's detectors add is the figure less the no-op
pipeline's (the server's own row): ``detector_bytes_per_asset_batch``. Most
of it is ``gear_health``'s sum of the window in progress (1,200 float64, 12.8
kB packed), which a restart needs to continue exactly and which is empty only
when a batch ends on a window boundary (every 16 revolutions the detector has
seen, counted from the first; a revolution the sensor-fault screen keeps
from it shifts the boundaries, as two ``missed_pulse`` revolutions of the
first batch do here). ``at_window_end`` measures the default pipeline again
after feeding each asset (unmeasured) to the end of its window in progress,
so that every batch ends on a boundary: the detectors then add their rows
alone.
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


def _feed(
    ingest: Ingest,
    assets: Sequence[str],
    pool: NDArray[np.float64],
    batches: int,
    block: int = BLOCK,
) -> None:
    """Each asset of ``assets`` takes ``batches`` blocks, in turn, like one agent stream."""
    position = {a: (ingest.open_assets([a])[a] or 0) + 1 for a in assets}
    for b in range(batches):
        rows = pool[(b * block) % (len(pool) - block) :][:block]
        for asset in assets:
            now = time.time()
            first = position[asset]
            frames = [ValidFrame(asset, first + i, now, 1000.0, row) for i, row in enumerate(rows)]
            ingest.apply(asset, frames)
            position[asset] = first + block


def _to_window_end(store: SqliteStateStore, asset: str) -> int:
    """Revolutions ``asset``'s ``gear_health`` needs to end its window (16: it is at an end)."""
    record = store.load(asset)
    assert record is not None and record.state is not None
    slot = record.state.slot("gear_health")
    assert slot is not None
    stream = slot.detector_state["model"]["stream"]
    averaging = stream["block"]["averager"] if stream["block"] else stream["averager"]
    return BLOCK - int(averaging["seen"]) % BLOCK or BLOCK


def _measure(
    pipeline: str, count: int, batches: int, workdir: Path, lead: bool = False
) -> dict[str, Any]:
    """Bytes per asset and batch of ``pipeline``.

    With ``lead``, each asset is first fed (unmeasured) to the end of its
    ``gear_health`` window in progress.
    """
    names = asset_names(count)
    path = workdir / f"commit-{pipeline}-{lead}.sqlite"
    seed_store(path, pipeline, names)
    pool = revolutions(BLOCK * (batches + 1), seed=3).astype(np.float64)
    with SqliteStateStore(path, exclusive=True) as store:
        ingest = Ingest(
            server_config(path, pipeline), store, ServerMetrics(CollectorRegistry()), plugin_host()
        )
        for asset in names if lead else ():
            # the sensor-fault screen may keep revolutions from the detectors (the first
            # after a restart, here): one batch first, then feed until the window ends
            _feed(ingest, [asset], pool, 1)
            for _ in range(4):
                missing = _to_window_end(store, asset)
                if missing == BLOCK:
                    break
                _feed(ingest, [asset], pool, 1, block=missing)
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
    at_window_end = _measure("all", count, batches, workdir, lead=True)
    written = results["all"]["bytes_per_asset_batch"]
    server = results["noop"]["bytes_per_asset_batch"]
    return {
        "pipelines": results,
        "at_window_end": at_window_end,
        "detector_bytes_per_asset_batch": {
            "as_fed": written - server,
            "at_window_end": at_window_end["bytes_per_asset_batch"] - server,
        },
        "target_bytes": TARGET_BYTES,
        "target_met": written <= TARGET_BYTES,
    }

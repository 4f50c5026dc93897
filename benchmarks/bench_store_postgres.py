"""Benchmark: commits and revolutions per second on PostgreSQL against SQLite, same run.

Two measures, each on both stores with the same fleet (seeded learned and
monitoring with the default pipeline, `_fleet.seed_store`) and 8 streams:

* **store**: each stream commits its assets' records (the default pipeline's
  state, a fresh sequence number each time) as fast as the store takes
  them; commits per second and records per transaction (group commit).
* **ingest**: the server's `Ingest` over the store, each stream feeding its
  share of the assets 16-revolution blocks of simulated revolutions, as
  `bench_commit` does; commits and revolutions per second of one replica.

PostgreSQL is the throwaway cluster of ``tests/server/postgres_cluster.py``
(``initdb`` in a temporary folder, unix socket, default settings:
``fsync=on``, ``synchronous_commit=on``), or ``--url`` of an existing
database. The figures are printed, with PostgreSQL's as a ratio of
SQLite's. Run from the repository root::

    PYTHONPATH=. python benchmarks/bench_store_postgres.py [--quick] [--url URL]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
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
from gearwatch.server.store_api import StateStore
from gearwatch.server.store_postgres import PostgresStateStore

__all__ = ["run"]

BLOCK = 16
STREAMS = 8
PIPELINE = "all"


@contextmanager
def _database(url: str | None) -> Iterator[str]:
    """``url``, or a database of a throwaway cluster stopped at the end."""
    if url is not None:
        yield url
        return
    try:
        from tests.server.postgres_cluster import start_cluster, stop_cluster
    except ImportError as exc:
        raise SystemExit(
            f"run from the repository root with PYTHONPATH=. (or give --url): {exc}"
        ) from None
    cluster = start_cluster(Path(tempfile.mkdtemp(prefix="gearwatch-bench-pg-")))
    try:
        yield cluster.url(cluster.new_database())
    finally:
        stop_cluster(cluster)


def _threads(work: Callable[[Sequence[str]], None], names: Sequence[str]) -> float:
    """Run ``work`` on each stream's share of ``names`` in its own thread; the wall seconds."""
    shares = [names[i::STREAMS] for i in range(STREAMS)]
    threads = [threading.Thread(target=work, args=(s,)) for s in shares]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return time.perf_counter() - started


def _copy_fleet(seeded: Path, store: StateStore, names: Sequence[str]) -> None:
    """The seeded fleet of the SQLite file ``seeded`` into ``store`` (if it is not that file)."""
    with SqliteStateStore(seeded) as source:
        records = source.load_all()
    for name in names:
        record = records[name]
        assert record.state is not None and record.last_sequence is not None
        store.commit(name, record.last_sequence, record.state, record.revolutions)


def _store_only(store: StateStore, names: Sequence[str], commits: int) -> dict[str, Any]:
    """Each stream commits its assets' records ``commits`` times, as fast as they go."""
    records = {name: store.load(name) for name in names}

    def work(share: Sequence[str]) -> None:
        for step in range(1, commits + 1):
            for name in share:
                record = records[name]
                assert record is not None and record.state is not None
                assert record.last_sequence is not None
                state = dataclasses.replace(record.state, revolutions=record.revolutions + step)
                store.commit(name, record.last_sequence + step * BLOCK, state, state.revolutions)

    stats_before = _stats(store)
    seconds = _threads(work, names)
    transactions = _stats(store) - stats_before
    done = len(names) * commits
    return {
        "commits": done,
        "seconds": seconds,
        "commits_per_second": done / seconds,
        "records_per_transaction": done / max(1, transactions),
    }


def _stats(store: StateStore) -> int:
    stats = getattr(store, "write_stats", None)
    return 0 if stats is None else int(stats().transactions)


def _ingest(store: StateStore, seeded: Path, names: Sequence[str], batches: int) -> dict[str, Any]:
    """The server's ingest over ``store``: revolutions and commits per second of one replica."""
    ingest = Ingest(
        server_config(seeded, PIPELINE), store, ServerMetrics(CollectorRegistry()), plugin_host()
    )
    pool: NDArray[np.float64] = revolutions(BLOCK * (batches + 1), seed=3).astype(np.float64)

    def work(share: Sequence[str]) -> None:
        position = {a: (ingest.open_assets([a])[a] or 0) + 1 for a in share}
        for b in range(batches):
            rows = pool[(b * BLOCK) % (len(pool) - BLOCK) :][:BLOCK]
            for asset in share:
                now = time.time()
                first = position[asset]
                frames = [
                    ValidFrame(asset, first + i, now, 1000.0, row) for i, row in enumerate(rows)
                ]
                ingest.apply(asset, frames)
                position[asset] = first + BLOCK

    seconds = _threads(work, names)
    commits = len(names) * batches
    return {
        "commits_per_second": commits / seconds,
        "revolutions_per_second": commits * BLOCK / seconds,
        "seconds": seconds,
    }


def _measure(
    name: str, opener: Callable[[], StateStore], seeded: Path, names: Sequence[str], quick: bool
) -> dict[str, Any]:
    commits, batches = (5, 3) if quick else (30, 8)
    store = opener()
    try:
        if name != "sqlite":
            _copy_fleet(seeded, store, names)
        return {
            "store": _store_only(store, names, commits),
            "ingest": _ingest(store, seeded, names, batches),
        }
    finally:
        store.close()


def run(*, quick: bool, workdir: Path, url: str | None = None) -> dict[str, Any]:
    """Both measures on SQLite and PostgreSQL, and PostgreSQL's figures as ratios of SQLite's."""
    count = 16 if quick else 64
    names = asset_names(count)
    results: dict[str, Any] = {"assets": count, "streams": STREAMS, "pipeline": PIPELINE}
    with _database(url) as database:
        for kind in ("sqlite", "postgresql"):
            seeded = workdir / f"store-{kind}.sqlite"
            seed_store(seeded, PIPELINE, names)
            opener: Callable[[], StateStore] = (
                functools.partial(SqliteStateStore, seeded, exclusive=True)
                if kind == "sqlite"
                else functools.partial(PostgresStateStore, database)
            )
            results[kind] = _measure(kind, opener, seeded, names, quick)
    results["ratio_postgresql_to_sqlite"] = {
        "store_commits_per_second": results["postgresql"]["store"]["commits_per_second"]
        / results["sqlite"]["store"]["commits_per_second"],
        "ingest_revolutions_per_second": results["postgresql"]["ingest"]["revolutions_per_second"]
        / results["sqlite"]["ingest"]["revolutions_per_second"],
    }
    return results


def main() -> None:
    """Run and print the figures as JSON (ratios last)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="a smaller fleet, fewer commits")
    parser.add_argument("--url", help="an existing PostgreSQL database (default: a throwaway one)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="gearwatch-bench-") as folder:
        print(json.dumps(run(quick=args.quick, workdir=Path(folder), url=args.url), indent=2))


if __name__ == "__main__":
    main()

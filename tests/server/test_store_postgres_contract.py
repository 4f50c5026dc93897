"""The `StateStore` contract, run on both stores: SQLite and PostgreSQL behave the same.

Every method of the protocol, its refusals and its integrity checks, over
``sqlite`` and ``postgresql`` (a fresh database of a throwaway cluster,
`tests.server.postgres_cluster`; skipped when PostgreSQL is not installed,
a failure under ``CI=true``).
"""

from __future__ import annotations

import math
import random
import sqlite3
import threading
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gearwatch.server.state import AssetState
from gearwatch.server.store import SqliteStateStore, StoreError
from gearwatch.server.store_api import AssetRecord, StateStore
from tests.server.postgres_cluster import Cluster, postgres_cluster

__all__ = ["postgres_cluster"]  # the session fixture, used through `backend`


def _state(marker: int, asset: str = "a", **faults: Any) -> AssetState:
    return AssetState(
        asset, learn_revolutions=50, revolutions=marker, sensor_faults={"marker": marker, **faults}
    )


def _calibrated(marker: int, asset: str = "a") -> AssetState:
    """A state with a large value (stored as a part of its own)."""
    return _state(marker, asset, calibration=[0.25 + marker] * 2000)


@dataclass
class Backend:
    """One store kind: how to open a store on the test's database, and how to damage it."""

    name: str
    open: Callable[[], StateStore]
    tamper: Callable[[str], None]
    """Runs SQL on the store's tables, ``{state}`` and ``{part}`` naming them."""


def _sqlite(tmp_path: Path) -> Backend:
    path = tmp_path / "state.sqlite"

    def tamper(sql: str) -> None:
        with sqlite3.connect(path) as conn:
            conn.execute(sql.format(state="asset_state", part="asset_part"))
        conn.close()

    return Backend("sqlite", lambda: SqliteStateStore(path), tamper)


def _postgres(cluster: Cluster) -> Backend:
    from gearwatch.server.store_postgres import PostgresStateStore

    dbname = cluster.new_database()
    url = cluster.url(dbname)

    def tamper(sql: str) -> None:
        cluster.psql(sql.format(state="gearwatch_asset_state", part="gearwatch_asset_part"), dbname)

    return Backend("postgresql", lambda: PostgresStateStore(url), tamper)


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Backend:
    """Each store kind in turn."""
    if request.param == "sqlite":
        return _sqlite(tmp_path)
    return _postgres(request.getfixturevalue("postgres_cluster"))


@pytest.fixture
def store(backend: Backend) -> Iterator[StateStore]:
    """A store of the backend, closed at the end."""
    opened = backend.open()
    try:
        yield opened
    finally:
        opened.close()


def test_round_trip_and_replace(store: StateStore) -> None:
    assert store.load("gb") is None and store.assets() == [] and store.load_all() == {}
    store.commit("gb", 41, _state(7, "gb"), revolutions=42)
    record = store.load("gb")
    assert isinstance(record, AssetRecord)
    assert (record.asset, record.last_sequence, record.state, record.revolutions) == (
        "gb", 41, _state(7, "gb"), 42,
    )  # fmt: skip
    assert record.updated_at > 0
    store.commit("gb", 45, _state(8, "gb"), revolutions=46)
    record = store.load("gb")
    assert record is not None and (record.last_sequence, record.state) == (45, _state(8, "gb"))


def test_nan_infinities_and_negative_zero_round_trip(store: StateStore) -> None:
    values = [1.0, math.nan, math.inf, -math.inf, -0.0]
    ring = [float(i) / 7 for i in range(40)] + [math.nan]  # packed as binary
    store.commit("a", 0, _state(0, learning_scores=values, ring=ring), revolutions=1)
    record = store.load("a")
    assert record is not None and record.state is not None and record.state.sensor_faults
    got = record.state.sensor_faults
    assert math.isnan(got["learning_scores"][1]) and math.isnan(got["ring"][-1])
    assert got["learning_scores"][2:4] == [math.inf, -math.inf]
    assert math.copysign(1.0, got["learning_scores"][4]) == -1.0
    assert got["ring"][:40] == ring[:40]


def test_a_failed_commit_keeps_the_previous_record(store: StateStore) -> None:
    store.commit("a", 3, _state(1), revolutions=4)
    with pytest.raises(StoreError, match="not JSON-serialisable"):
        store.commit("a", 4, _state(2, bad=object()), revolutions=5)
    with pytest.raises(StoreError, match="of asset 'b'"):
        store.commit("a", 4, _state(2, "b"), revolutions=5)
    with pytest.raises(StoreError):
        store.commit("a", -1, _state(2), revolutions=5)
    record = store.load("a")
    assert record is not None and (record.last_sequence, record.state) == (3, _state(1))


def test_sequence_going_backwards_is_refused(store: StateStore) -> None:
    store.commit("a", 10, _state(1), revolutions=11)
    with pytest.raises(StoreError, match="below the committed 10"):
        store.commit("a", 9, _state(2), revolutions=12)
    record = store.load("a")
    assert record is not None and record.state == _state(1)
    store.commit("a", 10, _state(3), revolutions=11)  # the same position may be rewritten
    assert store.load("a").state == _state(3)  # type: ignore[union-attr]


def test_commit_rows_is_all_or_none(store: StateStore) -> None:
    store.commit("gb#de", 10, _state(1, "gb#de"), revolutions=11)
    rows = [("gb", 5, _state(2, "gb"), 6), ("gb#de", 5, _state(2, "gb#de"), 6)]
    with pytest.raises(StoreError, match="below the committed 10"):
        store.commit_rows(rows)
    assert store.load("gb") is None
    store.commit_rows([("gb", 11, _calibrated(3, "gb"), 12), ("gb#de", 11, _state(3, "gb#de"), 12)])
    assert store.assets() == ["gb", "gb#de"]
    loaded = store.load_all()
    assert loaded["gb"].state == _calibrated(3, "gb") and loaded["gb#de"].last_sequence == 11


def test_delete_and_the_forgets(store: StateStore) -> None:
    store.commit("a", 99, _calibrated(1), revolutions=100)
    store.commit("b", 2, _calibrated(2, "b"), revolutions=3)
    assert store.forget_state("a") is True and store.forget_state("missing") is False
    record = store.load("a")
    assert record is not None
    assert (record.last_sequence, record.state, record.revolutions) == (99, None, 100)
    store.commit("a", 100, _calibrated(2), revolutions=101)
    assert store.forget_sequence("a") is True and store.forget_sequence("missing") is False
    record = store.load("a")
    assert record is not None
    assert (record.last_sequence, record.state, record.revolutions) == (None, _calibrated(2), 101)
    store.commit("a", 0, _calibrated(3), revolutions=102)  # the first position again
    assert store.delete("b") is True and store.delete("b") is False
    assert store.load("b") is None and store.assets() == ["a"]
    store.commit("b", 0, _state(4, "b"), revolutions=1)
    assert store.load("b").state == _state(4, "b")  # type: ignore[union-attr]


@pytest.mark.parametrize("seed", range(4))
def test_parts_follow_the_state_through_random_changes(store: StateStore, seed: int) -> None:
    """Parts appear, change, stay and vanish with the state; every load is the last commit."""
    rng = random.Random(seed)
    store.commit("a", 0, _calibrated(0), revolutions=1)
    for sequence in range(1, 12):
        kind = rng.choice(["small", "large", "large-same", "forget"])
        expected: AssetState | None = None
        if kind == "forget":
            assert store.forget_state("a") is True
        else:
            marker = 0 if kind == "large-same" else sequence
            expected = _state(sequence) if kind == "small" else _calibrated(marker)
            store.commit("a", sequence, expected, revolutions=sequence + 1)
        record = store.load("a")
        assert record is not None and record.state == expected


def test_a_damaged_row_is_refused_by_its_checksum(backend: Backend) -> None:
    with closing(backend.open()) as store:
        store.commit("a", 3, _state(1), revolutions=4)
        store.commit("b", 3, _state(1, "b"), revolutions=4)
    backend.tamper("UPDATE {state} SET state = replace(state, '\"marker\":1', '\"marker\":2')"
                   " WHERE asset = 'a'")  # fmt: skip
    with closing(backend.open()) as store:
        with pytest.raises(StoreError, match=r"'a'.*sha256"):
            store.load("a")
        with pytest.raises(StoreError, match=r"'a'.*sha256"):
            store.load_all()
        assert store.load("b").state == _state(1, "b")  # type: ignore[union-attr]
        with pytest.raises(StoreError, match=r"'a'.*sha256"):
            store.forget_sequence("a")  # re-signing would make the damage look sound
        assert store.forget_state("a") is True  # the remedy the error names
        record = store.load("a")
        assert record is not None and (record.last_sequence, record.state) == (3, None)


def test_a_damaged_part_or_sequence_is_refused(backend: Backend) -> None:
    with closing(backend.open()) as store:
        store.commit("a", 0, _calibrated(0), revolutions=1)
        store.commit("b", 7, _state(0, "b"), revolutions=1)
    backend.tamper("UPDATE {part} SET body = replace(body, 'A', 'B')")
    backend.tamper("UPDATE {state} SET last_sequence = 8 WHERE asset = 'b'")
    with closing(backend.open()) as store:
        with pytest.raises(StoreError, match=r"'a'.*sha256"):
            store.load("a")
        with pytest.raises(StoreError, match=r"'b'.*sha256"):
            store.load("b")


def test_concurrent_commits_from_threads_all_land(store: StateStore) -> None:
    start = threading.Barrier(6)
    failures: list[BaseException] = []

    def commit(asset: str) -> None:
        start.wait()
        try:
            for sequence in range(8):
                store.commit(asset, sequence, _state(sequence, asset), sequence + 1)
        except BaseException as exc:
            failures.append(exc)

    threads = [threading.Thread(target=commit, args=(f"gb-{i}",)) for i in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert failures == []
    records = store.load_all()
    assert sorted(records) == [f"gb-{i}" for i in range(6)]
    assert all(r.last_sequence == 7 and r.state == _state(7, r.asset) for r in records.values())


def test_a_closed_store_raises_and_reopening_gives_the_same_data(backend: Backend) -> None:
    store = backend.open()
    store.commit("a", 5, _calibrated(5), revolutions=6)
    store.close()
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.load("a")
    with pytest.raises(StoreError, match="closed"):
        store.commit("a", 6, _state(6), revolutions=7)
    with closing(backend.open()) as again:
        assert again.load("a") == AssetRecord(
            "a",
            5,
            _calibrated(5),
            6,
            again.load("a").updated_at,  # type: ignore[union-attr]
        )

"""The SQLite state store: round trips, atomic commits, refusal of foreign files, threads."""

from __future__ import annotations

import math
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gearwatch.server.state import AssetState
from gearwatch.server.store import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    AssetRecord,
    SqliteStateStore,
    StateStore,
    StoreError,
    record_checksum,
)


def _state(marker: int, asset: str = "a", **faults: Any) -> AssetState:
    return AssetState(
        asset,
        learn_revolutions=50,
        revolutions=marker,
        sensor_faults={"marker": marker, **faults},
    )


@pytest.fixture
def store(tmp_path: Path) -> Iterator[SqliteStateStore]:
    with SqliteStateStore(tmp_path / "state.sqlite") as s:
        yield s


def test_round_trip(store: SqliteStateStore) -> None:
    store.commit("gearbox-01", 41, _state(7, "gearbox-01"), revolutions=42)
    record = store.load("gearbox-01")
    assert isinstance(record, AssetRecord)
    assert record.asset == "gearbox-01"
    assert record.last_sequence == 41
    assert record.state == _state(7, "gearbox-01")
    assert record.revolutions == 42
    assert record.updated_at > 0
    assert store.load("gearbox-02") is None


def test_is_a_state_store(store: SqliteStateStore) -> None:
    def use(s: StateStore) -> list[str]:
        return s.assets()

    assert use(store) == []


def test_commit_replaces_the_record(store: SqliteStateStore) -> None:
    store.commit("a", 1, _state(1), revolutions=2)
    store.commit("a", 5, _state(2), revolutions=6)
    record = store.load("a")
    assert record is not None
    assert (record.last_sequence, record.state, record.revolutions) == (5, _state(2), 6)
    assert store.assets() == ["a"]


def test_nan_in_a_learning_state_round_trips(store: SqliteStateStore) -> None:
    store.commit("a", 0, _state(0, learning_scores=[1.0, float("nan")]), revolutions=1)
    record = store.load("a")
    assert record is not None and record.state is not None
    assert record.state.sensor_faults is not None
    assert math.isnan(record.state.sensor_faults["learning_scores"][1])


def test_failed_commit_keeps_the_previous_record(store: SqliteStateStore) -> None:
    store.commit("a", 3, _state(1), revolutions=4)
    with pytest.raises(StoreError, match="not JSON-serialisable"):
        store.commit("a", 4, _state(2, bad=object()), revolutions=5)
    record = store.load("a")
    assert record is not None
    assert (record.last_sequence, record.state, record.revolutions) == (3, _state(1), 4)


def test_a_state_of_another_asset_is_not_committed(store: SqliteStateStore) -> None:
    with pytest.raises(StoreError, match="of asset 'b'"):
        store.commit("a", 0, _state(0, "b"), revolutions=1)
    assert store.load("a") is None


def test_sequence_going_backwards_is_refused(store: SqliteStateStore) -> None:
    store.commit("a", 10, _state(1), revolutions=11)
    with pytest.raises(StoreError, match="below the committed 10"):
        store.commit("a", 9, _state(2), revolutions=12)
    record = store.load("a")
    assert record is not None and record.state == _state(1)
    store.commit("a", 10, _state(3), revolutions=11)  # the same position may be rewritten


@pytest.mark.parametrize(
    ("asset", "sequence", "revolutions"),
    [("", 0, 0), ("a", -1, 0), ("a", 0, -1), ("a", True, 0), ("a", 1.5, 0)],
)
def test_bad_commit_arguments(
    store: SqliteStateStore, asset: str, sequence: Any, revolutions: Any
) -> None:
    with pytest.raises(StoreError):
        store.commit(asset, sequence, _state(0), revolutions)


def test_delete(store: SqliteStateStore) -> None:
    store.commit("a", 1, _state(1), revolutions=1)
    store.commit("b", 2, _state(2, "b"), revolutions=2)
    assert store.delete("a") is True
    assert store.delete("a") is False
    assert store.load("a") is None
    assert store.assets() == ["b"]


def test_forget_state_keeps_position_and_life_revolutions(store: SqliteStateStore) -> None:
    store.commit("a", 99, _state(1), revolutions=100)
    assert store.forget_state("a") is True
    assert store.forget_state("missing") is False
    record = store.load("a")
    assert record is not None
    assert (record.last_sequence, record.state, record.revolutions) == (99, None, 100)
    store.commit("a", 100, _state(2), revolutions=101)


def test_reopen_gives_the_same_data(tmp_path: Path) -> None:
    path = tmp_path / "nested" / "folder" / "state.sqlite"
    with SqliteStateStore(path) as store:
        store.commit("a", 1, _state(1), revolutions=2)
        store.commit("b", 7, _state(2, "b"), revolutions=8)
        before = store.load_all()
    with SqliteStateStore(path) as store:
        assert store.load_all() == before
        assert sorted(before) == ["a", "b"]


def test_closed_store_raises(tmp_path: Path) -> None:
    store = SqliteStateStore(tmp_path / "state.sqlite")
    store.close()
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.load("a")


def test_wal_and_full_synchronous(store: SqliteStateStore) -> None:
    conn = store._connection()
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION


def test_empty_file_becomes_a_store(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    path.touch()
    with SqliteStateStore(path) as store:
        store.commit("a", 0, _state(0), revolutions=1)
        assert store.assets() == ["a"]


def test_foreign_sqlite_file_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE invoices (id INTEGER PRIMARY KEY, total REAL)")
    conn.execute("INSERT INTO invoices (total) VALUES (12.5)")
    conn.commit()
    conn.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match="another application") as info:
        SqliteStateStore(path)
    assert str(path) in str(info.value)
    assert "invoices" in str(info.value)
    assert path.read_bytes() == before


def test_text_file_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    path.write_text("asset,sequence\ngearbox-01,41\n" * 200)
    before = path.read_bytes()
    with pytest.raises(StoreError, match="file is not a database") as info:
        SqliteStateStore(path)
    assert str(path) in str(info.value)
    assert path.read_bytes() == before


def test_newer_schema_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path) as store:
        store.commit("a", 1, _state(1), revolutions=2)
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    conn.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match=f"schema version {SCHEMA_VERSION + 1} is newer"):
        SqliteStateStore(path)
    assert path.read_bytes() == before


def test_store_missing_its_table_is_damaged(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    SqliteStateStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("DROP TABLE asset_state")
    conn.close()
    with pytest.raises(StoreError, match="damaged"):
        SqliteStateStore(path)


def test_folder_as_path_is_refused(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="not a regular file"):
        SqliteStateStore(tmp_path)


def test_concurrent_commits_from_threads_all_land(store: SqliteStateStore) -> None:
    threads_count, commits = 8, 25
    errors: list[BaseException] = []
    start = threading.Barrier(threads_count)

    def stream(index: int) -> None:
        asset = f"gearbox-{index:02d}"
        try:
            start.wait()
            for sequence in range(commits):
                store.commit(asset, sequence, _state(sequence, asset), revolutions=sequence + 1)
                assert store.load(asset) is not None
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=stream, args=(i,)) for i in range(threads_count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    records = store.load_all()
    assert sorted(records) == [f"gearbox-{i:02d}" for i in range(threads_count)]
    for record in records.values():
        assert record.last_sequence == commits - 1
        assert record.state == _state(commits - 1, record.asset)
        assert record.revolutions == commits


def _calibrated(marker: int, asset: str = "a") -> AssetState:
    """A state with a large value that stays (a part) beside a small one that changes."""
    return _state(marker, asset, calibration=[0.25] * 2000)


def test_an_unchanged_part_is_written_once(tmp_path: Path) -> None:
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        store.commit("a", 0, _calibrated(0), revolutions=1)
        first = store.write_stats().state_bytes
        for sequence in range(1, 6):
            store.commit("a", sequence, _calibrated(sequence), revolutions=sequence + 1)
        later = (store.write_stats().state_bytes - first) / 5
        assert first > 2000 * 4 and later < 500
        record = store.load("a")
        assert record is not None and (record.last_sequence, record.state) == (5, _calibrated(5))
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        assert store.load_all()["a"].state == _calibrated(5)
        store.commit("a", 6, _state(6), revolutions=7)  # the part is gone from the state
        assert store.load("a").state == _state(6)  # type: ignore[union-attr]
        assert store._query("SELECT COUNT(*) FROM asset_part") == [(0,)]


def test_forget_and_delete_take_the_parts_with_them(store: SqliteStateStore) -> None:
    store.commit("a", 0, _calibrated(0), revolutions=1)
    store.commit("b", 0, _calibrated(0, "b"), revolutions=1)
    assert store.forget_state("a") and store.delete("b")
    assert store._query("SELECT COUNT(*) FROM asset_part") == [(0,)]
    store.commit("a", 1, _calibrated(1), revolutions=2)
    assert store.load("a").state == _calibrated(1)  # type: ignore[union-attr]


def test_a_changed_part_is_refused_naming_the_asset(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path) as store:
        store.commit("a", 0, _calibrated(0), revolutions=1)
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE asset_part SET body = replace(body, 'A', 'B')")
    conn.close()
    with SqliteStateStore(path) as store, pytest.raises(StoreError, match=r"'a'.*sha256"):
        store.load("a")


def test_a_version_2_file_is_upgraded_and_its_rows_read(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path) as store:
        store.commit("a", 3, _calibrated(3), revolutions=4)
    with sqlite3.connect(path) as conn:  # what gearwatch with schema 2 wrote: plain JSON rows
        text = _calibrated(3).to_json()
        conn.execute(
            "UPDATE asset_state SET state = ?, sha256 = ?",
            (text, record_checksum("a", 3, 4, text)),
        )
        conn.execute("DROP TABLE asset_part")
        conn.execute("PRAGMA user_version=2")
    conn.close()
    with SqliteStateStore(path) as store:
        assert store.load("a").state == _calibrated(3)  # type: ignore[union-attr]
        store.commit("a", 4, _calibrated(4), revolutions=5)
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    conn.close()


def test_concurrent_commits_are_grouped_and_a_refused_one_does_not_fail_the_rest(
    tmp_path: Path,
) -> None:
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        store.commit("late", 10, _state(10, "late"), revolutions=11)
        start = threading.Barrier(9)
        outcome: dict[str, str] = {}

        def commit(asset: str, sequence: int) -> None:
            start.wait()
            try:
                for step in range(10):
                    store.commit(asset, sequence + step, _state(step, asset), step + 1)
                outcome[asset] = "ok"
            except StoreError as exc:
                outcome[asset] = str(exc)

        assets = [(f"gb-{i}", 0) for i in range(8)] + [("late", 0)]
        threads = [threading.Thread(target=commit, args=a) for a in assets]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        stats = store.write_stats()
    assert all(outcome[f"gb-{i}"] == "ok" for i in range(8))
    assert "below the committed 10" in outcome["late"]
    assert stats.records == 1 + 8 * 10 + 1 and stats.transactions < stats.records

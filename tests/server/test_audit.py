"""The audit file (`gearwatch.server.audit`): bounded, persistent, versioned, damage refused."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from gearwatch.server.audit import (
    RECORDS_PER_ASSET,
    Action,
    AuditDamagedError,
    AuditError,
    AuditStore,
    DetectorSnapshot,
    Outcome,
    audit_path_for,
    resolve_history,
)

BEFORE = (DetectorSnapshot("optimal_filter", "monitoring", 2.5, 1),)


def _done(store: AuditStore, asset: str, action: Action = Action.RELEARN, **kw: object) -> int:
    record = store.begin(asset, action, "ops (token)", BEFORE, "why")
    store.finish(record, Outcome.DONE, **kw)  # type: ignore[arg-type]
    return record


def test_the_file_sits_beside_the_state_file(tmp_path: Path) -> None:
    assert audit_path_for(tmp_path / "state.sqlite") == tmp_path / "state.sqlite.audit"


@pytest.mark.parametrize("extra", [1, 7, 23])
def test_records_are_bounded_per_asset_oldest_dropped_first(tmp_path: Path, extra: int) -> None:
    with AuditStore(tmp_path / "a.audit") as store:
        ids = [_done(store, "gb1") for _ in range(RECORDS_PER_ASSET + extra)]
        other = _done(store, "gb2")
        kept = store.records("gb1")
        assert [e.id for e in kept] == ids[extra:]
        assert [e.id for e in store.records("gb2")] == [other]


def test_records_and_the_kept_baseline_survive_a_reopen(tmp_path: Path) -> None:
    path = tmp_path / "a.audit"
    with AuditStore(path) as store:
        first = _done(store, "gb1", keep=b"baseline-1")
        _done(store, "gb1", Action.RESET_NUMBERING)
    with AuditStore(path) as store:
        entries = store.records("gb1")
        assert [(e.action, e.outcome) for e in entries] == [
            (Action.RELEARN, Outcome.DONE),
            (Action.RESET_NUMBERING, Outcome.DONE),
        ]
        assert entries[0].undoable and not entries[1].undoable
        assert entries[0].detectors == BEFORE and entries[0].identity == "ops (token)"
        kept = store.kept("gb1")
        assert kept is not None and (kept.record_id, kept.body) == (first, b"baseline-1")


def test_a_record_left_pending_by_a_stopped_server_reads_unconfirmed(tmp_path: Path) -> None:
    path = tmp_path / "a.audit"
    with AuditStore(path) as store:
        store.begin("gb1", Action.RELEARN, "ops", BEFORE)
    with AuditStore(path, readonly=True) as reader:
        assert reader.records("gb1")[0].outcome is Outcome.PENDING  # a reader changes nothing
    with AuditStore(path) as store:
        assert store.records("gb1")[0].outcome is Outcome.UNCONFIRMED


@pytest.mark.parametrize(
    ("column", "value"), [("identity", "someone else"), ("detectors", "[]"), ("outcome", "failed")]
)
def test_a_changed_record_is_refused_naming_it(tmp_path: Path, column: str, value: str) -> None:
    path = tmp_path / "a.audit"
    with AuditStore(path) as store:
        record = _done(store, "gb1")
    with sqlite3.connect(path) as conn:
        conn.execute(f"UPDATE audit_record SET {column} = ? WHERE id = ?", (value, record))
    with AuditStore(path) as store, pytest.raises(AuditDamagedError) as info:
        store.records("gb1")
    assert f"audit record {record}" in str(info.value) and str(path) in str(info.value)


def test_a_changed_kept_baseline_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "a.audit"
    with AuditStore(path) as store:
        _done(store, "gb1", keep=b"good baseline")
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE kept_baseline SET body = ?", (b"evil baseline",))
    with AuditStore(path) as store, pytest.raises(AuditDamagedError, match="gb1"):
        store.kept("gb1")


def test_another_applications_file_is_refused_and_left_alone(tmp_path: Path) -> None:
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE notes (text TEXT)")
    before = path.read_bytes()
    with pytest.raises(AuditError, match="not a gearwatch audit file"):
        AuditStore(path)
    assert path.read_bytes() == before


def test_a_newer_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "a.audit"
    AuditStore(path).close()
    with sqlite3.connect(path) as conn:
        conn.execute("PRAGMA user_version=2")
    with pytest.raises(AuditError, match="version 2"):
        AuditStore(path)


def test_a_text_file_is_refused_as_damaged(tmp_path: Path) -> None:
    path = tmp_path / "a.audit"
    path.write_text("not a database at all\n" * 100)
    with pytest.raises(AuditDamagedError, match=str(path)):
        AuditStore(path)


def test_a_reader_needs_an_existing_file(tmp_path: Path) -> None:
    with pytest.raises(AuditError, match="no audit file"):
        AuditStore(tmp_path / "missing.audit", readonly=True)
    assert not (tmp_path / "missing.audit").exists()


def test_the_s_d_an_action_led_to_is_the_next_actions_before_or_now(tmp_path: Path) -> None:
    with AuditStore(tmp_path / "a.audit") as store:
        first = store.begin("gb1", Action.RELEARN, "ops", BEFORE)
        store.finish(first, Outcome.DONE)
        failed = store.begin("gb1", Action.IMPORT_BASELINE, "ops", ())
        store.finish(failed, Outcome.FAILED, "INVALID_ARGUMENT: bad")
        learned = (DetectorSnapshot("optimal_filter", "monitoring", 3.25, 0),)
        second = store.begin("gb1", Action.RESET_NUMBERING, "ops", learned)
        store.finish(second, Outcome.DONE)
        now = (DetectorSnapshot("optimal_filter", "monitoring", 3.5, 0),)
        resolved = resolve_history(store.records("gb1"), now)
    assert [dict(r.after) for r in resolved] == [
        {"optimal_filter": learned[0]},
        {},
        {"optimal_filter": now[0]},
    ]

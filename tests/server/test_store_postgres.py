"""The PostgreSQL store's own behaviour: the epoch fence, the schema check, selection, sessions.

The contract both stores share is in ``test_store_postgres_contract.py``;
here is what only a shared database has: two store objects (two replicas)
on one database, and a stale owner's late commit refused.
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import threading
from contextlib import closing
from pathlib import Path
from typing import Any

import grpc
import pytest

from gearwatch.server.grpc_errors import status_for
from gearwatch.server.state import AssetState
from gearwatch.server.store import SqliteStateStore, StoreError
from gearwatch.server.store_postgres import OwnershipLostError, PostgresStateStore
from gearwatch.server.store_postgres_schema import IDLE_IN_TRANSACTION_S
from gearwatch.server.store_select import is_database_url, open_store, state_spec
from tests.server.postgres_cluster import Cluster, postgres_cluster, postgres_url

__all__ = ["postgres_cluster", "postgres_url"]  # fixtures


def _state(marker: int, asset: str = "gb", **faults: Any) -> AssetState:
    return AssetState(
        asset, learn_revolutions=50, revolutions=marker, sensor_faults={"marker": marker, **faults}
    )


def test_a_stale_owners_late_commit_is_refused_and_the_newer_state_kept(postgres_url: str) -> None:
    with (
        closing(PostgresStateStore(postgres_url)) as old,
        closing(PostgresStateStore(postgres_url)) as new,
    ):
        assert old.acquire("gb") == 1
        old.commit("gb", 10, _state(10), revolutions=11)
        assert new.acquire("gb") == 2
        assert new.load("gb").last_sequence == 10  # type: ignore[union-attr]
        new.commit("gb", 11, _state(11), revolutions=12)
        with pytest.raises(OwnershipLostError, match="ownership lost") as lost:
            old.commit("gb", 20, _state(20), revolutions=21)  # a higher sequence: still refused
        assert lost.value.asset == "gb" and isinstance(lost.value, StoreError)
        assert lost.value.reason == "ownership_lost"  # its label of gearwatch_store_errors_total
        with pytest.raises(OwnershipLostError):  # and it stays refused, never taken back
            old.commit_rows([("gb", 21, _state(21), 22), ("gb#de", 21, _state(21, "gb#de"), 22)])
        record = new.load("gb")
        assert record is not None and (record.last_sequence, record.state) == (11, _state(11))
        assert new.load("gb#de") is None
        assert old.acquire("gb") == 3  # a new stream on the old replica: its turn again
        old.commit("gb", 12, _state(12), revolutions=13)
        with pytest.raises(OwnershipLostError):
            new.commit("gb", 13, _state(13), revolutions=14)


def test_the_fence_is_per_asset_and_covers_its_channels(postgres_url: str) -> None:
    with (
        closing(PostgresStateStore(postgres_url)) as a,
        closing(PostgresStateStore(postgres_url)) as b,
    ):
        a.acquire("gb1")
        b.acquire("gb2")
        a.commit_rows([("gb1", 1, _state(1, "gb1"), 2), ("gb1#de", 1, _state(1, "gb1#de"), 2)])
        b.commit("gb2", 1, _state(1, "gb2"), revolutions=2)
        b.acquire("gb1")
        with pytest.raises(OwnershipLostError):
            a.commit("gb1#de", 2, _state(2, "gb1#de"), revolutions=3)  # a channel of gb1
        b.commit("gb1#de", 2, _state(2, "gb1#de"), revolutions=3)
        assert a.load("gb1#de").last_sequence == 2  # type: ignore[union-attr]
        assert a.epoch("gb1#de") == a.epoch("gb1") == 1 and b.epoch("gb1") == 2


@pytest.mark.parametrize("seed", range(6))
def test_random_takeovers_keep_exactly_the_current_owners_commits(
    postgres_url: str, seed: int
) -> None:
    """Three replicas take an asset from each other at random: only the owner's commits land."""
    rng = random.Random(seed)
    stores = [PostgresStateStore(postgres_url) for _ in range(3)]
    try:
        owner, sequence, expected, ever = None, 0, None, set()
        for _ in range(40):
            who = rng.randrange(3)
            if rng.random() < 0.3:
                stores[who].acquire("gb")
                owner = who
                ever.add(who)
                continue
            sequence += 1
            try:
                stores[who].commit("gb", sequence, _state(sequence), revolutions=sequence)
            except OwnershipLostError:
                assert who in ever and who != owner
            else:
                assert who == owner or who not in ever  # a first commit acquires
                owner, expected = who, sequence
                ever.add(who)
            record = stores[0].load("gb")
            assert (None if record is None else record.last_sequence) == expected
    finally:
        for store in stores:
            store.close()


def _stream(
    owner: PostgresStateStore,
    first: int,
    committed: list[int],
    refused: list[BaseException],
    started: threading.Event,
) -> None:
    """An owner's stream: commit one sequence after another until ownership is lost."""
    for sequence in range(first, first + 100_000):
        try:
            owner.commit("gb", sequence, _state(sequence), revolutions=sequence)
        except OwnershipLostError as exc:
            refused.append(exc)
            return
        committed.append(sequence)
        if len(committed) >= 3:
            started.set()


@pytest.mark.parametrize("seed", range(3))
def test_acquire_sees_every_commit_the_old_owner_got_in(postgres_url: str, seed: int) -> None:
    """However a takeover falls among a busy owner's commits, the new owner loads the last one.

    What a failover must guarantee: a commit the old owner was told is
    durable (and so acknowledged to its agent) is in what the new owner
    loads, and none lands after it. Eight takeovers back and forth per seed.
    """
    rng = random.Random(seed)
    with (
        closing(PostgresStateStore(postgres_url)) as one,
        closing(PostgresStateStore(postgres_url)) as other,
    ):
        old, new = one, other
        old.acquire("gb")
        next_sequence = 1
        for _ in range(8):
            committed: list[int] = []
            refused: list[BaseException] = []
            started = threading.Event()

            thread = threading.Thread(
                target=_stream, args=(old, next_sequence, committed, refused, started)
            )
            thread.start()
            assert started.wait(60)
            for _ in range(rng.randrange(10)):  # fall somewhere among the commits
                new.load("gb")
            new.acquire("gb")
            loaded = new.load("gb")
            thread.join(60)
            assert refused and not thread.is_alive()
            assert loaded is not None and loaded.last_sequence == committed[-1]
            next_sequence = committed[-1] + 1
            old, new = new, old


def test_an_operators_change_ends_the_owners_ownership_but_not_its_own(
    postgres_url: str,
) -> None:
    with (
        closing(PostgresStateStore(postgres_url)) as server,
        closing(PostgresStateStore(postgres_url)) as operator,
    ):
        server.acquire("gb")
        server.commit("gb", 5, _state(5), revolutions=6)
        assert server.forget_state("gb") is True  # the server's own relearn: still the owner
        server.commit("gb", 6, _state(6), revolutions=7)
        assert operator.forget_state("gb") is True  # `gearwatch relearn --state URL`
        with pytest.raises(OwnershipLostError):
            server.commit("gb", 7, _state(7), revolutions=8)  # would undo the relearn
        record = operator.load("gb")
        assert record is not None and (record.last_sequence, record.state) == (6, None)
        server.acquire("gb")  # the agent's next stream: loads what the operator left
        assert server.load("gb").state is None  # type: ignore[union-attr]
        server.commit("gb", 7, _state(7), revolutions=8)
        for change in (operator.forget_sequence, operator.delete):
            assert change("gb") is True
            with pytest.raises(OwnershipLostError):
                server.commit("gb", 8, _state(8), revolutions=9)
            server.acquire("gb")
            server.commit("gb", 0, _state(0), revolutions=1)


def test_a_newer_schema_is_refused_and_left_alone(
    postgres_cluster: Cluster, tmp_path: Path
) -> None:
    name = postgres_cluster.new_database()
    PostgresStateStore(postgres_cluster.url(name)).close()
    postgres_cluster.psql("UPDATE gearwatch_schema SET version = 2", name)
    with pytest.raises(StoreError, match="schema version 2, newer than the 1"):
        PostgresStateStore(postgres_cluster.url(name))
    assert postgres_cluster.psql("SELECT version FROM gearwatch_schema", name) == "2"
    postgres_cluster.psql("UPDATE gearwatch_schema SET version = 0", name)
    with pytest.raises(StoreError, match="older than 1"):
        PostgresStateStore(postgres_cluster.url(name))


@pytest.mark.parametrize(
    ("sql", "message"),
    [
        ("CREATE TABLE gearwatch_asset_state (x int)", "no gearwatch_schema: not a gearwatch"),
        ("CREATE TABLE gearwatch_schema (name text)", "not a gearwatch version table"),
        (
            "CREATE TABLE gearwatch_schema (application text, version int);"
            "INSERT INTO gearwatch_schema VALUES ('someone-else', 1)",
            "names no 'gearwatch-state' version",
        ),
    ],
)
def test_a_foreign_schema_is_refused_and_left_alone(
    postgres_cluster: Cluster, sql: str, message: str
) -> None:
    name = postgres_cluster.new_database()
    postgres_cluster.psql(sql, name)
    with pytest.raises(StoreError, match=message):
        PostgresStateStore(postgres_cluster.url(name))
    tables = postgres_cluster.psql(
        "SELECT string_agg(tablename, ',' ORDER BY tablename) FROM pg_tables "
        "WHERE schemaname = 'public'",
        name,
    )
    assert "gearwatch_owner" not in tables  # nothing created beside them


def test_a_store_missing_a_table_is_damaged(postgres_cluster: Cluster) -> None:
    name = postgres_cluster.new_database()
    PostgresStateStore(postgres_cluster.url(name)).close()
    postgres_cluster.psql("DROP TABLE gearwatch_owner", name)
    with pytest.raises(StoreError, match=r"damaged: tables \['gearwatch_owner'\] are missing"):
        PostgresStateStore(postgres_cluster.url(name))


def test_an_unreachable_database_is_a_clear_error_without_the_password(tmp_path: Path) -> None:
    url = f"postgresql://gw:secret@/gearwatch?host={tmp_path}"
    with pytest.raises(StoreError, match="cannot connect to the state database") as failed:
        PostgresStateStore(url)
    assert "secret" not in str(failed.value) and "postgresql://gw@" in str(failed.value)


def test_a_dropped_session_is_reopened_and_ownership_kept(
    postgres_cluster: Cluster, postgres_url: str
) -> None:
    with closing(PostgresStateStore(postgres_url)) as store:
        store.acquire("gb")
        store.commit("gb", 1, _state(1), revolutions=2)
        postgres_cluster.psql(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
            "WHERE application_name = 'gearwatch'"
        )
        with pytest.raises(StoreError):
            store.commit("gb", 2, _state(2), revolutions=3)  # the session was cut under it
        store.commit("gb", 2, _state(2), revolutions=3)  # a new session, the same epoch
        assert store.load("gb").last_sequence == 2  # type: ignore[union-attr]
        assert store.epoch("gb") == 1


def test_selection_by_state_value(postgres_url: str, tmp_path: Path) -> None:
    assert is_database_url(postgres_url) and is_database_url("postgres://db/gw")
    assert not is_database_url(tmp_path / "postgresql:") and not is_database_url("state.sqlite")
    assert state_spec(postgres_url, tmp_path) == postgres_url
    assert state_spec("state.sqlite", tmp_path) == tmp_path / "state.sqlite"
    with closing(open_store(postgres_url, exclusive=True)) as store:
        assert isinstance(store, PostgresStateStore)
    with closing(open_store(tmp_path / "s.sqlite", exclusive=True)) as store:
        assert isinstance(store, SqliteStateStore)
        with pytest.raises(StoreError, match="in use"):
            open_store(str(tmp_path / "s.sqlite"), exclusive=True)


_FROZEN_OWNER = """
import os, signal, sys
from gearwatch.server.store_postgres import PostgresStateStore
store = PostgresStateStore(sys.argv[1])
store.acquire("gb")

def freeze(conn):  # inside the store's own transaction, holding the commit's share lock
    conn.execute("SELECT epoch FROM gearwatch_owner WHERE asset = 'gb' FOR SHARE")
    print("frozen", flush=True)
    os.kill(os.getpid(), signal.SIGSTOP)
    store.commit("gb", 99, None, 1)

store._run(freeze)
"""


def test_an_owner_frozen_inside_a_commit_does_not_block_the_next_owner(
    postgres_url: str,
) -> None:
    """SIGSTOP inside a transaction: PostgreSQL ends the session, the new owner acquires."""
    with closing(PostgresStateStore(postgres_url)) as new:
        frozen = subprocess.Popen(
            [sys.executable, "-c", _FROZEN_OWNER, postgres_url],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert frozen.stdout is not None and frozen.stdout.readline() == "frozen\n"
            assert new.acquire("gb") == 2  # returns: the frozen session was ended
            new.commit("gb", 1, _state(1), revolutions=2)
            assert new.load("gb").last_sequence == 1  # type: ignore[union-attr]
        finally:
            frozen.send_signal(signal.SIGCONT)
            frozen.kill()
            frozen.wait(30)


def test_store_sessions_carry_the_idle_in_transaction_bound(postgres_url: str) -> None:
    with closing(PostgresStateStore(postgres_url)) as store:
        setting = store._run(
            lambda c: c.execute("SHOW idle_in_transaction_session_timeout").fetchone()[0]
        )
    assert setting == f"{IDLE_IN_TRANSACTION_S}s"


def test_without_psycopg_sqlite_still_opens_and_a_url_says_what_to_install(
    tmp_path: Path,
) -> None:
    """A server without the ``postgresql`` extra: SQLite works, a URL names the extra."""
    script = (
        "import sys; sys.modules['psycopg'] = None\n"
        "from gearwatch.server.store_select import open_store\n"
        "from gearwatch.server.store_postgres_fence import OwnershipLostError\n"
        f"open_store({str(tmp_path / 's.sqlite')!r}, exclusive=True).close()\n"
        "open_store('postgresql://gw:secret@db/gw', exclusive=True)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 1 and (tmp_path / "s.sqlite").exists()
    assert "StoreError" in done.stderr and "pip install 'gearwatch[postgresql]'" in done.stderr
    assert "secret" not in done.stderr


def test_a_lost_ownership_ends_the_stream_unavailable_so_the_agent_reconnects() -> None:
    """The agent retries UNAVAILABLE; the balancer then routes it to the asset's new owner."""
    code, message = status_for(OwnershipLostError("gb: ownership lost (epoch 3)", "gb"))
    assert code is grpc.StatusCode.UNAVAILABLE and "reconnect" in message

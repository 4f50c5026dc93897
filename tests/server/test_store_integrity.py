"""Must-shows of the state file's integrity: a changed byte is refused, one server per file.

A one-byte change of S_d inside a record leaves a valid SQLite file, so only
the record's checksum can see it: the store, the server and ``status --state``
refuse it naming the asset. A second server on a file in use is refused with
the file and the holder (pid, host) named; so is ``relearn --state``.
"""

from __future__ import annotations

import os
import re
import socket
import sqlite3
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.app import ServerApp
from gearwatch.server.config import ServerConfig, StateConfig, load_server_config
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import AssetState
from gearwatch.server.store import SqliteStateStore, StoreError, StoreLockedError
from tests.server.running import gearwatch

LEARN = 20
HOST = PluginHost(autoload=False)


def _learned_store(path: Path, assets: tuple[str, ...] = ("gb", "gb-other")) -> None:
    """A state file where ``gb`` has learned its baselines and ``gb-other`` is learning."""
    config = ServerConfig(
        state=StateConfig(path),
        default_pipeline=PipelineConfig(DEFAULT_PIPELINE.detectors, learn_revolutions=LEARN),
    )
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=6).revolutions(LEARN + 5, 1.0)
    with SqliteStateStore(path, exclusive=True) as store:
        ingest = Ingest(config, store, ServerMetrics(CollectorRegistry(), version="test"), HOST)
        for asset in assets:
            count = len(rows) if asset == "gb" else LEARN // 2
            frames = [
                ValidFrame(asset, i, 1.7e9 + i, 1000.0, row) for i, row in enumerate(rows[:count])
            ]
            ingest.apply(asset, frames)
    assert not path.with_name(path.name + "-wal").exists()  # all of it in the main file


def _flip_a_digit_of_the_threshold(path: Path) -> None:
    data = bytearray(path.read_bytes())
    match = re.search(rb'"threshold_":(\d+)\.(\d)', data)  # only gb has learned one
    assert match is not None
    at = match.start(2)
    data[at] = ord("0") + (data[at] - ord("0") + 5) % 10
    path.write_bytes(bytes(data))


def test_a_flipped_byte_of_s_d_is_refused_naming_the_asset(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    _learned_store(path)
    _flip_a_digit_of_the_threshold(path)
    with sqlite3.connect(path) as conn:  # still a valid SQLite file: only the checksum sees it
        assert conn.execute("PRAGMA quick_check").fetchone()[0] == "ok"
    damaged, healthy = "gb", "gb-other"
    with SqliteStateStore(path) as store:
        with pytest.raises(StoreError, match="fails its sha256 checksum") as info:
            store.load(damaged)
        assert f"asset {damaged!r}" in str(info.value) and str(path) in str(info.value)
        assert store.load(healthy) is not None
        with pytest.raises(StoreError, match=f"asset {damaged!r}"):
            store.load_all()

    done = gearwatch(
        "server", "--grpc-listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0",
        "--state", str(path),
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert f"asset {damaged!r}" in done.stderr and str(path) in done.stderr
    status = gearwatch("status", "--state", str(path))
    assert status.returncode == 2
    assert f"asset {damaged!r}" in status.stderr and "checksum" in status.stderr

    # what the message proposes (--yes: no terminal to confirm on)
    remedy = gearwatch("relearn", damaged, "--yes", "--state", str(path))
    assert remedy.returncode == 0, remedy.stderr
    with SqliteStateStore(path) as store:
        records = store.load_all()
    assert records[damaged].state is None and records[healthy].state is not None


def test_a_changed_sequence_number_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    _learned_store(path, ("gb",))
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE asset_state SET last_sequence = last_sequence + 100")
    conn.close()
    with SqliteStateStore(path) as store, pytest.raises(StoreError, match="asset 'gb'"):
        store.load("gb")


def test_a_record_copied_to_another_asset_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    _learned_store(path, ("gb",))
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE asset_state SET asset = 'gb-copy'")
    conn.close()
    with SqliteStateStore(path) as store, pytest.raises(StoreError, match="asset 'gb-copy'"):
        store.load("gb-copy")


def test_a_schema_1_file_is_refused_with_the_remedy(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute(
            "CREATE TABLE asset_state (asset TEXT PRIMARY KEY NOT NULL, last_sequence INTEGER, "
            "pipeline_state TEXT, revolutions INTEGER NOT NULL, updated_at REAL NOT NULL)"
        )
        conn.execute("PRAGMA application_id=1196900692")
        conn.execute("PRAGMA user_version=1")
    conn.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match="schema version 1") as info:
        SqliteStateStore(path)
    assert "move it aside" in str(info.value)
    assert path.read_bytes() == before


def _server(path: Path) -> ServerApp:
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": path}
    )
    return ServerApp(config, registry=CollectorRegistry(), host=HOST)


@pytest.mark.integration
def test_a_second_server_on_the_same_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    holder = f"pid {os.getpid()} on {socket.gethostname()}"
    with _server(path):
        with pytest.raises(StoreLockedError) as info:
            _server(path).start()
        message = str(info.value)
        assert message.startswith(f"{path} is in use by {holder} since ")

        done = gearwatch(
            "server", "--grpc-listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0",
            "--state", str(path),
        )  # fmt: skip
        assert done.returncode == 2, done.stderr
        assert f"{path} is in use by {holder}" in done.stderr

        relearn = gearwatch("relearn", "gb", "--yes", "--state", str(path))
        assert relearn.returncode == 2
        assert f"{path} is in use by {holder}" in relearn.stderr
        assert "--server" in relearn.stderr

        status = gearwatch("status", "--state", str(path))  # a reader needs no lock
        assert status.returncode == 0, status.stderr
    with _server(path):  # released when the first one stopped
        pass


def test_the_lock_is_released_on_close_and_on_a_failed_open(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    SqliteStateStore(path, exclusive=True).close()
    with SqliteStateStore(path, exclusive=True):
        pass
    path.write_text("not a database" * 100)
    with pytest.raises(StoreError, match="not a database"):
        SqliteStateStore(path, exclusive=True)
    path.unlink()
    with SqliteStateStore(path, exclusive=True) as store:
        store.commit("a", 0, AssetState("a", learn_revolutions=5, revolutions=1), revolutions=1)


@pytest.mark.parametrize("count", [0, 3])
def test_rows_of_the_store_are_each_checksummed(tmp_path: Path, count: int) -> None:
    with SqliteStateStore(tmp_path / "state.sqlite") as store:
        for i in range(count):
            store.commit(f"a{i}", i, AssetState(f"a{i}", learn_revolutions=5, revolutions=i), i)
        rows = store._query("SELECT sha256 FROM asset_state")
    assert len(rows) == count and all(re.fullmatch("[0-9a-f]{64}", r[0]) for r in rows)

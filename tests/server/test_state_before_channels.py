"""A state file of the server of before channels loads unchanged, and is what today's writes.

The default channel's store key is the asset id itself
(`gearwatch.server.frames.channel_key`) and its record did not change, so a
state file written by the old server (`tests.old_tree`: the real code of the
last commit before channels, in its own interpreter) and one written by
today's from the same frames hold the same rows (the same keys, the same
record but for a part versioned on its own, see `_OWN_VERSIONED`); today's
server then takes the old file over and goes on exactly as with its own.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tests.old_tree import old_tree, run_old

pytestmark = pytest.mark.integration

# Serve the state file and stream revolutions FIRST..LAST-1 of a simulated gearbox
# in batches of 10, each acknowledged before the next: the same frames and the
# same batches whichever code runs it.
FEED = """
import json
import sys
import grpc
import numpy as np
from prometheus_client import CollectorRegistry
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
state, seed, first, last = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(last, 1.0)
# the four detectors the old server ran by default, named, so both run the same pipeline
detectors = [{"plugin": p} for p in ("optimal_filter", "kurtosis", "cepstrum", "gear_health")]
path = state + ".yaml"
with open(path, "w") as out:
    out.write(json.dumps({
        "grpc": {"listen": "127.0.0.1:0"},
        "metrics": {"listen": "127.0.0.1:0"},
        "state": {"path": state},
        "default_pipeline": {"detectors": detectors},
    }))
config = load_server_config(path, {})
def messages():
    yield ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb"], protocol_version=1))
    for start in range(first, last, 10):
        frames = [
            ingest_pb2.Frame(
                asset="gb", sequence=s, samples_per_rev=rows.shape[1],
                timestamp_unix_nano=(1_700_000_000 + s) * 10**9, speed_rpm=1000.0,
                samples=rows[s].astype("<f4").tobytes(),
            )
            for s in range(start, min(start + 10, last))
        ]
        yield ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames))
        acked.get(timeout=30)
import queue
acked = queue.Queue()
with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
    with grpc.insecure_channel(f"127.0.0.1:{app.grpc_port}") as channel:
        stub = ingest_pb2_grpc.IngestStub(channel)
        for reply in stub.Stream(messages(), timeout=120):
            if reply.HasField("ack"):
                assert not reply.ack.rejections, reply.ack
                acked.put(reply.ack)
print("fed")
"""


def _today(*args: str) -> None:
    done = subprocess.run(
        [sys.executable, "-c", FEED, *args], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr


# The sensor-fault trackers' state has its own version, changed by other work
# since that commit (and migrated by its own code and tests); it and the digest
# over the whole record are left out of the comparison, and so is the gear
# detectors' evidence TSA (``block.tsa``, ``block.tsa_revolutions``), which the
# old server committed and today's does not (evidence is memory-only:
# docs/diagnostics.md). Everything else of the record is compared as written.
_OWN_VERSIONED = "sensor_faults"
_EVIDENCE_TSA = ("tsa", "tsa_revolutions")


def _rows(path: Path) -> dict[str, list[tuple[object, ...]]]:
    with sqlite3.connect(path) as db:
        states = db.execute(
            "SELECT asset, last_sequence, state, revolutions FROM asset_state ORDER BY asset"
        ).fetchall()
        parts = db.execute("SELECT asset, path, body FROM asset_part ORDER BY asset, path")
        return {
            "asset_state": [
                (asset, last, _without(state), revolutions)
                for asset, last, state, revolutions in states
            ],
            "asset_part": [
                row
                for row in parts.fetchall()
                if not row[1].startswith(f"/{_OWN_VERSIONED}/") and not _is_evidence_tsa(row[1])
            ],
        }


def _without(state: str | None) -> object:
    if state is None:
        return None
    record = json.loads(state)
    record.pop(_OWN_VERSIONED, None)
    _drop_evidence_tsa(record)
    return record


def _is_evidence_tsa(path: str) -> bool:
    """Whether a part's path is the evidence TSA or a piece of it (``…/block/tsa/data``)."""
    return any(f"/block/{key}/" in path or path.endswith(f"/block/{key}") for key in _EVIDENCE_TSA)


def _drop_evidence_tsa(value: object) -> None:
    """Remove the evidence TSA from every TSA stream's block state in ``value``."""
    if isinstance(value, dict):
        block = value.get("block")
        if isinstance(block, dict) and "averager" in block:
            for key in _EVIDENCE_TSA:
                block.pop(key, None)
        for item in value.values():
            _drop_evidence_tsa(item)
    elif isinstance(value, list):
        for item in value:
            _drop_evidence_tsa(item)


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return old_tree(tmp_path_factory.mktemp("old"))


@pytest.mark.parametrize("seed", [0, 11])
def test_the_old_servers_state_file_is_todays_and_loads_unchanged(
    tree: Path, tmp_path: Path, seed: int
) -> None:
    old, new = tmp_path / "old.sqlite", tmp_path / "new.sqlite"
    assert "fed" in run_old(tree, FEED, str(old), str(seed), "0", "60")
    _today(str(new), str(seed), "0", "60")
    written = _rows(old)
    assert written["asset_state"] and [r[:2] for r in written["asset_state"]] == [("gb", 59)]
    assert written == _rows(new)  # the same rows: keys, records and their parts
    _today(str(old), str(seed), "60", "80")  # today's server takes the old file over
    _today(str(new), str(seed), "60", "80")
    assert _rows(old) == _rows(new)
    assert [r[:2] for r in _rows(old)["asset_state"]] == [("gb", 79)]

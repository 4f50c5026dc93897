"""``gearwatch server|status|relearn --state postgresql://…``: real processes on a real database.

A ``gearwatch server`` process serves the shared database named by its
``--state`` URL (a `Path` would have eaten one of its slashes); an asset
learns through a real gRPC stream; then, while the server serves it,
``gearwatch status --state URL`` reads the fleet's table and ``gearwatch
relearn --state URL --yes`` forgets the asset there (no lock: the server
runs on). The forget bumps the asset's epoch, so the server's next commit
is refused: the stream ends ``UNAVAILABLE`` (``ownership_lost``), and the
agent's next stream loads the forgotten state and learns anew, its position
kept. The relearn is in the audit trail named by ``--audit``. The URL's
password never shows in any output.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.v1 import ingest_pb2
from tests.server.postgres_cluster import Cluster, postgres_cluster
from tests.server.running import gearwatch
from tests.server.test_grpc_service import RawStream

__all__ = ["postgres_cluster"]  # the session fixture

LEARN = 20
BATCH = 8
ASSET = "gb"
SECRET = "n0t-in-any-output"
CONFIG = f"""\
default_pipeline:
  learn_revolutions: {LEARN}
  detectors: [optimal_filter, kurtosis]
"""


@dataclass
class Running:
    """A ``gearwatch server`` process on the database ``url``, its gRPC port and its output."""

    process: subprocess.Popen[str]
    port: int
    url: str
    banner: str


def _url_with_password(cluster: Cluster) -> str:
    """A fresh database's URL carrying a password (the test cluster trusts, so it is unused)."""
    name = cluster.new_database()
    return f"postgresql://{cluster.user}:{SECRET}@/{name}?host={cluster.socket_dir}"


@pytest.fixture
def server(postgres_cluster: Cluster, tmp_path: Path) -> Iterator[Running]:
    url = _url_with_password(postgres_cluster)
    config = tmp_path / "server.yaml"
    config.write_text(CONFIG)
    process = subprocess.Popen(
        [
            sys.executable, "-m", "gearwatch.cli.main", "server", "--config", str(config),
            "--state", url, "--grpc-listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0",
        ],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    assert process.stdout is not None
    banner = process.stdout.readline()
    found = re.search(r"\(port (\d+)\)", banner)
    if found is None:
        process.kill()
        raise AssertionError(f"no server banner: {banner!r} {process.communicate()[1]}")
    try:
        yield Running(process, int(found.group(1)), url, banner)
    finally:
        process.terminate()
        _, err = process.communicate(timeout=60)
        assert SECRET not in err, err


def _frames(rows: np.ndarray, first: int, count: int) -> list[ingest_pb2.Frame]:
    return [
        ingest_pb2.Frame(
            asset=ASSET,
            sequence=seq,
            samples_per_rev=rows.shape[1],
            speed_rpm=1000.0,
            timestamp_unix_nano=1_700_000_000_000_000_000 + seq * 60_000_000,
            samples=rows[seq].astype("<f4").tobytes(),
        )
        for seq in range(first, first + count)
    ]


def _status(url: str) -> dict[str, object]:
    done = gearwatch("status", "--state", url, "--json")
    assert done.returncode == 0, done.stderr
    assert SECRET not in done.stdout + done.stderr
    (row,) = [r for r in json.loads(done.stdout) if r["asset"] == ASSET]
    return dict(row)


@pytest.mark.parametrize("seed", [2, 13])
def test_status_and_relearn_on_the_shared_database_while_a_server_serves_the_asset(
    server: Running, tmp_path: Path, seed: int
) -> None:
    assert SECRET not in server.banner and "postgresql://" in server.banner
    rng = np.random.default_rng(seed)
    sent = int(rng.integers(LEARN + BATCH, 3 * LEARN)) // BATCH * BATCH
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(
        sent + 2 * BATCH, 1.0
    )
    stream = RawStream(f"127.0.0.1:{server.port}", ((ASSET_METADATA_KEY, ASSET),))
    try:
        stream.hello(ASSET)
        for start in range(0, sent, BATCH):
            assert not stream.batch(*_frames(rows, start, BATCH)).rejections

        row = _status(server.url)  # the server runs and holds the asset: read the table
        assert (row["committed_sequence"], row["revolutions"]) == (sent - 1, sent)
        assert row["detectors"] and {d["phase"] for d in row["detectors"]} == {"monitoring"}

        audit = tmp_path / "ops-audit.sqlite"
        done = gearwatch("relearn", ASSET, "--state", server.url, "--yes", "--audit", str(audit))
        assert done.returncode == 0, done.stderr
        assert "learns anew" in done.stdout and SECRET not in done.stdout + done.stderr
        row = _status(server.url)
        assert (row["committed_sequence"], row["revolutions"], row["detectors"]) == (
            sent - 1,
            sent,
            None,
        )

        # The server's next commit is refused: the stream ends UNAVAILABLE, nothing stored.
        stream.send(
            ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=_frames(rows, sent, BATCH)))
        )
        ended = stream.status()
        assert ended.code() is grpc.StatusCode.UNAVAILABLE
        assert "ownership_lost" in (ended.details() or "")
    finally:
        stream.close()
    assert _status(server.url)["detectors"] is None

    # The agent reconnects: the forgotten state is loaded, position kept, learning anew.
    stream = RawStream(f"127.0.0.1:{server.port}", ((ASSET_METADATA_KEY, ASSET),))
    try:
        welcome = stream.hello(ASSET)
        (position,) = welcome.positions
        assert position.committed_sequence == sent - 1
        assert not stream.batch(*_frames(rows, sent, BATCH)).rejections
    finally:
        stream.close()
    row = _status(server.url)
    assert (row["committed_sequence"], row["revolutions"]) == (sent + BATCH - 1, sent + BATCH)
    assert row["detectors"]
    assert [(d["phase"], d["learned"]) for d in row["detectors"]] == [("learning", BATCH)] * 2

    history = gearwatch(
        "status", "--history", ASSET, "--state", server.url, "--audit", str(audit), "--json"
    )
    assert history.returncode == 0, history.stderr
    (record,) = json.loads(history.stdout)
    assert (record["action"], record["outcome"]) == ("relearn", "done")
    assert "shared database" in record["detail"] and SECRET not in record["detail"]


def test_relearn_of_an_unknown_asset_on_the_database_changes_nothing(server: Running) -> None:
    done = gearwatch("relearn", "nope", "--state", server.url, "--yes")
    assert done.returncode == 1
    assert "no asset 'nope'" in done.stderr and SECRET not in done.stderr


def test_a_server_whose_database_is_unreachable_stops_naming_it_without_the_password(
    tmp_path: Path,
) -> None:
    url = f"postgresql://gw:{SECRET}@/gearwatch?host={tmp_path / 'no-socket-here'}"
    done = gearwatch(
        "server", "--state", url, "--grpc-listen", "127.0.0.1:0", "--metrics-listen",
        "127.0.0.1:0",
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "cannot connect to the state database" in done.stderr
    assert "postgresql://gw@" in done.stderr and SECRET not in done.stdout + done.stderr

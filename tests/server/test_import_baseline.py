"""Commissioning an asset on a baseline file, through a real server over real gRPC.

* ``gearwatch import-baseline``: the asset monitors from its next revolution
  (no learning), scoring exactly as the pipeline the file was learned in would
  have gone on; a restart keeps the imported baseline; the import is logged
  with the asset, the file's origin and the detectors.
* A damaged file, a mismatched one (another parameter, another revolution
  length), an unknown asset, an asset that has committed nothing: refused
  with a status and the reason, the asset's state in memory and in the state
  file unchanged; the command names the file.
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.offline.baseline_file import write_baseline
from gearwatch.server.app import ServerApp
from gearwatch.server.baseline import capture_baseline
from gearwatch.server.config import load_server_config
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2
from tests.server.running import Samples, gearwatch, scrape
from tests.server.test_grpc_service import RawStream, admin_call, frame

pytestmark = pytest.mark.integration

LEARN = 20
HOST = PluginHost(autoload=False)


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "server.yaml"
    relative = {"detectors": [{"plugin": "optimal_filter", "params": {"relative": True}}]}
    path.write_text(
        json.dumps(
            {
                "grpc": {"listen": "127.0.0.1:0"},
                "metrics": {"listen": "127.0.0.1:0"},
                "state": {"path": str(tmp_path / "state.sqlite")},
                "default_pipeline": {"learn_revolutions": LEARN, "detectors": ["optimal_filter"]},
                "assets": {"gb": None, "gb2": relative, "fresh": None},
            }
        )
    )
    return path


def _server(config: Path) -> ServerApp:
    return ServerApp(load_server_config(config, {}), registry=CollectorRegistry(), host=HOST)


def _healthy(count: int, seed: int, day: float = 1.0) -> np.ndarray:
    """Simulated revolutions as the wire carries them (float32), so offline sees the same."""
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(count, day)
    return rows.astype(np.float32).astype(np.float64)


def _send(app: ServerApp, asset: str, first: int, rows: np.ndarray) -> None:
    stream = RawStream(f"127.0.0.1:{app.grpc_port}")
    try:
        stream.hello(asset)
        ack = stream.batch(*(frame(first + i, asset, row) for i, row in enumerate(rows)))
        assert not ack.rejections, ack
    finally:
        stream.channel.close()


def _learned(config: Path, rows: np.ndarray) -> AssetPipeline:
    """The pipeline of asset ``gb``, run offline over ``rows`` (it learns on the first 20)."""
    pipeline_config = load_server_config(config, {}).pipeline_for("gb")
    assert pipeline_config is not None
    pipeline = AssetPipeline("replay", pipeline_config, HOST)
    pipeline.process(rows)
    return pipeline


def _baseline_file(tmp_path: Path, pipeline: AssetPipeline, spr: int = 1200) -> Path:
    path = tmp_path / "known-good.baseline.json"
    write_baseline(path, capture_baseline(pipeline, HOST.registrations(), samples_per_rev=spr))
    return path


def _of(samples: Samples, name: str, asset: str = "gb") -> float | None:
    return samples.get((name, (("asset", asset), ("detector", "optimal_filter"))))


def _stored(tmp_path: Path, asset: str) -> object:
    with SqliteStateStore(tmp_path / "state.sqlite") as store:  # a reader beside the server
        record = store.load(asset)
    assert record is not None
    return (record.last_sequence, record.revolutions, record.state)


def test_an_imported_baseline_monitors_from_the_next_revolution_and_survives_a_restart(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = _config(tmp_path)
    known_good = _healthy(30, seed=7)
    pipeline = _learned(config, known_good)
    path = _baseline_file(tmp_path, pipeline)
    later = _healthy(6, seed=8, day=2.0)
    expected = pipeline.process(later)[0].results  # the learning pipeline, going on

    caplog.set_level(logging.WARNING, logger="gearwatch.server.ingest")
    with _server(config) as app:
        _send(app, "gb", 0, _healthy(3, seed=9))  # its agent is on: learning, 3 of 20
        assert _of(scrape(app), "gearwatch_learning_progress_ratio") == pytest.approx(3 / LEARN)
        server = f"127.0.0.1:{app.grpc_port}"

        done = gearwatch("import-baseline", "gb", str(path), "--server", server)
        assert done.returncode == 0, done.stderr
        assert f"gb: baseline {path} imported" in done.stdout
        assert "monitoring from the next revolution with optimal_filter" in done.stdout
        metrics = scrape(app)
        assert _of(metrics, "gearwatch_learning_progress_ratio") == 1.0
        assert _of(metrics, "gearwatch_score") is None  # nothing scored yet

        _send(app, "gb", 3, later)
        metrics = scrape(app)
        assert _of(metrics, "gearwatch_score") == pytest.approx(float(expected.score[-1]))
        assert _of(metrics, "gearwatch_threshold") == pytest.approx(float(expected.threshold))
        assert _of(metrics, "gearwatch_learning_progress_ratio") == 1.0
    (line,) = [r.getMessage() for r in caplog.records if "baseline imported" in r.getMessage()]
    assert line.startswith("asset gb: baseline imported, monitoring from the next revolution")
    assert "detectors optimal_filter" in line and "30 revolutions of 1200 samples" in line

    stored = gearwatch("status", "--state", str(tmp_path / "state.sqlite"), "--json")
    (row,) = [r for r in json.loads(stored.stdout) if r["asset"] == "gb"]
    assert (row["committed_sequence"], row["revolutions"]) == (8, 9)  # its own life count
    assert [(d["phase"], d["learning_progress"]) for d in row["detectors"]] == [("monitoring", 1.0)]

    with _server(config) as app:  # restarted: still monitoring on the imported baseline
        assert _of(scrape(app), "gearwatch_learning_progress_ratio") == 1.0
        more = _healthy(2, seed=10, day=3.0)
        again = pipeline.process(more)[0].results
        _send(app, "gb", 9, more)
        assert _of(scrape(app), "gearwatch_score") == pytest.approx(float(again.score[-1]))


def _import(app: ServerApp, asset: str, data: bytes) -> grpc.RpcError:
    request = ingest_pb2.ImportBaselineRequest(asset=asset, baseline=data)
    with pytest.raises(grpc.RpcError) as info:
        admin_call(f"127.0.0.1:{app.grpc_port}", "ImportBaseline", request)
    return info.value


def test_a_bad_or_mismatched_baseline_is_refused_and_changes_nothing(tmp_path: Path) -> None:
    config = _config(tmp_path)
    good = _baseline_file(tmp_path, _learned(config, _healthy(30, seed=7)))
    data = good.read_bytes()
    flipped = bytearray(data)
    flipped[len(flipped) // 3] ^= 0x10
    short = tmp_path / "short.baseline.json"
    pipeline_config = load_server_config(config, {}).pipeline_for("gb")
    assert pipeline_config is not None
    unchecked = replace(pipeline_config, sensor_faults=None)  # as far as 1024 samples go
    other_length = AssetPipeline("replay", unchecked, HOST)
    other_length.process(_healthy(30, seed=7)[:, :1024])
    write_baseline(
        short, capture_baseline(other_length, HOST.registrations(), samples_per_rev=1024)
    )

    with _server(config) as app:
        _send(app, "gb", 0, _healthy(3, seed=9))
        _send(app, "gb2", 0, _healthy(3, seed=9))
        before = (_stored(tmp_path, "gb"), _stored(tmp_path, "gb2"), scrape(app))

        damaged = _import(app, "gb", bytes(flipped))
        assert damaged.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert "the baseline for asset 'gb': fails its sha256 checksum" in str(damaged.details())
        mismatched = _import(app, "gb2", data)
        assert mismatched.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert "detector 'optimal_filter': params.relative false → true" in str(
            mismatched.details()
        )
        length = _import(app, "gb", short.read_bytes())
        assert length.code() is grpc.StatusCode.INVALID_ARGUMENT
        assert "revolutions of 1200 samples here, the baseline was learned on 1024" in str(
            length.details()
        )
        assert _import(app, "nope", data).code() is grpc.StatusCode.NOT_FOUND
        fresh = _import(app, "fresh", data)
        assert fresh.code() is grpc.StatusCode.FAILED_PRECONDITION
        assert "committed no frame yet" in str(fresh.details())

        server = f"127.0.0.1:{app.grpc_port}"
        refused = gearwatch("import-baseline", "gb2", str(good), "--server", server)
        assert refused.returncode == 1
        assert f"gearwatch import-baseline: {good}: refused by {server}" in refused.stderr
        assert "params.relative false → true" in refused.stderr
        assert "asset 'gb2' is unchanged" in refused.stderr
        local = tmp_path / "damaged.baseline.json"
        local.write_bytes(bytes(flipped))
        checked = gearwatch("import-baseline", "gb", str(local), "--server", server)
        assert checked.returncode == 2
        assert f"{local}: fails its sha256 checksum" in checked.stderr

        after = (_stored(tmp_path, "gb"), _stored(tmp_path, "gb2"), scrape(app))
        assert after[:2] == before[:2]
        for name in ("gearwatch_learning_progress_ratio", "gearwatch_threshold"):
            for asset in ("gb", "gb2"):
                assert _of(after[2], name, asset) == _of(before[2], name, asset)
        assert _of(after[2], "gearwatch_learning_progress_ratio") == pytest.approx(3 / LEARN)

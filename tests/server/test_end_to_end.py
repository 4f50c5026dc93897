"""Agent processes → real gRPC → server → SQLite → /metrics, as a user runs them.

The must-show of the agent ↔ server issue: a faulty and a healthy simulated
gearbox replayed by agents as two assets; C_dd = 1 only for the faulty one;
the revolution counter equals what was sent; a server restart between the
learning period and the fault restores the baseline instead of re-learning.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel
from gearwatch.offline.bench import write_run
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2
from tests.server.running import gearwatch, scrape
from tests.server.test_grpc_service import RawStream, frame

pytestmark = pytest.mark.integration


def _server(state: Path) -> ServerApp:
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    return ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False))


def _agent(port: int, asset: str, files: list[Path]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "gearwatch.cli.agent",
            "--server",
            f"127.0.0.1:{port}",
            "--asset",
            asset,
            "--source",
            "file",
            "--samples-per-rev",
            "1200",
            "--rate",
            "max",
            "--connect-timeout",
            "20",
            *map(str, files),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def _get(
    metrics: dict[tuple[str, tuple[tuple[str, str], ...]], float], name: str, **labels: str
) -> float:
    return metrics[(name, tuple(sorted(labels.items())))]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Path]]:
    root = tmp_path_factory.mktemp("runs")
    return {
        "faulty": write_run(root / "faulty", GearboxModel(), days=12, revolutions=50, seed=0),
        "healthy": write_run(
            root / "healthy", GearboxModel(spall_onset_day=None), days=12, revolutions=50, seed=2
        ),
    }


def test_faulty_and_healthy_assets_over_real_sockets(
    tmp_path: Path, runs: dict[str, list[Path]]
) -> None:
    with _server(tmp_path / "state.sqlite") as app:
        for asset, files in (
            ("gearbox-faulty", runs["faulty"]),
            ("gearbox-healthy", runs["healthy"]),
        ):
            done = _agent(app.grpc_port, asset, files)
            assert done.returncode == 0, done.stderr
        m = scrape(app)
    of = {"detector": "optimal_filter"}
    assert _get(m, "gearwatch_cdd", asset="gearbox-faulty", **of) == 1.0
    assert _get(m, "gearwatch_cdd", asset="gearbox-healthy", **of) == 0.0
    assert _get(m, "gearwatch_revolutions_flagged_total", asset="gearbox-healthy", **of) == 0
    assert _get(m, "gearwatch_revolutions_flagged_total", asset="gearbox-faulty", **of) >= 300
    for asset in ("gearbox-faulty", "gearbox-healthy"):
        assert _get(m, "gearwatch_revolutions_total", asset=asset) == 600
        assert _get(m, "gearwatch_learning_progress_ratio", asset=asset, **of) == 1.0
        assert _get(m, "gearwatch_threshold", asset=asset, **of) > 0


def test_restart_between_learning_and_fault_keeps_the_baseline(
    tmp_path: Path, runs: dict[str, list[Path]]
) -> None:
    state = tmp_path / "state.sqlite"
    files = runs["faulty"]
    with _server(state) as app:
        assert _agent(app.grpc_port, "gb", files[:3]).returncode == 0  # days 1-3: learn, monitor
        before = scrape(app)
    threshold = _get(before, "gearwatch_threshold", asset="gb", detector="optimal_filter")
    with _server(state) as app:
        restored = scrape(app)
        # the baseline is back before any new frame arrives: no re-learning
        assert (
            _get(restored, "gearwatch_threshold", asset="gb", detector="optimal_filter")
            == threshold
        )
        assert (
            _get(
                restored, "gearwatch_learning_progress_ratio", asset="gb", detector="optimal_filter"
            )
            == 1.0
        )
        assert _get(restored, "gearwatch_revolutions_total", asset="gb") == 150
        done = _agent(app.grpc_port, "gb", files[3:])  # days 4-12, the spall from day 6
        assert done.returncode == 0, done.stderr
        after = scrape(app)
    assert _get(after, "gearwatch_threshold", asset="gb", detector="optimal_filter") == threshold
    assert _get(after, "gearwatch_cdd", asset="gb", detector="optimal_filter") == 1.0
    assert _get(after, "gearwatch_revolutions_total", asset="gb") == 600


def test_status_and_relearn_through_the_admin_service(
    tmp_path: Path, runs: dict[str, list[Path]]
) -> None:
    state = tmp_path / "state.sqlite"
    with _server(state) as app:
        assert _agent(app.grpc_port, "gb", runs["healthy"][:2]).returncode == 0
        server = f"127.0.0.1:{app.grpc_port}"
        status = gearwatch("status", "--server", server)
        assert status.returncode == 0, status.stderr
        line = next(line for line in status.stdout.splitlines() if line.startswith("gb "))
        assert line.split()[1:3] == ["99", "100"]  # committed sequence, revolutions
        assert "optimal_filter S_d=" in line
        relearn = gearwatch("relearn", "gb", "--yes", "--server", server)
        assert relearn.returncode == 0, relearn.stderr
        m = scrape(app)
        assert (
            _get(m, "gearwatch_learning_progress_ratio", asset="gb", detector="optimal_filter")
            == 0.0
        )
        assert ("gearwatch_threshold", (("asset", "gb"), ("detector", "optimal_filter"))) not in m
        assert _get(m, "gearwatch_revolutions_total", asset="gb") == 100  # life count kept
        unknown = gearwatch("relearn", "nope", "--yes", "--server", server)
        assert unknown.returncode == 1 and "NOT_FOUND" in unknown.stderr
    offline = gearwatch("status", "--state", str(state))
    assert offline.returncode == 0, offline.stderr
    assert "learns anew" in next(
        line for line in offline.stdout.splitlines() if line.startswith("gb ")
    )


def test_bad_frames_are_rejected_counted_and_change_no_state(tmp_path: Path) -> None:
    """Each bad-frame class, against the real ingest and store: rejected, counted, no effect."""
    config_file = tmp_path / "server.yaml"
    config_file.write_text(
        "unknown_assets: refuse\nassets: {gb: {learn_revolutions: 4}}\n"
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: '{tmp_path / 'state.sqlite'}'}}\n"
    )
    config = load_server_config(config_file)
    rng = np.random.default_rng(0)
    good = [frame(i, "gb", rng.standard_normal(64)) for i in range(6)]
    bad_length = frame(6, "gb", rng.standard_normal(65))
    nan = frame(7, "gb", np.where(np.arange(64) == 3, np.nan, 1.0))
    odd_bytes = frame(8, "gb", rng.standard_normal(64))
    odd_bytes.samples = odd_bytes.samples[:-1]
    backwards = frame(2, "gb", rng.standard_normal(64))
    unknown = frame(0, "other", rng.standard_normal(64))
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        stream = RawStream(f"127.0.0.1:{app.grpc_port}")
        try:
            welcome = stream.hello("gb", "other")
            assert list(welcome.refused_assets) == ["other"]
            assert not stream.batch(*good).rejections
            with SqliteStateStore(tmp_path / "state.sqlite") as store:
                before = store.load("gb")
            ack = stream.batch(bad_length, nan, odd_bytes, backwards, unknown)
            reasons = [_reason_name(r) for r in ack.rejections]
            assert reasons == [
                "wrong_length",
                "non_finite",
                "bad_byte_count",
                "sequence_backwards",
                "unknown_asset",
            ]
            with SqliteStateStore(tmp_path / "state.sqlite") as store:
                after = store.load("gb")
            assert before is not None and after is not None
            assert after.pipeline_state == before.pipeline_state
            assert after.last_sequence == 5
            follow_up = stream.batch(frame(9, "gb", rng.standard_normal(64)))  # stream goes on
            assert not follow_up.rejections
            assert [(p.asset, p.committed_sequence) for p in follow_up.committed] == [("gb", 9)]
        finally:
            stream.close()
        m = scrape(app)
    for asset, reason in (
        ("gb", "wrong_length"),
        ("gb", "non_finite"),
        ("gb", "bad_byte_count"),
        ("gb", "sequence_backwards"),
        ("_unknown", "unknown_asset"),
    ):
        assert _get(m, "gearwatch_frames_rejected_total", asset=asset, reason=reason) == 1
    assert _get(m, "gearwatch_revolutions_total", asset="gb") == 7


def _reason_name(rejection: ingest_pb2.Rejection) -> str:
    return str(ingest_pb2.Rejection.Reason.Name(rejection.reason)).lower()

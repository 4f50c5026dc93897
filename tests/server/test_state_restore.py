"""Must-shows of the typed asset state, over real sockets and the real commands.

* A detector parameter changed between two runs: the server refuses to start,
  naming the asset, the detector and the keys with their old and new values;
  ``gearwatch relearn ASSET --state`` is the remedy.
* A re-learn: status (live and from the file) and, after a restart mid-relearn,
  ``/metrics`` show the learning phase only, no S_d or C_dd learnt before.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import StateMismatchError
from tests.server.running import gearwatch, scrape
from tests.server.test_grpc_service import RawStream, frame

pytestmark = pytest.mark.integration

LEARN = 20
OF = {"asset": "gb", "detector": "optimal_filter"}


def _config(tmp_path: Path, params: dict[str, object]) -> Path:
    path = tmp_path / "server.yaml"
    detector = {"plugin": "optimal_filter", "params": params}
    path.write_text(
        json.dumps(
            {
                "grpc": {"listen": "127.0.0.1:0"},
                "metrics": {"listen": "127.0.0.1:0"},
                "state": {"path": str(tmp_path / "state.sqlite")},
                "default_pipeline": {"learn_revolutions": LEARN, "detectors": [detector]},
            }
        )
    )
    return path


def _server(config: Path) -> ServerApp:
    return ServerApp(
        load_server_config(config, {}),
        registry=CollectorRegistry(),
        host=PluginHost(autoload=False),
    )


def _revolutions(count: int, seed: int = 4) -> np.ndarray:
    return GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(count, 1.0)


def _send(app: ServerApp, first: int, rows: np.ndarray) -> None:
    stream = RawStream(f"127.0.0.1:{app.grpc_port}")
    try:
        stream.hello("gb")
        ack = stream.batch(*(frame(first + i, "gb", row) for i, row in enumerate(rows)))
        assert not ack.rejections, ack
    finally:
        stream.channel.close()


def _sample(
    metrics: dict[tuple[str, tuple[tuple[str, str], ...]], float], name: str
) -> float | None:
    return metrics.get((name, tuple(sorted(OF.items()))))


@pytest.mark.parametrize(
    ("before", "after", "shown"),
    [
        ({}, {"relative": True}, "params.relative false → true"),
        ({"fm": 1.21}, {"fm": 1.5}, "params.fm 1.21 → 1.5"),
        ({}, {"measurement_noise_ratio": 0.3}, "params.measurement_noise_ratio 0.1 → 0.3"),
    ],
    ids=["relative", "fm", "measurement_noise_ratio"],
)
def test_a_changed_detector_parameter_is_refused_at_start(
    tmp_path: Path, before: dict[str, object], after: dict[str, object], shown: str
) -> None:
    with _server(_config(tmp_path, before)) as app:
        _send(app, 0, _revolutions(LEARN + 5))
    changed = _server(_config(tmp_path, after))
    with pytest.raises(StateMismatchError) as info:
        changed.start()
    message = str(info.value)
    assert "asset 'gb', detector 'optimal_filter'" in message
    assert shown in message
    assert str(tmp_path / "state.sqlite") in message
    assert "gearwatch relearn gb --state" in message
    with _server(_config(tmp_path, before)) as app:  # the old parameters still fit
        assert _sample(scrape(app), "gearwatch_learning_progress_ratio") == 1.0


def test_writing_a_default_out_is_not_a_change(tmp_path: Path) -> None:
    with _server(_config(tmp_path, {})) as app:
        _send(app, 0, _revolutions(LEARN + 5))
    with _server(_config(tmp_path, {"order": 2, "relative": False})) as app:
        assert _sample(scrape(app), "gearwatch_learning_progress_ratio") == 1.0


def test_the_server_command_exits_2_and_relearn_state_is_the_remedy(tmp_path: Path) -> None:
    with _server(_config(tmp_path, {})) as app:
        _send(app, 0, _revolutions(LEARN + 5))
    config = _config(tmp_path, {"relative": True})
    done = gearwatch("server", "--config", str(config))
    assert done.returncode == 2, done.stderr
    assert "detector 'optimal_filter'" in done.stderr
    assert "params.relative false → true" in done.stderr
    state = str(tmp_path / "state.sqlite")
    remedy = gearwatch("relearn", "gb", "--yes", "--state", state)
    assert remedy.returncode == 0, remedy.stderr
    with _server(config) as app:  # starts; the asset learns anew under the new parameters
        metrics = scrape(app)
        assert _sample(metrics, "gearwatch_learning_progress_ratio") == 0.0
        assert _sample(metrics, "gearwatch_threshold") is None
        _send(app, LEARN + 5, _revolutions(LEARN, seed=5))
        assert _sample(scrape(app), "gearwatch_learning_progress_ratio") == 1.0


def test_relearn_shows_the_learning_phase_only_in_status_and_after_a_restart(
    tmp_path: Path,
) -> None:
    config = _config(tmp_path, {})
    state = str(tmp_path / "state.sqlite")
    healthy = _revolutions(LEARN + 40)
    with _server(config) as app:
        _send(app, 0, healthy[: LEARN + 10])
        _send(app, LEARN + 10, 8.0 * healthy[LEARN + 10 : LEARN + 20])  # a fault: C_dd = 1
        metrics = scrape(app)
        assert _sample(metrics, "gearwatch_cdd") == 1.0
        assert (_sample(metrics, "gearwatch_threshold") or 0.0) > 0
        server = f"127.0.0.1:{app.grpc_port}"
        relearn = gearwatch("relearn", "gb", "--yes", "--server", server)
        assert relearn.returncode == 0, relearn.stderr

        live = gearwatch("status", "--server", server, "--json")
        assert live.returncode == 0, live.stderr
        (row,) = json.loads(live.stdout)
        assert [(d["phase"], d["threshold"], d["cdd"]) for d in row["detectors"]] == [
            ("learning", None, None)
        ]
        _send(app, LEARN + 20, healthy[LEARN + 20 : LEARN + 25])  # 5 of 20: mid-relearn
        metrics = scrape(app)
        assert _sample(metrics, "gearwatch_cdd") == 0.0
        assert _sample(metrics, "gearwatch_threshold") is None

    stored = gearwatch("status", "--state", state, "--json")
    assert stored.returncode == 0, stored.stderr
    (row,) = json.loads(stored.stdout)
    assert row["committed_sequence"] == LEARN + 24
    assert [(d["phase"], d["learned"], d["threshold"], d["cdd"]) for d in row["detectors"]] == [
        ("learning", 5, None, None)
    ]

    with _server(config) as app:  # restarted mid-relearn
        metrics = scrape(app)
        assert _sample(metrics, "gearwatch_cdd") == 0.0
        assert _sample(metrics, "gearwatch_threshold") is None
        assert _sample(metrics, "gearwatch_score") is None
        assert _sample(metrics, "gearwatch_learning_progress_ratio") == pytest.approx(5 / LEARN)

"""Two accelerometers of one asset: ``gearwatch agent --source stdin`` through a real server.

A producer process writes 60 revolutions of two simulated sensors as
interleaved float32 (column 0 the drive end, which the spall's impact does not
reach, column 1 the non-drive end, which sees it three times as strong; the
spall starts at revolution 30). A real ``gearwatch agent`` reads them from its
standard input, cuts both at the same revolutions (encoder-clocked: every 1200
samples), and sends one frame per channel per revolution to a real server.
The server's /metrics is the proof: each channel counted 60 revolutions,
learned on its own 30 and scored the rest on its own, under its ``channel``
label; only the non-drive end is flagged.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from tests.cli.test_agent_sources import agent_command
from tests.server.running import scrape

pytestmark = pytest.mark.integration

LEARN = 30
COUNT = 60

PRODUCER = """
import sys
import numpy as np
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator, SensorPath
seed = int(sys.argv[1])
sensors = (SensorPath("de", spall_gain=0.0), SensorPath("nde", gain=0.8, spall_gain=3.0))
sim = GearboxSimulator(GearboxModel(spall_onset_day=6.0), seed=seed)
healthy = sim.sensor_revolutions(30, 1.0, sensors)
spalled = sim.sensor_revolutions(30, 12.0, sensors)
columns = [np.concatenate([h, s]).ravel() for h, s in zip(healthy, spalled)]
data = np.column_stack(columns).astype("<f4").tobytes()
out = sys.stdout.buffer
for start in range(0, len(data), 4099):  # reads split samples and frames
    out.write(data[start : start + 4099])
out.flush()
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    root = tmp_path_factory.mktemp("channels")
    config = root / "server.yaml"
    config.write_text(
        f"default_pipeline: {{learn_revolutions: {LEARN}, "
        "detectors: [{name: kurtosis, plugin: kurtosis}]}\n"
    )
    loaded = load_server_config(
        config,
        {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": root / "s.db"},
    )
    with ServerApp(loaded, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        yield app


def _run(app: ServerApp, asset: str, seed: int, *channel_options: str) -> str:
    producer = subprocess.Popen([sys.executable, "-c", PRODUCER, str(seed)], stdout=subprocess.PIPE)
    assert producer.stdout is not None
    agent = agent_command(
        app,
        asset,
        *("--source", "stdin", "--channels", "2", "--samples-per-rev", "1200"),
        *channel_options,
    )
    try:
        done = subprocess.run(
            agent, stdin=producer.stdout, capture_output=True, text=True, timeout=120, check=False
        )
    finally:
        producer.stdout.close()
        assert producer.wait(60) == 0
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_named_channels_learn_score_and_count_on_their_own(
    server: ServerApp, seed: int
) -> None:
    asset = f"rig-{seed}"
    out = _run(server, asset, seed, "--vibration-channels", "de=0,nde=1")
    assert f"{2 * COUNT} revolutions sent, {2 * COUNT} acknowledged, 0 rejected" in out
    samples = scrape(server)

    def value(name: str, **labels: str) -> float | None:
        return samples.get((name, tuple(sorted({"asset": asset, **labels}.items()))))

    for channel in ("de", "nde"):
        assert value("gearwatch_revolutions_total", channel=channel) == COUNT
        assert (
            value("gearwatch_learning_progress_ratio", channel=channel, detector="kurtosis") == 1.0
        )
    assert value("gearwatch_revolutions_total") == 0  # no default-channel frame
    flagged_nde = value("gearwatch_revolutions_flagged_total", channel="nde", detector="kurtosis")
    flagged_de = value("gearwatch_revolutions_flagged_total", channel="de", detector="kurtosis")
    # The spall reaches the non-drive end only: every spalled revolution of it is
    # flagged, and the drive end's 30 monitored revolutions raise at most 3 (10 %)
    # false alarms, the bound of a threshold learned from 30 revolutions.
    assert flagged_nde == COUNT - LEARN, (seed, flagged_nde)
    assert flagged_de is not None and flagged_de <= 3, (seed, flagged_de)


def test_a_list_of_columns_names_the_channels_after_them(server: ServerApp) -> None:
    _run(server, "rig-columns", 5, "--channel", "0,1")
    samples = scrape(server)
    for channel in ("ch0", "ch1"):
        key = (
            "gearwatch_revolutions_total",
            tuple(sorted({"asset": "rig-columns", "channel": channel}.items())),
        )
        assert samples.get(key) == COUNT


def test_agent_help_documents_several_channels() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gearwatch.cli.main", "agent", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0
    assert "--vibration-channels" in done.stdout and "NAME=C" in done.stdout
    assert "one frame each per revolution" in " ".join(done.stdout.split())

"""``gearwatch agent`` fed by another program, and by a third-party source plugin, end to end.

Real processes, a real pipe or FIFO between them, real gRPC to a real server,
and the server's own count (``gearwatch_revolutions_total`` on /metrics) as
the proof: the must-shows of the stream source and of source plugins.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from tests.plugin_packages import gearwatch, install_privately, run_tests
from tests.server.running import scrape

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
SINE = ROOT / "plugins" / "examples" / "gearwatch-sine-source"

# Writes revolutions of a simulated gearbox as float32 in uneven pieces, so the
# agent's reads split samples; with TACHO set, as time samples beside a pulse.
PRODUCER = """
import os, sys
import numpy as np
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
revolutions = int(sys.argv[1])
out = open(sys.argv[2], "wb") if len(sys.argv) > 2 else sys.stdout.buffer
block = GearboxSimulator(GearboxModel(spall_onset_day=None)).revolutions(revolutions, 1.0)
if os.environ.get("TACHO"):
    n = block.size
    pulse = (np.arange(n) % 1200 < 60).astype(float)  # a rising edge every 1200 samples
    data = np.column_stack([block.ravel(), np.roll(pulse, 300)]).astype("<f4").tobytes()
else:
    data = block.astype("<f4").tobytes()
for start in range(0, len(data), 1001):
    out.write(data[start : start + 1001])
    out.flush()
out.close()
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    state = tmp_path_factory.mktemp("server") / "state.sqlite"
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        yield app


def counted(app: ServerApp, asset: str) -> float:
    return scrape(app)[("gearwatch_revolutions_total", (("asset", asset),))]


def agent_command(app: ServerApp, asset: str, *options: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "gearwatch.cli.main",
        "agent",
        "--server",
        f"127.0.0.1:{app.grpc_port}",
        "--asset",
        asset,
        "--connect-timeout",
        "20",
        *options,
    ]


def piped(
    producer_args: list[str], agent: list[str], env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``producer | agent``: two processes and an OS pipe between them."""
    producer = subprocess.Popen(
        [sys.executable, "-c", PRODUCER, *producer_args], stdout=subprocess.PIPE, env=env
    )
    assert producer.stdout is not None
    try:
        done = subprocess.run(
            agent, stdin=producer.stdout, capture_output=True, text=True, timeout=120, check=False
        )
    finally:
        producer.stdout.close()
        assert producer.wait(60) == 0
    return done


def test_stdin_60_revolutions_reach_the_server(server: ServerApp) -> None:
    agent = agent_command(server, "stdin-gb", "--source", "stdin", "--samples-per-rev", "1200")
    done = piped(["60"], agent)
    assert done.returncode == 0, done.stderr
    assert "60 revolutions sent, 60 acknowledged, 0 rejected" in done.stdout
    assert counted(server, "stdin-gb") == 60


def test_a_tacho_channel_on_stdin_gives_one_revolution_per_pulse(server: ServerApp) -> None:
    agent = agent_command(
        server,
        "tacho-gb",
        *("--source", "stdin", "--channels", "2", "--tacho-channel", "1"),
        *("--fs", "20000", "--samples-per-rev", "1024"),
    )
    done = piped(["40"], agent, env={**os.environ, "TACHO": "1"})
    assert done.returncode == 0, done.stderr
    # 40 pulses at 300, 1500, …: 39 revolutions between them, the last ending 900
    # samples before the end (its kernel fits), the first starting 300 in.
    assert counted(server, "tacho-gb") == 39


def test_a_named_pipe_feeds_the_agent_until_its_writer_closes(
    server: ServerApp, tmp_path: Path
) -> None:
    fifo = tmp_path / "daq.fifo"
    os.mkfifo(fifo)
    writer = subprocess.Popen([sys.executable, "-c", PRODUCER, "25", str(fifo)])
    done = subprocess.run(
        agent_command(server, "fifo-gb", "--source", "pipe", "--path", str(fifo)),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert writer.wait(60) == 0
    assert done.returncode == 0, done.stderr
    assert counted(server, "fifo-gb") == 25


def test_a_trailing_partial_sample_is_reported_and_the_whole_revolutions_delivered(
    server: ServerApp,
) -> None:
    data = bytes(4 * 1200 * 3) + b"\x01\x02\x03"
    agent = agent_command(server, "partial-gb", "--source", "stdin")
    done = subprocess.run(agent, input=data, capture_output=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert b"the input ended inside a sample: 3 trailing bytes ignored" in done.stderr
    assert counted(server, "partial-gb") == 3


def test_a_third_party_source_plugin_is_listed_and_streams(
    server: ServerApp, tmp_path: Path
) -> None:
    env = install_privately(SINE, tmp_path / "site")
    listing = gearwatch(env, "plugins")  # exit 0: neither host takes it for broken
    sources = listing[listing.index("sources:") :]
    assert re.search(
        r"^sine\s+entry point gearwatch-sine-source==0\.1\.0\s+a synthetic", sources, re.M
    )
    assert re.search(r"^stdin\s+built-in\s", sources, re.M)
    kit = run_tests(env, SINE / "tests", tmp_path)
    assert kit.returncode == 0, kit.stdout + kit.stderr
    config = tmp_path / "agent.yaml"
    config.write_text("source: {type: sine, order: 21, max_revolutions: 40}\n")
    agent = agent_command(server, "sine-gb", "--config", str(config))
    done = subprocess.run(agent, capture_output=True, text=True, env=env, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert counted(server, "sine-gb") == 40
    bad = subprocess.run(
        [*agent, "--source", "sine", "--channels", "2"], capture_output=True, text=True, env=env
    )
    assert bad.returncode == 2
    assert "unknown key(s) in source: channels (known: order" in bad.stderr

"""What ``gearwatch agent`` logs while it runs: a real agent process against a real server.

Each test starts the agent as a subprocess (``python -m gearwatch.cli.main
agent``, no ``--log-level``: the default must let these lines through) and
stands up a real gRPC ingest service on loopback, as tests/cli/test_agent.py
does; the assertions read the agent's stderr.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gearwatch.server.grpc_service import build_grpc_server
from tests.agent.test_transport_delivery import SPR
from tests.agent.test_transport_delivery import Sink as CommittingSink
from tests.cli.test_agent import NoAdmin, Sink, free_port

pytestmark = pytest.mark.integration

SUMMARY = re.compile(
    r"asset gb1: (\d+) revolutions sent \((\d+) in the last [0-9.]+ s\), (\d+) acknowledged, "
    r"(\d+) buffered, (\d+) rejected.*, (\d+) lost in acquisition, (\d+) reconnects, (\d+) resent"
)


class Served:
    """A real Ingest service on ``port`` over ``sink``, which can be stopped and restarted."""

    def __init__(self, sink: object, port: int) -> None:
        self.sink, self.port = sink, port
        self.server = self._start()

    def _start(self) -> object:
        server, _, port = build_grpc_server(
            self.sink,  # type: ignore[arg-type]
            NoAdmin(),
            f"127.0.0.1:{self.port}",
            max_workers=8,
        )
        assert port == self.port
        server.start()
        return server

    def stop(self) -> None:
        self.server.stop(0).wait(10)  # type: ignore[attr-defined]

    def restart(self) -> None:
        self.server = self._start()


@pytest.fixture
def recording(tmp_path: Path) -> Iterator[Path]:
    path = tmp_path / "run.npy"
    np.save(path, np.random.default_rng(3).standard_normal(400 * SPR))  # 400 revolutions
    yield path


def agent(port: int, *options: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "gearwatch.cli.main",
        "agent",
        "--server",
        f"127.0.0.1:{port}",
        "--asset",
        "gb1",
        "--agent-id",
        "edge-7",
        "--source",
        "file",
        "--samples-per-rev",
        str(SPR),
        "--connect-timeout",
        "20",
        *options,
    ]


def run(command: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)


def test_connect_and_a_periodic_summary_are_logged_at_the_default_level(
    recording: Path, tmp_path: Path
) -> None:
    short = tmp_path / "short.npy"
    np.save(short, np.load(recording)[: 30 * SPR])  # 30 revolutions paced at 20/s: 1.5 s
    port = free_port()
    served = Served(Sink(), port)
    try:
        done = run(agent(port, "--rate", "20", "--summary-interval", "0.25", str(short)))
    finally:
        served.stop()
    assert done.returncode == 0, done.stderr
    assert (
        f"INFO gearwatch.agent.transport: asset gb1: connected to 127.0.0.1:{port}, committed "
        "nothing (the server's position; stream for assets gb1, agent edge-7); resending 0 "
        "revolutions" in done.stderr
    ), done.stderr
    summaries = [SUMMARY.search(line) for line in done.stderr.splitlines() if "INFO" in line]
    found = [m for m in summaries if m is not None]
    # the pacing holds the run for 1.5 s: at least a few 0.25 s intervals pass
    assert len(found) >= 2, done.stderr
    sent = [int(m.group(1)) for m in found]
    assert sent == sorted(sent) and sent[-1] <= 30
    for m in found:
        total, _, acked, buffered, rejected, lost, _, _ = (int(g) for g in m.groups())
        # buffered: held unacknowledged, sent or still waiting for its batch
        assert acked + rejected <= total <= acked + rejected + buffered and lost == 0


def test_many_rejections_give_one_line_per_reason_per_interval_with_the_count(
    recording: Path,
) -> None:
    sink = Sink()
    sink.established["gb1"] = 2 * SPR  # every frame is the wrong length for this asset
    port = free_port()
    served = Served(sink, port)
    try:
        done = run(agent(port, "--rate", "max", "--summary-interval", "3600", str(recording)))
    finally:
        served.stop()
    assert done.returncode == 1, done.stderr
    lines = [line for line in done.stderr.splitlines() if "rejected (wrong_length)" in line]
    # the first at once, then, the interval (an hour) not being over, the rest at the end
    assert len(lines) == 2, done.stderr
    assert "asset gb1: frame 0 rejected (wrong_length): " in lines[0]
    counted = re.search(
        r"(\d+) frames rejected \(wrong_length\), sequences 1\.\.399 in the", lines[1]
    )
    assert counted is not None and int(counted.group(1)) == 399, lines[1]
    assert "wrong_length: 400" in done.stderr  # the closing report has the total


def test_a_reconnect_after_an_outage_is_logged_with_its_downtime_and_resent_count(
    recording: Path, tmp_path: Path
) -> None:
    short = tmp_path / "short.npy"
    np.save(short, np.load(recording)[: 40 * SPR])
    sink = CommittingSink()
    port = free_port()
    served = Served(sink, port)
    process = subprocess.Popen(
        agent(port, "--rate", "20", str(short)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while len(sink.applied) < 5 and time.monotonic() < deadline:
            time.sleep(0.02)
        served.stop()
        down = threading.Event()
        down.wait(0.6)  # the server stays down at least this long
        served.restart()
        _, err = process.communicate(timeout=120)
    finally:
        process.kill()
        served.stop()
    assert process.returncode == 0, err
    assert sorted(set(sink.applied)) == list(range(40))
    assert f"connected to 127.0.0.1:{port}, committed nothing" in err
    reconnected = [line for line in err.splitlines() if "reconnected" in line]
    assert len(reconnected) == 1, err
    found = re.search(
        r"INFO gearwatch\.agent\.transport: asset gb1: reconnected to 127\.0\.0\.1:\d+ after "
        r"([0-9.]+) s down \(reconnect \d+\), committed (\d+); resending (\d+) revolutions",
        reconnected[0],
    )
    assert found is not None, reconnected[0]
    assert float(found.group(1)) >= 0.6
    assert int(found.group(2)) >= 4


def test_gearwatch_agent_has_its_own_usage_and_a_version() -> None:
    wrong = run([sys.executable, "-m", "gearwatch.cli.agent", "--server", "h:1", "--bogus"])
    assert wrong.returncode == 2
    assert wrong.stderr.startswith("usage: gearwatch-agent")
    assert "unrecognized arguments: --bogus" in wrong.stderr
    version = run([sys.executable, "-m", "gearwatch.cli.agent", "--version"])
    assert version.returncode == 0 and version.stdout.startswith("gearwatch-agent ")
    sub = run([sys.executable, "-m", "gearwatch.cli.main", "agent", "--version"])
    assert sub.returncode == 0 and sub.stdout.startswith("gearwatch agent ")


def test_a_summary_interval_that_is_no_positive_number_is_a_configuration_error(
    recording: Path,
) -> None:
    done = run(agent(free_port(), "--summary-interval", "0", str(recording)))
    assert done.returncode == 2
    assert "command line: summary_interval_seconds: expected a positive number, got 0.0" in (
        done.stderr
    )

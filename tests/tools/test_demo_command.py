"""``gearwatch demo`` as run from a shell (issue #15, item 5).

Its addresses are printed, the documented ports are the defaults and a taken
one falls back with a notice, a terminal gets the table redrawn in place, a
pipe gets a dozen lines with a summary that counts every gearbox's flagged
revolutions.
"""

from __future__ import annotations

import os
import pty
import re
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from gearwatch.tools.demo import ASSETS, format_summary
from tests.server.running import gearwatch

DEMO = [sys.executable, "-m", "gearwatch.cli.main", "demo"]


@pytest.fixture
def taken() -> Iterator[list[int]]:
    """Two loopback ports held by listening sockets, as another program would."""
    held = []
    for _ in range(2):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen()
        held.append(s)
    yield [s.getsockname()[1] for s in held]
    for s in held:
        s.close()


def test_the_documented_ports_are_the_defaults() -> None:
    text = gearwatch("demo", "--help").stdout
    assert "default 127.0.0.1:50051" in text and "default 127.0.0.1:9109" in text


def test_piped_it_prints_its_addresses_then_a_summary_and_falls_back_from_taken_ports(
    taken: list[int],
) -> None:
    grpc, metrics = taken
    result = gearwatch(
        "demo", "--duration", "3", "--grpc-listen", f"127.0.0.1:{grpc}",
        "--metrics-listen", f"127.0.0.1:{metrics}", timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "\x1b[" not in out
    lines = out.splitlines()
    assert len(lines) <= 12, out  # not a table a second
    assert f"gRPC: 127.0.0.1:{grpc} is in use" in out and "taking a free port" in out
    assert f"metrics: 127.0.0.1:{metrics} is in use" in out
    (address,) = [line for line in lines if "gRPC at" in line]
    found = re.search(r"gRPC at 127\.0\.0\.1:(\d+) \(gearwatch status --server 127\.0\.0\.1:\1\)"
                      r", metrics at http://127\.0\.0\.1:(\d+)/metrics", address)  # fmt: skip
    assert found, address
    assert int(found.group(1)) != grpc and int(found.group(2)) != metrics
    summary = lines[lines.index("summary:") + 1 :]
    assert [line.split()[0] for line in summary] == [a.asset for a in ASSETS]
    for line in summary:
        assert re.search(r"flagged: optimal_filter \d+, gear_health \d+$", line), line
    assert "(healthy)" in summary[0] and "(spall from day 6)" in summary[1]


def _read_until_exit(fd: int, process: subprocess.Popen[bytes], timeout: float) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # the terminal closed with the process
                break
            data += chunk
        elif process.poll() is not None:
            break
    return data


def test_on_a_terminal_the_table_is_redrawn_in_place() -> None:
    primary, secondary = pty.openpty()
    process = subprocess.Popen(
        [*DEMO, "--duration", "3", "--grpc-listen", "127.0.0.1:0", "--metrics-listen",
         "127.0.0.1:0"],
        stdout=secondary, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    os.close(secondary)
    try:
        text = _read_until_exit(primary, process, timeout=120).decode()
    finally:
        os.close(primary)
        status = process.wait(timeout=30)
    assert status == 0
    assert text.count("\x1b[H\x1b[J") >= 2, text  # home and clear: in place, each second
    assert "summary:" in text


def test_the_summary_counts_flagged_revolutions_of_the_healthy_gearboxes() -> None:
    def key(**labels: str) -> tuple[tuple[str, str], ...]:
        return tuple(sorted(labels.items()))

    samples = {
        "gearwatch_revolutions_total": {key(asset=a.asset): 3000.0 for a in ASSETS},
        "gearwatch_revolutions_flagged_total": {
            key(asset="gearbox-03", detector="optimal_filter"): 7.0,
            key(asset="gearbox-03", detector="gear_health"): 0.0,
        },
    }
    lines = format_summary(samples).splitlines()
    assert lines[2] == (
        "gearbox-03 (healthy): 60.0 simulated days, 2950 revolutions monitored, "
        "flagged: optimal_filter 7, gear_health 0"
    )
    assert lines[0].endswith("flagged: optimal_filter -, gear_health -")  # unknown, not 0


def test_sigterm_ends_it_with_its_summary_as_ctrl_c_does() -> None:
    """A demo under a service manager or ``kill`` still says what it saw."""
    process = subprocess.Popen(
        [*DEMO, "--grpc-listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        started = process.stdout.readline()  # the addresses: the server is up
        assert "gRPC at" in started, started
        time.sleep(2.0)  # a couple of simulated days
        process.terminate()
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, err
    summary = out.splitlines()[out.splitlines().index("summary:") + 1 :]
    assert [line.split()[0] for line in summary] == [a.asset for a in ASSETS]

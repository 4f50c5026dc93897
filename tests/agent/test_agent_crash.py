"""Must-show: kill -9 the agent at random points, corrupt its buffer's tail, restart it.

And (issue 13, item 8) the same agent on a disk smaller than its buffer: it
drops its oldest revolutions, is killed, restarts on the full disk, and
finally delivers the rest with every dropped number counted by the server.

A real ``gearwatch-agent`` writes simulated revolutions into its disk buffer
(``fsync: always``, so most of its time is spent inside a write or an fsync,
where the kills land) while no server is up. It is killed with SIGKILL after a
random delay, several times; between kills the test sometimes tears the last
record (as a write cut short) or scribbles over the last records (damage in
place). Each restarted agent must recover every intact record and count the
damaged ones: the test knows both from the segment files alone, using the
record layout of docs/delivery.md, not the buffer's code. Finally a server
comes up and the last agent delivers everything: every number is either
applied or reported lost (``buffer_damaged``), each exactly once.
"""

from __future__ import annotations

import random
import re
import shutil
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.tools.soak.processes import ChildProcess, agent_command, buffer_position, free_port

pytestmark = pytest.mark.integration

HEADER = 8  # segment header
RECORD_HEADER = 20  # magic, length, sequence, CRC-32
ROUNDS = ["none", "torn", "scribble", "none", "scribble", "torn"]
WAIT = 30.0
RECOVERED = re.compile(
    r"recovered (\d+) records \((\d+) unacknowledged\) from \d+ segments; (\d+) damaged"
)


def _config(
    path: Path,
    port: int,
    buffer: Path,
    *,
    revolutions: int = 600,
    max_bytes: int = 16 << 20,
    fsync: str = "always",
) -> Path:
    path.write_text(
        f"""
server: 127.0.0.1:{port}
asset: gb-crash
source: {{type: simulator, rate: max, seed: 1, spall_onset_day: null,
          max_revolutions: {revolutions}}}
framing: {{samples_per_rev: 1200, rpm: 1000}}
buffer: {{type: disk, path: {buffer}, max_bytes: {max_bytes}, fsync: {fsync}}}
connect_timeout_seconds: 600
"""
    )
    return path


def _agent(config: Path, log: Path) -> ChildProcess:
    return ChildProcess(agent_command("--log-level", "INFO", "--config", str(config)), log)


def _segments(buffer: Path) -> list[Path]:
    return sorted(buffer.glob("*.seg"))


def _record_size(buffer: Path) -> int:
    """One record's size on disk, from the first record header (all revolutions are alike)."""
    data = _segments(buffer)[0].read_bytes()
    (length,) = struct.unpack_from("<I", data, HEADER + 4)
    return RECORD_HEADER + length


def _intact(buffer: Path, size: int) -> tuple[int, int]:
    """(records, torn bytes) the segment files hold, by their sizes alone."""
    files = _segments(buffer)
    records = 0
    for path in files[:-1]:
        body = path.stat().st_size - HEADER
        assert body % size == 0, f"{path.name}: an earlier segment ends mid-record"
        records += body // size
    body = max(0, files[-1].stat().st_size - HEADER)
    return records + body // size, body % size


def _size(buffer: Path) -> int:
    return sum(p.stat().st_size for p in _segments(buffer))


def _wait_for_growth(buffer: Path, before: int, least: int) -> None:
    """Return once the buffer grew by ``least`` bytes: the agent is writing (bounded)."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        if _size(buffer) > before + least:
            return
        time.sleep(0.01)
    raise AssertionError("the agent wrote nothing")


def _corrupt(buffer: Path, size: int, mode: str, rng: random.Random) -> tuple[int, int]:
    """Damage the last segment; returns (intact records it destroyed, how many are reported).

    A torn record is counted but not reported (its number is given again); a
    record damaged in place is counted and reported as a gap.
    """
    last = _segments(buffer)[-1]
    data = bytearray(last.read_bytes())
    count = (len(data) - HEADER) // size
    if mode == "torn" and count >= 1:  # the last record cut short, as a write interrupted
        del data[HEADER + (count - 1) * size + rng.randrange(1, size) :]
        last.write_bytes(bytes(data))
        return 1, 0
    if mode == "scribble" and count >= 3:  # bytes of the last records' payloads overwritten
        hit = rng.randrange(1, 4)
        for k in range(count - hit, count):
            start = HEADER + k * size + RECORD_HEADER + rng.randrange(0, size - RECORD_HEADER - 8)
            data[start : start + 8] = bytes(rng.randrange(256) for _ in range(8))
        last.write_bytes(bytes(data))
        return hit, hit
    return 0, 0


def test_kill_9_the_agent_and_corrupt_its_buffer(tmp_path: Path) -> None:
    rng = random.Random(6)
    port, buffer = free_port(), tmp_path / "buffer"
    config = _config(tmp_path / "agent.yaml", port, buffer)
    size = 0
    expected_damaged = 0  # damaged records whose numbers the server must hear of
    previous_intact = previous_damaged = 0
    for index, mode in enumerate(ROUNDS):
        agent = _agent(config, tmp_path / f"agent-{index}.log")
        before = _size(buffer) if buffer.exists() else 0
        agent.start()
        try:
            _wait_for_growth(buffer, before, 20 * 4900)
            time.sleep(rng.uniform(0.0, 0.4))  # a random point of the writing
        finally:
            agent.kill9()
        if index:
            match = RECOVERED.search(agent.log_text())
            assert match, agent.log_text()[-2000:]
            assert int(match.group(1)) == previous_intact  # every intact record came back
            assert int(match.group(3)) == previous_damaged  # each damaged one counted
        size = size or _record_size(buffer)
        intact, torn = _intact(buffer, size)
        # One write() of a regular file is not split by SIGKILL: no torn tail of its own.
        assert torn == 0, f"round {index}: the kill left {torn} bytes of a partial record"
        destroyed, reported = _corrupt(buffer, size, mode, rng)
        previous_intact, previous_damaged = intact - destroyed, destroyed
        expected_damaged += reported

    state = tmp_path / "state.sqlite"
    server = load_server_config(
        None, {"grpc_listen": f"127.0.0.1:{port}", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    registry = CollectorRegistry()
    with ServerApp(server, registry=registry, host=PluginHost(autoload=False)):
        final = _agent(config, tmp_path / "agent-final.log")
        final.start()
        code = final.wait(WAIT * 2)
        if code is None:
            final.kill9()
        assert code == 0, final.log_text()[-2000:]
        match = RECOVERED.search(final.log_text())
        assert match and int(match.group(1)) == previous_intact
        assert int(match.group(3)) == previous_damaged
        reported = registry.get_sample_value(
            "gearwatch_frames_dropped_total", {"asset": "gb-crash", "reason": "buffer_damaged"}
        )
        # On a fast machine the rounds can fill the bounded buffer: its oldest
        # records are then dropped as a counted buffer_full gap, by design.
        full = registry.get_sample_value(
            "gearwatch_frames_dropped_total", {"asset": "gb-crash", "reason": "buffer_full"}
        )
    next_number, held, _ = buffer_position(buffer, "gb-crash")
    with SqliteStateStore(state) as store:
        record = store.load("gb-crash")
    assert record is not None and held == 0
    assert record.last_sequence == next_number - 1
    assert (reported or 0) == expected_damaged  # damaged in place: reported, once each
    # the rest applied once each
    assert record.revolutions + expected_damaged + int(full or 0) == next_number


DISK_BYTES = 8 << 20  # the buffer is configured for 64 MiB: only the disk can fill


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """An 8 MiB tmpfs mounted for the test (skipped where mounting is not allowed)."""
    folder = tmp_path / "disk"
    folder.mkdir()
    if shutil.which("mount") is None or (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs", str(folder)],
            capture_output=True,
            check=False,
        ).returncode
    ):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount)")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def _wait_for_log(agent: ChildProcess, text: str, after: int = 0) -> None:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        if text in agent.log_text()[after:]:
            return
        time.sleep(0.05)
    raise AssertionError(f"no {text!r} in the log: {agent.log_text()[-2000:]}")


def test_an_agent_on_a_full_disk_drops_the_oldest_and_restarts(
    tmp_path: Path, small_disk: Path
) -> None:
    port, buffer = free_port(), small_disk / "buffer"
    config = _config(
        tmp_path / "agent.yaml", port, buffer, revolutions=3000, max_bytes=64 << 20, fsync="batch"
    )
    for index in range(2):  # filled, killed; restarted on the full disk, filled again, killed
        agent = _agent(config, tmp_path / f"agent-{index}.log")
        agent.start()
        try:
            _wait_for_log(agent, "the disk is full")
            _wait_for_log(agent, "dropped the", after=agent.log_text().index("the disk is full"))
        finally:
            agent.kill9()
        if index:
            assert RECOVERED.search(agent.log_text()), agent.log_text()[-2000:]
        assert "Traceback" not in agent.log_text()

    state = tmp_path / "state.sqlite"
    server = load_server_config(
        None, {"grpc_listen": f"127.0.0.1:{port}", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    registry = CollectorRegistry()
    with ServerApp(server, registry=registry, host=PluginHost(autoload=False)):
        final = _agent(config, tmp_path / "agent-final.log")
        final.start()
        code = final.wait(WAIT * 2)
        if code is None:
            final.kill9()
        assert code == 0, final.log_text()[-2000:]
        full = registry.get_sample_value(
            "gearwatch_frames_dropped_total", {"asset": "gb-crash", "reason": "buffer_full"}
        )
    next_number, held, _ = buffer_position(buffer, "gb-crash")
    with SqliteStateStore(state) as store:
        record = store.load("gb-crash")
    assert record is not None and held == 0 and full
    # every number either applied once or counted as dropped
    assert record.revolutions + int(full) == next_number

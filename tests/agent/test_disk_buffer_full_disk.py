"""A full disk, not only a full buffer, makes the disk buffer drop its oldest revolutions.

Issue 13, item 8: on ENOSPC the agent crashed, and could not restart until
space was freed. These tests run on a real small filesystem, a 1 MiB tmpfs
mounted for each test and unmounted after it (skipped where mounting is not
allowed); the buffer's ``max_bytes`` is far above the filesystem's size, so
only the disk can be full.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from gearwatch.agent.disk_buffer import BUFFER_FULL, DiskBuffer, DiskBufferError, Gap

DISK_BYTES = 1 << 20
MAX_BYTES = 64 << 20  # the configured bound: 64 times the disk
SEGMENT = 64 << 10
RECORD = 4825  # a serialised revolution of 1200 samples


def _mount_tmpfs(folder: Path) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    folder.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES},mode=0700", "tmpfs", str(folder)],
        capture_output=True,
        check=False,
    )
    return done.returncode == 0


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MiB filesystem of its own (tmpfs), unmounted afterwards."""
    folder = tmp_path / "disk"
    if not _mount_tmpfs(folder):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount)")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def _payload(i: int) -> bytes:
    return f"{i:08d}".encode() * (RECORD // 8)


def _fill_rest(folder: Path) -> Path:
    """Another program fills whatever space is left (until ENOSPC)."""
    ballast = folder / "ballast"
    with open(ballast, "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(bytes(4096))
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return ballast


def _open(folder: Path) -> DiskBuffer:
    return DiskBuffer(folder, max_bytes=MAX_BYTES, segment_bytes=SEGMENT, owner="gb1")


def _everything(log: DiskBuffer) -> list[tuple[int, bytes]]:
    return log.read(0, most=10**9, max_bytes=1 << 40)


def test_a_full_disk_drops_the_oldest_as_a_counted_gap(
    disk: Path, caplog: pytest.LogCaptureFixture
) -> None:
    buffer = disk / "buffer"
    with caplog.at_level(logging.WARNING), _open(buffer) as log:
        assert f"bytes of disk for a buffer of max_bytes {MAX_BYTES}" in caplog.text
        for i in range(1000):  # 4.8 MB into a 1 MiB disk
            assert log.append(_payload(i)) == i
        kept = _everything(log)
        first = kept[0][0]
        assert [s for s, _ in kept] == list(range(first, 1000))  # the newest, contiguous
        assert all(p == _payload(s) for s, p in kept)
        assert log.gaps == [Gap(0, first - 1, BUFFER_FULL)] and log.dropped == first
        assert log.size_bytes <= DISK_BYTES and first < 1000 - 100  # most of the disk kept
    with _open(buffer) as log:  # and it all survives a restart, no partial record left
        assert log.recovery.damaged == 0
        assert log.gaps == [Gap(0, first - 1, BUFFER_FULL)]
        assert [s for s, _ in _everything(log)] == list(range(first, 1000))


_CRASHING_AGENT = """
import sys
from pathlib import Path
from gearwatch.agent.disk_buffer import DiskBuffer

buffer = Path(sys.argv[1])
log = DiskBuffer(buffer, max_bytes=64 << 20, segment_bytes=64 << 10, owner="gb1")
for i in range(100):
    log.append(f"{i:08d}".encode() * (4825 // 8))
log.sync()
with open(buffer.parent / "ballast", "wb", buffering=0) as fh:  # the disk fills up
    try:
        while True:
            fh.write(bytes(4096))
    except OSError:
        pass
print("full", flush=True)
sys.stdin.read()  # until killed
"""


def test_the_agent_restarts_on_a_full_disk(disk: Path) -> None:
    """An agent is killed -9 once the disk is full; the next one starts and makes room."""
    buffer = disk / "buffer"
    agent = subprocess.Popen(
        [sys.executable, "-c", _CRASHING_AGENT, str(buffer)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert agent.stdout is not None and agent.stdout.readline() == "full\n"
    finally:
        agent.kill()
        agent.wait()
    with _open(buffer) as log:  # recovery must write its metadata: there is no room
        assert log.recovery.records == 100
        assert log.append(_payload(100)) == 100  # room is made by dropping the oldest
        assert log.gaps and log.gaps[0].first == 0 and log.gaps[0].reason == BUFFER_FULL
        assert _everything(log)[-1] == (100, _payload(100))
    with _open(buffer) as log:
        assert _everything(log)[-1] == (100, _payload(100))
        assert log.gaps[0].first == 0


def test_a_disk_filled_by_another_program_costs_revolutions_not_the_agent(disk: Path) -> None:
    """Only what is the buffer's is dropped; a revolution that cannot fit is a counted gap."""
    buffer = disk / "buffer"
    with _open(buffer) as log:
        log.append(_payload(0))
        ballast = _fill_rest(disk)
        for i in range(1, 20):
            assert log.append(_payload(i)) == i  # never raises
        held = [s for s, _ in _everything(log)]
        assert len(held) <= 1 and log.dropped + len(held) == 20  # each number kept or counted
        lost = sorted({n for g in log.gaps for n in range(g.first, g.last + 1)})
        assert lost == sorted(set(range(20)) - set(held))
        assert {g.reason for g in log.gaps} == {BUFFER_FULL}
        ballast.unlink()  # the operator frees space: revolutions are kept again
        assert log.append(_payload(20)) == 20
        assert _everything(log)[-1] == (20, _payload(20))
    with _open(buffer) as log:
        assert sorted({n for g in log.gaps for n in range(g.first, g.last + 1)}) == lost
        assert _everything(log)[-1] == (20, _payload(20))


def test_a_revolution_that_fits_nowhere_is_a_gap_of_its_own(disk: Path) -> None:
    """An empty buffer, one page free: the metadata fits, a 3-page revolution does not."""
    buffer = disk / "buffer"
    big = _payload(0) * 2  # 9,650 bytes
    with _open(buffer) as log:
        spare = disk / "spare"
        spare.write_bytes(bytes(4096))
        ballast = _fill_rest(disk)
        spare.unlink()
        assert log.append(big) == 0 and log.append(big) == 1
        assert log.gaps == [Gap(0, 1, BUFFER_FULL)] and log.dropped == 2 and log.held == 0
        crashed = (buffer / "meta.json").read_bytes()  # what a kill -9 now would leave
        ballast.unlink()
    (buffer / "meta.json").write_bytes(crashed)
    with _open(buffer) as log:  # the gap was recorded, and the file is one a buffer writes
        assert log.gaps == [Gap(0, 1, BUFFER_FULL)] and log.next_sequence == 2
        assert log.recovery.damaged == 0


def test_acknowledged_records_are_dropped_first_and_never_counted(disk: Path) -> None:
    buffer = disk / "buffer"
    with _open(buffer) as log:
        for i in range(150):
            log.append(_payload(i))
        log.release(149)  # the server has them all
        _fill_rest(disk)
        assert log.append(_payload(150)) == 150
        assert log.gaps == [] and log.dropped == 0
        assert _everything(log) == [(150, _payload(150))]


def test_a_segment_deleted_to_free_space_is_reported_as_lost(tmp_path: Path) -> None:
    """The oldest segment deleted by hand, or by a crash on a full disk: its numbers are lost.

    They are reported as a ``buffer_full`` gap, not silently skipped.
    """
    with DiskBuffer(tmp_path, max_bytes=1 << 20, segment_bytes=8192, owner="gb1") as log:
        for i in range(40):
            log.append(_payload(i)[:1000])
        log.release(2)
    oldest = sorted(tmp_path.glob("*.seg"))[0]
    second = sorted(tmp_path.glob("*.seg"))[1]
    oldest.unlink()
    with DiskBuffer(tmp_path, max_bytes=1 << 20, segment_bytes=8192, owner="gb1") as log:
        assert log.gaps == [Gap(3, int(second.stem) - 1, BUFFER_FULL)]
        assert log.first_sequence == int(second.stem)


def test_a_new_buffer_on_a_full_disk_is_refused_with_a_reason(disk: Path) -> None:
    """Nothing to drop, and no room for the metadata: the operator must free space."""
    _fill_rest(disk)
    with pytest.raises(DiskBufferError, match=r"disk is full|No space left"):
        _open(disk / "buffer")

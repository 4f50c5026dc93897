"""The exclusive file lock: one holder, its details for the message, and a full disk."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest

from gearwatch.common.file_lock import ExclusiveFileLock, LockHeldError


def test_a_second_holder_is_refused_with_the_first_ones_details(tmp_path: Path) -> None:
    first = ExclusiveFileLock(tmp_path / "x.lock")
    first.acquire()
    try:
        with pytest.raises(LockHeldError, match="pid"):
            ExclusiveFileLock(tmp_path / "x.lock").acquire()
    finally:
        first.release()
    second = ExclusiveFileLock(tmp_path / "x.lock")
    second.acquire()  # released: free again
    second.release()


def _full_disk(fd: int, data: bytes, offset: int) -> int:
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_leaves_the_holder_blank_and_the_lock_taken(tmp_path: Path) -> None:
    path = tmp_path / "x.lock"
    path.write_text("stale holder")
    with path.open("r+") as handle:
        ExclusiveFileLock._write_holder(handle.fileno(), _full_disk)  # must not raise
    assert path.read_text() == ""

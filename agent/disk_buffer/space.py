"""The disk buffer and the disk under it: a full disk recognised, and told once, not per revolution.

A full disk is not an error for the buffer but a reason to drop its oldest
revolutions (`gearwatch.agent.disk_buffer`), and it may last hours, at 17
revolutions a second: `DiskFull` keeps the log to one line when it starts and
one when it ends. `check_room` warns at start when the disk cannot hold what
``max_bytes`` promises.
"""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

__all__ = ["DiskFull", "check_room", "is_disk_full"]

log = logging.getLogger("gearwatch.agent.disk_buffer")


def is_disk_full(exc: OSError) -> bool:
    """True for the errors of a full disk or an exhausted quota."""
    return exc.errno in (errno.ENOSPC, errno.EDQUOT)


def check_room(directory: Path, held_bytes: int, max_bytes: int, step_bytes: int) -> None:
    """Warn if the disk (its free space plus the buffer's own files) is below ``max_bytes``."""
    disk = os.statvfs(directory)
    room = disk.f_bavail * disk.f_frsize + held_bytes
    if room < max_bytes:
        log.warning(
            "%s: %d bytes of disk for a buffer of max_bytes %d: when the disk fills, the "
            "oldest revolutions are dropped %d bytes at a time",
            directory,
            room,
            max_bytes,
            step_bytes,
        )


class DiskFull:
    """One disk-full episode at a time: when it began, and what was dropped since."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.active = False
        self._dropped_before = 0

    def begin(self, dropped: int, held_bytes: int) -> None:
        """The disk is full (logged if this starts an episode); ``dropped`` so far."""
        if self.active:
            return
        log.warning(
            "%s: the disk is full (%d bytes buffered): dropping the oldest revolutions "
            "while it lasts",
            self.directory,
            held_bytes,
        )
        self.active = True
        self._dropped_before = dropped

    def dropped_already(self, dropped: int) -> bool:
        """True if this episode has dropped revolutions before (later drops log quietly)."""
        return self.active and dropped > self._dropped_before

    def end(self, dropped: int) -> None:
        """A revolution fitted without making room: the episode is over, summed up."""
        if not self.active:
            return
        self.active = False
        log.warning(
            "%s: the disk has room again; %d revolutions were dropped while it was full",
            self.directory,
            dropped - self._dropped_before,
        )

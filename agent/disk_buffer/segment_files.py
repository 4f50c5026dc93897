"""The disk buffer's open segment files: append, roll, delete, empty, read back.

`SegmentFiles` does the file work of `gearwatch.agent.disk_buffer.DiskBuffer`
and nothing else: which records to keep, number or drop is the buffer's
decision. Every operation either completes or leaves the files as they were
(a half-written record is cut off, a half-made segment removed), which is what
lets the buffer retry after making room on a full disk.
"""

from __future__ import annotations

import logging
import os
from bisect import bisect_right
from pathlib import Path

from gearwatch.agent.disk_buffer.record_format import (
    RECORD_OVERHEAD,
    SEGMENT_HEADER,
    SEGMENT_SUFFIX,
    Segment,
    fsync_directory,
    is_segment_name,
    parse_record,
    read_header_length,
    segment_name,
    write_all,
)

__all__ = ["SegmentFiles", "segment_files"]

log = logging.getLogger("gearwatch.agent.disk_buffer")


def segment_files(directory: Path) -> list[Path]:
    """The segment files in ``directory``, oldest first (other ``.seg`` names are logged)."""
    files = []
    for path in directory.glob("*" + SEGMENT_SUFFIX):
        if is_segment_name(path):
            files.append(path)
        else:
            log.warning("%s: not a segment name, ignored", path)
    return sorted(files, key=lambda p: int(p.stem))


class SegmentFiles:
    """The segments of one buffer folder, the last one open for appends.

    Parameters
    ----------
    directory : Path
        The buffer's folder.
    flush : bool
        fsync new segments and renames (False for ``fsync: never``).
    """

    def __init__(self, directory: Path, *, flush: bool) -> None:
        self.directory = directory
        self.flush = flush
        self.segments: list[Segment] = []
        self._fds: dict[Path, int] = {}
        self._active_fd = -1

    @property
    def active(self) -> Segment:
        """The segment appends go to."""
        return self.segments[-1]

    @property
    def size_bytes(self) -> int:
        """Bytes the segment files take."""
        return sum(s.size for s in self.segments)

    def adopt(self, segments: list[Segment]) -> None:
        """Take the segments recovery found; the last is opened for appends."""
        self.segments = segments
        if segments:
            self._active_fd = os.open(self.active.path, os.O_RDWR | os.O_APPEND)
            self._fds[self.active.path] = self._active_fd

    def roll(self, first: int) -> None:
        """Start a new active segment whose first record is numbered ``first``.

        A segment that cannot be made whole (a full disk) is removed again and
        the error raised: the previous segment stays the active one.
        """
        path = self.directory / segment_name(first)
        fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_TRUNC, 0o640)
        try:
            write_all(fd, SEGMENT_HEADER)
            if self.flush:
                os.fsync(fd)
                fsync_directory(self.directory)
        except OSError:
            os.close(fd)
            path.unlink(missing_ok=True)  # a half-made segment must not take the room
            raise
        self.segments.append(Segment(first, path, len(SEGMENT_HEADER)))
        self._fds[path] = fd
        self._active_fd = fd

    def write(self, record: bytes) -> None:
        """Append ``record`` to the active segment; on an error nothing of it stays."""
        active = self.active
        try:
            write_all(self._active_fd, record)
        except OSError:
            os.ftruncate(self._active_fd, active.size)  # frees, needs no room
            raise
        active.offsets.append(active.size)
        active.size += len(record)

    def skip(self) -> None:
        """Give the next number no record (it became a gap) in the active segment."""
        self.active.offsets.append(-1)

    def sync(self) -> None:
        """Force the active segment to the disk."""
        os.fsync(self._active_fd)

    def delete(self, segment: Segment) -> None:
        """Close and delete ``segment``."""
        fd = self._fds.pop(segment.path, None)
        if fd is not None:
            os.close(fd)
        segment.path.unlink(missing_ok=True)
        self.segments.remove(segment)

    def empty_active(self, first: int) -> None:
        """Cut the active segment to its header and rename it after ``first``.

        Both free room or take none, so this works on a disk with no byte
        left, when a new segment could not be created. A crash between the
        two leaves an empty segment under its old name, which recovery reads
        as records lost.
        """
        active = self.active
        os.ftruncate(self._active_fd, len(SEGMENT_HEADER))
        path = self.directory / segment_name(first)
        os.rename(active.path, path)
        if self.flush:
            fsync_directory(self.directory)
        self._fds[path] = self._fds.pop(active.path)
        self.segments[-1] = Segment(first, path, len(SEGMENT_HEADER))

    def index(self, sequence: int) -> int:
        """Index of the segment that holds (or would hold) record ``sequence``."""
        return max(0, bisect_right([s.first for s in self.segments], sequence) - 1)

    def read_one(self, segment: Segment, sequence: int) -> bytes | None:
        """Record ``sequence``'s payload, or None if its checksum fails now (then marked -1).

        The caller checks ``segment.offsets`` first: a number known to hold no
        record is not read.
        """
        position = segment.offsets[sequence - segment.first]
        fd = self._fds.get(segment.path)
        if fd is None:
            fd = self._fds[segment.path] = os.open(segment.path, os.O_RDONLY)
        header = os.pread(fd, RECORD_OVERHEAD, position)
        data = header + os.pread(fd, read_header_length(header), position + RECORD_OVERHEAD)
        parsed = parse_record(data, 0)
        if parsed is None or parsed[0] != sequence:
            segment.offsets[sequence - segment.first] = -1
            return None
        return data[RECORD_OVERHEAD:]

    def count(self, lo: int, hi: int) -> int:
        """Intact records numbered ``lo`` to ``hi`` inclusive."""
        total = 0
        for segment in self.segments:
            a, b = max(lo, segment.first), min(hi, segment.end - 1)
            if a <= b:
                window = segment.offsets[a - segment.first : b - segment.first + 1]
                total += len(window) - window.count(-1)
        return total

    def close(self) -> None:
        """Close every file; idempotent."""
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
        self._active_fd = -1

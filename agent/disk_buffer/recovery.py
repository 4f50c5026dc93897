"""Reading a disk buffer back after a crash: every intact record kept, the damage counted.

`recover` reads the segment files oldest first, with `scan_segment`, and
turns what it finds into the buffer's segments and a count of damaged
records; damaged numbers that may have been sent become ``buffer_damaged``
gaps in the metadata. The last segment is cut after its last intact record,
so new records follow valid ones. How torn and damaged records differ:
`gearwatch.agent.disk_buffer`.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from gearwatch.agent.disk_buffer.meta import BUFFER_FULL, Meta, note_damage, note_lost
from gearwatch.agent.disk_buffer.record_format import SEGMENT_HEADER, Scan, Segment, scan_segment

__all__ = ["Recovered", "Recovery", "recover"]

log = logging.getLogger("gearwatch.agent.disk_buffer")


@dataclass(frozen=True)
class Recovery:
    """What opening the buffer found.

    Attributes
    ----------
    records : int
        Intact records kept (acknowledged ones included, until their segment goes).
    pending : int
        Of those, the ones not known to be acknowledged.
    damaged : int
        Records found damaged and skipped (a torn tail counts one).
    torn_bytes : int
        Bytes cut off the end of the last segment.
    segments : int
        Segment files read.
    """

    records: int
    pending: int
    damaged: int
    torn_bytes: int
    segments: int


@dataclass(frozen=True)
class Recovered:
    """The segments as found, the damaged records counted, and the bytes cut off the tail."""

    segments: list[Segment]
    damaged: int
    torn_bytes: int


def _damage(directory: Path, meta: Meta, lo: int, hi: int) -> int:
    fresh = note_damage(meta, lo, hi)
    for a, b in fresh:
        log.warning("%s: records %d to %d damaged on disk", directory, a, b)
    return sum(b - a + 1 for a, b in fresh)


def _load(path: Path) -> tuple[Segment, Scan]:
    data = path.read_bytes()
    if data and not data.startswith(SEGMENT_HEADER):
        log.warning("%s: unexpected segment header; reading its records anyway", path)
    scan = scan_segment(data, int(path.stem))
    return Segment(int(path.stem), path, len(data), scan.offsets), scan


def _cut_tail(directory: Path, meta: Meta, segment: Segment, scan: Scan) -> tuple[int, int]:
    """Truncate the last segment after its last intact record: (bytes cut, records damaged).

    A torn record (the start of one never finished) gets its number given
    again: no complete copy of it was ever handed out. Complete records
    damaged in place keep their numbers, reported as a gap, since they may
    have been sent; how many is the larger of the record starts found in the
    bytes and what the metadata knows was appended.
    """
    cut = max(0, segment.size - scan.valid_end)
    known = meta.next - segment.end
    torn = bool(cut) and scan.torn and known <= 0
    lost = 1 if torn else max(known, scan.tail_records, 1) if cut else 0
    if lost and not torn:
        lo = segment.end
        segment.offsets.extend([-1] * lost)
        lost = _damage(directory, meta, lo, segment.end - 1)
    if segment.size < len(SEGMENT_HEADER):
        log.warning("%s: segment header torn as it was created: rewritten", segment.path)
    elif cut:
        log.warning(
            "%s: %d bytes after the last intact record cut off (%s)",
            segment.path,
            cut,
            "a torn write" if torn else f"{lost} damaged records",
        )
    with open(segment.path, "r+b") as fh:
        if segment.size < len(SEGMENT_HEADER):
            fh.seek(0)
            fh.write(SEGMENT_HEADER)
        fh.truncate(scan.valid_end)
        fh.flush()
        os.fsync(fh.fileno())
    segment.size = scan.valid_end
    return cut, lost


def _missing_below(directory: Path, meta: Meta, first: int) -> None:
    """Numbers below the oldest segment neither acknowledged nor in a gap: ``buffer_full``.

    A buffer records a dropped segment's gap before deleting it, and the
    acknowledged position before deleting acknowledged ones; only a crash on
    a full disk between a deletion and the metadata write after it, or an
    operator deleting the oldest segment by hand to free space, leaves such
    numbers, and either way their records are gone.
    """
    for a, b in note_lost(meta, meta.acked + 1, first - 1, BUFFER_FULL):
        log.warning(
            "%s: records %d to %d missing below the oldest segment (deleted to free space): "
            "reported as lost",
            directory,
            a,
            b,
        )


def recover(directory: Path, files: list[Path], meta: Meta) -> Recovered:
    """Read ``files`` (the segments, oldest first); updates ``meta.next`` and its gaps."""
    segments: list[Segment] = []
    expected: int | None = None
    damaged = torn_bytes = 0
    for index, path in enumerate(files):
        segment, scan = _load(path)
        if expected is not None and segment.first > expected:
            # Garbage at the end of the previous segment: this one's first
            # number tells how many records it held.
            damaged += _damage(directory, meta, expected, segment.first - 1)
        for lo, hi in scan.holes:
            damaged += _damage(directory, meta, lo, hi)
        if index == len(files) - 1 and (
            scan.valid_end < segment.size or segment.size < len(SEGMENT_HEADER)
        ):
            torn_bytes, lost = _cut_tail(directory, meta, segment, scan)
            damaged += lost
        expected = segment.end
        segments.append(segment)
    if expected is not None and meta.next > expected:  # records lost without a trace
        damaged += _damage(directory, meta, expected, meta.next - 1)
    if segments:
        _missing_below(directory, meta, segments[0].first)
    meta.next = max(meta.next, expected or 0)
    return Recovered(segments, damaged, torn_bytes)

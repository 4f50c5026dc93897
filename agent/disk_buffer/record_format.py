"""The disk buffer's bytes: segment header, checksummed records, and the scan that finds them.

A segment starts with an 8-byte header (``GWSEG`` and a format version) and
holds records back to back, each::

    magic "GWr1" (4) | length (u32) | sequence (u64) | CRC-32 (u32) | payload (length bytes)

all little-endian, the CRC-32 taken over length, sequence and payload. The
magic lets recovery find the next record after a damaged one.

Pure functions over ``bytes``, so the format can be read (and tested) without
a buffer around it. `gearwatch.agent.disk_buffer` says what recovery does
with what `scan_segment` finds.
"""

from __future__ import annotations

import os
import struct
import zlib
from array import array
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "MAGIC",
    "RECORD_OVERHEAD",
    "SEGMENT_HEADER",
    "SEGMENT_SUFFIX",
    "Scan",
    "Segment",
    "encode_record",
    "fsync_directory",
    "is_segment_name",
    "parse_record",
    "read_header_length",
    "scan_segment",
    "segment_name",
    "write_all",
]

SEGMENT_HEADER = b"GWSEG\x00\x00\x01"
"""The first 8 bytes of every segment: a name and the format version 1."""

MAGIC = b"GWr1"
"""The first 4 bytes of every record; recovery looks for it after a damaged record."""

SEGMENT_SUFFIX = ".seg"

_RECORD = struct.Struct("<4sIQI")  # magic, payload length, sequence, CRC-32
_CRC_FIELDS = struct.Struct("<IQ")
_NAME_DIGITS = 20

RECORD_OVERHEAD = _RECORD.size
"""Bytes a record takes on disk beyond its payload (20)."""


def _crc(length: int, sequence: int, payload: bytes | memoryview) -> int:
    return zlib.crc32(payload, zlib.crc32(_CRC_FIELDS.pack(length, sequence)))


def encode_record(sequence: int, payload: bytes) -> bytes:
    """One record: header (with the CRC-32 of length, sequence and payload), then the payload."""
    return _RECORD.pack(MAGIC, len(payload), sequence, _crc(len(payload), sequence, payload)) + (
        payload
    )


def read_header_length(header: bytes) -> int:
    """The payload length a record header states (0 if ``header`` is too short)."""
    return int(_RECORD.unpack(header)[1]) if len(header) == _RECORD.size else 0


def parse_record(data: bytes | memoryview, pos: int) -> tuple[int, int] | None:
    """``(sequence, record size)`` of an intact record at ``pos`` in ``data``, else None."""
    end = pos + _RECORD.size
    if end > len(data):
        return None
    magic, length, sequence, crc = _RECORD.unpack_from(data, pos)
    if magic != MAGIC or end + length > len(data):
        return None
    if _crc(length, sequence, data[end : end + length]) != crc:
        return None
    return int(sequence), _RECORD.size + int(length)


@dataclass
class Segment:
    """One segment file: its first record number and each record's offset (-1: damaged)."""

    first: int
    path: Path
    size: int
    offsets: array[int] = field(default_factory=lambda: array("q"))

    @property
    def end(self) -> int:
        """One past the last record number the segment accounts for."""
        return self.first + len(self.offsets)


@dataclass
class Scan:
    """What one segment's bytes hold.

    Attributes
    ----------
    offsets : array of int
        File offset of record ``first + i``, -1 for a number whose record is damaged.
    damaged : int
        Damaged records between intact ones (counted from the numbers they left out).
    holes : list of (int, int)
        Those numbers, as inclusive ranges.
    valid_end : int
        Offset just past the last intact record (the header's end if none).
    torn : bool
        The bytes after ``valid_end`` are the start of one record never finished.
    tail_records : int
        Otherwise, the damaged complete records after ``valid_end`` (from the
        magic numbers found there, at least one if any byte is left).
    """

    offsets: array[int]
    damaged: int
    holes: list[tuple[int, int]]
    valid_end: int
    torn: bool
    tail_records: int


def _next_record(data: bytes, pos: int) -> int:
    """Offset of the next intact record after ``pos``, or -1."""
    found = data.find(MAGIC, pos + 1)
    while found != -1 and parse_record(data, found) is None:
        found = data.find(MAGIC, found + 1)
    return found


def scan_segment(data: bytes, first: int) -> Scan:
    """Find the intact records of a segment whose first record is numbered ``first``."""
    offsets: array[int] = array("q")
    holes: list[tuple[int, int]] = []
    damaged = 0
    expected = first
    pos = valid_end = len(SEGMENT_HEADER)
    while pos < len(data):
        parsed = parse_record(data, pos)
        if parsed is None or parsed[0] < expected:
            pos = _next_record(data, pos)
            if pos == -1:
                break
            continue
        sequence, size = parsed
        if sequence > expected:
            holes.append((expected, sequence - 1))
            damaged += sequence - expected
            offsets.extend([-1] * (sequence - expected))
        offsets.append(pos)
        expected = sequence + 1
        pos += size
        valid_end = pos
    garbage = memoryview(data)[valid_end:]
    torn = _is_torn(garbage)
    tail = 0 if not len(garbage) or torn else max(1, bytes(garbage).count(MAGIC))
    return Scan(offsets, damaged, holes, valid_end, torn, tail)


def _is_torn(garbage: memoryview) -> bool:
    """True if ``garbage`` is the start of a single record that was never finished."""
    if not len(garbage):
        return False
    if len(garbage) < _RECORD.size:
        return MAGIC.startswith(bytes(garbage[: len(MAGIC)]))
    magic, length, _, _ = _RECORD.unpack_from(garbage, 0)
    return bool(magic == MAGIC and _RECORD.size + length > len(garbage))


def segment_name(first: int) -> str:
    """The file name of the segment whose first record is numbered ``first``."""
    return f"{first:0{_NAME_DIGITS}d}{SEGMENT_SUFFIX}"


def is_segment_name(path: Path) -> bool:
    """True for a name `segment_name` makes."""
    return path.suffix == SEGMENT_SUFFIX and len(path.stem) == _NAME_DIGITS and path.stem.isdigit()


def fsync_directory(path: Path) -> None:
    """Make a file's creation, renaming or removal in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_all(fd: int, data: bytes) -> None:
    """``os.write`` until every byte is written (a regular file may take fewer at once)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]

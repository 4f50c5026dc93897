"""The disk buffer's metadata file and lock: owner, numbering offset, acknowledged position, gaps.

``meta.json`` is small and replaced atomically (written to ``meta.json.tmp``,
then renamed), so a crash leaves either the old or the new version, never a
mix. It is fsynced when it carries what must not be lost (the offset, the
gaps); the acknowledged position and the next number may lag (see
`gearwatch.agent.disk_buffer`).

It carries a CRC-32 of its content (``crc32``, over the other fields in a
canonical JSON form), like every record does: the file decides which records
are acknowledged and how they are numbered on the wire, so a damaged one read
as valid loses revolutions without a word (an ``acked`` raised from 199 to 799
made an agent send nothing and exit 0). A file whose checksum or invariants
fail is refused with its path named and nothing in the folder changed; the
operator moves the folder away (keeping it for inspection) and the agent
starts an empty buffer. Format 1 files (before the checksum) are still read,
once, with a warning, if their invariants hold, and rewritten as format 2.
"""

from __future__ import annotations

import json
import logging
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gearwatch.agent.disk_buffer.record_format import fsync_directory
from gearwatch.common.file_lock import ExclusiveFileLock, LockHeldError

__all__ = [
    "BUFFER_DAMAGED",
    "BUFFER_FULL",
    "DiskBufferError",
    "Gap",
    "Meta",
    "add_gap",
    "lock_directory",
    "note_damage",
    "note_lost",
    "read_meta",
    "write_meta",
]

BUFFER_FULL = "buffer_full"
"""`Gap` reason: the oldest records were deleted to make room."""

BUFFER_DAMAGED = "buffer_damaged"
"""`Gap` reason: records found damaged on disk."""

_REASONS = (BUFFER_FULL, BUFFER_DAMAGED)

log = logging.getLogger("gearwatch.agent.disk_buffer")

_NAME = "meta.json"
_FORMAT = 2
_UNCHECKED_FORMAT = 1  # before the checksum: read once, then rewritten as _FORMAT
_REFUSED = (
    "nothing in the folder was changed. Move the folder away (keep it to inspect) and "
    "restart the agent: it starts an empty buffer numbered after what the server has; the "
    "revolutions left in the old folder are not sent"
)


class DiskBufferError(Exception):
    """The buffer directory cannot be used; the message names it and says why."""


@dataclass(frozen=True)
class Gap:
    """Consecutive sequence numbers whose records are gone, ``first`` to ``last`` inclusive."""

    first: int
    last: int
    reason: str


@dataclass
class Meta:
    """What ``meta.json`` holds.

    ``offset`` is None until the agent first hears from a server; ``acked`` is
    -1 until something is acknowledged; ``next`` is a lower bound of the next
    record number (recovery takes the larger of it and what the segments show).
    """

    owner: str
    offset: int | None = None
    acked: int = -1
    next: int = 0
    gaps: list[Gap] = field(default_factory=list)


def add_gap(meta: Meta, gap: Gap) -> None:
    """Add ``gap``, merged into the last one if they touch and share a reason."""
    gaps = meta.gaps
    if gaps and gaps[-1].reason == gap.reason and gaps[-1].last + 1 >= gap.first:
        previous = gaps.pop()
        gap = Gap(previous.first, max(previous.last, gap.last), gap.reason)
    gaps.append(gap)


def _uncovered(lo: int, hi: int, gaps: list[Gap]) -> list[tuple[int, int]]:
    """The parts of ``lo..hi`` no gap covers."""
    parts = [(lo, hi)] if lo <= hi else []
    for gap in gaps:
        parts = [
            piece
            for a, b in parts
            for piece in ((a, min(b, gap.first - 1)), (max(a, gap.last + 1), b))
            if piece[0] <= piece[1]
        ]
    return parts


def note_damage(meta: Meta, lo: int, hi: int) -> list[tuple[int, int]]:
    """Make damaged numbers ``lo..hi`` a ``buffer_damaged`` gap; returns the new ranges.

    Numbers already acknowledged, or in a gap not yet settled (damage left in
    place is found again at every start), are not news and are left out.
    """
    return note_lost(meta, lo, hi, BUFFER_DAMAGED)


def note_lost(meta: Meta, lo: int, hi: int, reason: str) -> list[tuple[int, int]]:
    """Make the numbers of ``lo..hi`` not acknowledged nor in a gap a gap of ``reason``."""
    fresh = _uncovered(max(lo, meta.acked + 1), hi, meta.gaps)
    for a, b in fresh:
        add_gap(meta, Gap(a, b, reason))
    return fresh


def lock_directory(directory: Path) -> ExclusiveFileLock:
    """Create ``directory`` if needed and take its lock; the caller releases it."""
    lock = ExclusiveFileLock(directory / "lock")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        lock.acquire()
    except LockHeldError as exc:
        raise DiskBufferError(
            f"{directory}: the buffer is in use by another agent process ({exc.holder})"
        ) from None
    except OSError as exc:
        raise DiskBufferError(f"{directory}: cannot open the buffer: {exc}") from exc
    return lock


def _checksum(fields: dict[str, Any]) -> str:
    """CRC-32 (8 hex digits) of ``fields`` in canonical JSON: sorted keys, no spaces."""
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return f"{zlib.crc32(text.encode('ascii')):08x}"


def _integer(value: Any, what: str) -> int:
    """``value`` if it is a JSON integer (not a bool, not a float), else ValueError."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{what} is {value!r}, expected an integer")
    return value


def _gap(item: Any) -> Gap:
    if not (isinstance(item, list) and len(item) == 3 and item[2] in _REASONS):
        raise ValueError(f"gap {item!r} is not [first, last, reason]")
    return Gap(_integer(item[0], "a gap's first"), _integer(item[1], "a gap's last"), item[2])


def _check(meta: Meta) -> None:
    """Refuse what no buffer ever writes: an ack beyond the records, wire numbers below 0.

    `DiskBuffer.release` keeps ``acked`` below ``next``; the offset fixed at
    the first Welcome gives the oldest number not acknowledged a wire sequence
    of 0 or more, and both only grow; a gap holds numbers the buffer gave. A
    file breaking one of these was not written by a buffer, checksum or not.
    """
    if not -1 <= meta.acked < max(meta.next, 0):
        raise ValueError(f"acked {meta.acked} is not below next {meta.next}")
    if meta.offset is not None and meta.offset + meta.acked + 1 < 0:
        raise ValueError(
            f"offset {meta.offset} gives record {meta.acked + 1} a negative sequence number"
        )
    for gap in meta.gaps:
        if not 0 <= gap.first <= gap.last < meta.next:
            raise ValueError(f"gap {gap.first}..{gap.last} outside the numbers 0..{meta.next - 1}")


def _decode(data: Any, owner: str) -> Meta:
    """The `Meta` in parsed JSON ``data``; ValueError says what is wrong with it."""
    found = data.get("format") if isinstance(data, dict) else type(data).__name__
    if not isinstance(data, dict) or found not in (_FORMAT, _UNCHECKED_FORMAT):
        raise ValueError(f"format {found!r}, expected {_FORMAT}")
    fields = {k: v for k, v in data.items() if k != "crc32"}
    if found == _FORMAT and data.get("crc32") != _checksum(fields):
        raise ValueError(
            f"checksum {data.get('crc32')!r} does not match its content ({_checksum(fields)}): "
            "damaged or edited"
        )
    stated_owner = data.get("owner", owner)
    if not isinstance(stated_owner, str):
        raise ValueError(f"owner is {stated_owner!r}, expected a string")
    offset = data.get("offset")
    gaps = data.get("gaps", [])
    if not isinstance(gaps, list):
        raise ValueError(f"gaps is {gaps!r}, expected a list")
    meta = Meta(
        owner=stated_owner,
        offset=None if offset is None else _integer(offset, "offset"),
        acked=_integer(data.get("acked", -1), "acked"),
        next=_integer(data.get("next", 0), "next"),
        gaps=[_gap(item) for item in gaps],
    )
    _check(meta)
    return meta


def read_meta(directory: Path, owner: str, *, has_segments: bool) -> Meta:
    """The metadata of the buffer in ``directory`` (a fresh one if the buffer is new).

    Raises
    ------
    DiskBufferError
        If the file is unreadable, of another format, of another owner, or
        missing while segments exist: their numbering could not be trusted.
        Nothing in the folder is changed then.
    """
    path = directory / _NAME
    if not path.exists():
        if has_segments:
            raise DiskBufferError(
                f"{path}: missing, but the buffer holds segments whose numbering cannot be "
                "trusted without it; move the folder away to start an empty buffer"
            )
        return Meta(owner)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        meta = _decode(data, owner)
    except (OSError, ValueError, TypeError) as exc:
        raise DiskBufferError(f"{path}: unreadable buffer metadata ({exc}); {_REFUSED}") from exc
    if data.get("format") == _UNCHECKED_FORMAT:
        log.warning("%s: format %d without a checksum: read, rewritten", path, _UNCHECKED_FORMAT)
    if meta.owner != owner:
        raise DiskBufferError(
            f"{directory}: the buffer holds revolutions of {meta.owner!r}, not {owner!r}"
        )
    (directory / (_NAME + ".tmp")).unlink(missing_ok=True)
    return meta


def write_meta(directory: Path, meta: Meta, *, durable: bool) -> None:
    """Replace ``meta.json`` atomically; ``durable`` fsyncs the file and the folder."""
    data: dict[str, Any] = {
        "format": _FORMAT,
        "owner": meta.owner,
        "offset": meta.offset,
        "acked": meta.acked,
        "next": meta.next,
        "gaps": [[g.first, g.last, g.reason] for g in meta.gaps],
    }
    data["crc32"] = _checksum(data)
    tmp = directory / (_NAME + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, separators=(",", ":"))
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.replace(tmp, directory / _NAME)
    except OSError:
        tmp.unlink(missing_ok=True)  # on a full disk, a half-written copy takes the room
        raise
    if durable:
        fsync_directory(directory)

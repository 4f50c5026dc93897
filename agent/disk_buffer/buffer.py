"""The agent's unacknowledged revolutions on disk: an append-only log of checksummed records.

A revolution stays in the buffer until the server acknowledges it, so the
buffer must outlive the agent: a crash, a power cut or a reboot in the middle
of a network outage must not lose what the server has not committed. The log
is a directory of segment files, oldest first, and one small metadata file::

    BUFFER/
      lock                          held (flock) while an agent uses the buffer
      meta.json                     owner, numbering offset, ack position, gaps
      00000000000000000000.seg      records 0, 1, 2, ... (the name is the first)
      00000000000000004096.seg      ...

Segments hold checksummed records back to back (`record_format` has the
bytes); the metadata file carries a checksum of its own (`meta`).

Recovery (on open) reads every segment: each intact record is kept, each
damaged one is counted and skipped. The damage a crash can leave is a *torn
tail*: the last record of the last segment only partly written. It is cut off
and its number given to the next record, since no complete copy of it was ever
handed out. Records damaged in place (a bad sector, a scribbled byte) are
counted too, and the numbers they held are reported as a `Gap` of reason
``buffer_damaged``, so the server can count them as lost.

Full buffer: the log is bounded by ``max_bytes``. When a record does not fit,
the oldest segment is deleted (about a sixteenth of the buffer at a time, at
most 16 MiB) and its records not yet acknowledged become a `Gap` of reason
``buffer_full``, logged here and reported to the server, which counts it in
``gearwatch_frames_dropped_total``. A live sensor cannot be paused, so when the
outage outlasts the buffer the oldest revolutions give way to the newest. The
same holds when the *disk* fills before ``max_bytes`` (ENOSPC, EDQUOT, another
program's files): the oldest segment goes, the last one is emptied in place if
it is the only one, and a revolution that fits nowhere becomes a gap itself;
the agent never stops for a full disk, and restarts on one.

Durability, `FsyncPolicy`:

``always``
    fsync after every record: nothing appended is lost even in a power cut,
    at the cost of a disk flush per revolution (see the figures in
    docs/delivery.md).
``batch`` (the default)
    fsync before each batch leaves for the server (`sync`), so whatever the
    server may have seen is on the disk, and at least every
    `BATCH_SYNC_SECONDS` while revolutions pile up unsent (an outage); a power
    cut can lose at most the last second of revolutions. A killed process
    loses nothing (the data is in the kernel's page cache).
``never``
    the operating system writes when it likes. A killed process still loses
    nothing; a power cut can lose the last seconds and leave a torn tail.

The metadata file is replaced atomically (write, fsync, rename), and fsynced
whenever it carries something that must not be lost: the numbering offset and
the gaps. The acknowledged position in it may lag behind (a lagging one only
makes the agent resend what the server then recognises as committed).

A `DiskBuffer` is not thread-safe: the agent's send buffer serialises calls.
"""

from __future__ import annotations

import enum
import logging
import time
from pathlib import Path

from gearwatch.agent.disk_buffer.meta import (
    BUFFER_DAMAGED,
    BUFFER_FULL,
    DiskBufferError,
    Gap,
    add_gap,
    lock_directory,
    note_damage,
    read_meta,
    write_meta,
)
from gearwatch.agent.disk_buffer.record_format import (
    RECORD_OVERHEAD,
    SEGMENT_HEADER,
    Segment,
    encode_record,
)
from gearwatch.agent.disk_buffer.recovery import Recovery, recover
from gearwatch.agent.disk_buffer.segment_files import SegmentFiles, segment_files
from gearwatch.agent.disk_buffer.space import DiskFull, check_room, is_disk_full

__all__ = [
    "BATCH_SYNC_SECONDS",
    "BUFFER_DAMAGED",
    "BUFFER_FULL",
    "MAX_SEGMENT_BYTES",
    "RECORD_OVERHEAD",
    "DiskBuffer",
    "DiskBufferError",
    "FsyncPolicy",
    "Gap",
    "Recovery",
]

log = logging.getLogger(__name__)

MAX_SEGMENT_BYTES = 16 * 1024 * 1024
"""Largest segment by default: recovery reads one segment into memory at a time."""

_META_INTERVAL = 0.5  # seconds between lazy writes of the acknowledged position

BATCH_SYNC_SECONDS = 1.0
"""With ``fsync: batch``, the longest appended records wait for an fsync when no batch leaves."""


class FsyncPolicy(enum.StrEnum):
    """When appended records are forced to the disk (see the module docstring)."""

    ALWAYS = "always"
    BATCH = "batch"
    NEVER = "never"


class DiskBuffer:
    """A bounded, crash-safe log of records numbered 0, 1, 2, ... (the module docstring).

    Parameters
    ----------
    directory : str or Path
        The buffer's folder, created if missing. One agent at a time: a second
        one opening it gets `DiskBufferError`.
    max_bytes : int
        Bound on the segment files' total size; past it the oldest segment goes.
    fsync : FsyncPolicy or str
        ``always``, ``batch`` or ``never``.
    segment_bytes : int or None
        Segment size; default ``max_bytes / 16`` capped at `MAX_SEGMENT_BYTES`.
        At most ``max_bytes / 2``, so a full buffer always keeps half its data.
    owner : str
        Recorded on creation and checked on every open (the agent passes its
        asset id), so a buffer is never replayed as another asset's.

    Raises
    ------
    DiskBufferError
        If the folder is in use, belongs to another owner, or its metadata is
        unreadable (its records are then left untouched).
    ValueError
        If the sizes are inconsistent.

    Examples
    --------
    >>> import tempfile
    >>> folder = tempfile.mkdtemp()
    >>> log = DiskBuffer(folder, max_bytes=1 << 20)
    >>> log.append(b"one"), log.append(b"two")
    (0, 1)
    >>> log.read(0, most=10, max_bytes=1 << 20)
    [(0, b'one'), (1, b'two')]
    >>> log.release(0)
    >>> log.close()
    >>> log = DiskBuffer(folder, max_bytes=1 << 20)
    >>> log.recovery.records, log.recovery.pending, log.next_sequence
    (2, 1, 2)
    >>> log.close()
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        max_bytes: int,
        fsync: FsyncPolicy | str = FsyncPolicy.BATCH,
        segment_bytes: int | None = None,
        owner: str = "",
    ) -> None:
        self.directory = Path(directory)
        self.max_bytes = int(max_bytes)
        self.fsync = FsyncPolicy(fsync)
        default_segment = min(MAX_SEGMENT_BYTES, self.max_bytes // 16)
        self.segment_bytes = int(segment_bytes if segment_bytes is not None else default_segment)
        if not 0 < 2 * self.segment_bytes <= self.max_bytes:
            raise ValueError(
                f"need 0 < 2 * segment_bytes <= max_bytes, got {self.segment_bytes} "
                f"and {self.max_bytes}"
            )
        if self.segment_bytes < len(SEGMENT_HEADER) + RECORD_OVERHEAD + 1:
            raise ValueError(f"segment_bytes {self.segment_bytes} cannot hold a record")
        self.owner = owner
        self._files = SegmentFiles(self.directory, flush=self.fsync is not FsyncPolicy.NEVER)
        self._dirty = False
        self._synced_at = time.monotonic()
        self._meta_written = 0.0
        self._meta_stale = False  # a write failed on a full disk: the next one is forced
        self._disk_full = DiskFull(self.directory)
        self.dropped = 0
        """Records deleted unacknowledged to make room (over this object's life)."""
        self.damaged = 0
        """Records found damaged, on opening or later on reading."""
        self._lock = lock_directory(self.directory)
        try:
            files = segment_files(self.directory)
            self._meta = read_meta(self.directory, owner, has_segments=bool(files))
            self.recovery = self._recover(files)
        except BaseException:
            self.close()
            raise

    # -- opening -------------------------------------------------------------------

    def _recover(self, files: list[Path]) -> Recovery:
        """Read every segment back (`recovery.recover`), then open for appends."""
        found = recover(self.directory, files, self._meta)
        self._files.adopt(found.segments)
        self.damaged = found.damaged
        records = sum(self.count(s.first, s.end - 1) for s in self._segments)
        recovery = Recovery(records, self.held, found.damaged, found.torn_bytes, len(files))
        written = self._store_meta(durable=True)  # on a full disk, drops the oldest first
        if not self._segments:
            if not written:  # the metadata comes before the first segment: see read_meta
                raise DiskBufferError(
                    f"{self.directory}: the disk is full and the buffer holds nothing to drop: "
                    "free some space on it"
                )
            self._roll()
        check_room(self.directory, self.size_bytes, self.max_bytes, self.segment_bytes)
        if files:
            log.log(
                logging.WARNING if found.damaged else logging.INFO,
                "%s: recovered %d records (%d unacknowledged) from %d segments; %d damaged",
                self.directory,
                recovery.records,
                recovery.pending,
                recovery.segments,
                found.damaged,
            )
        return recovery

    # -- state -----------------------------------------------------------------------

    @property
    def _segments(self) -> list[Segment]:
        return self._files.segments

    @property
    def next_sequence(self) -> int:
        """The number the next `append` gives."""
        return self._meta.next

    @property
    def first_sequence(self) -> int:
        """The oldest number still held and not acknowledged (`next_sequence` if none)."""
        start = self._segments[0].first if self._segments else self._meta.next
        return min(max(self._meta.acked + 1, start), self._meta.next)

    @property
    def held(self) -> int:
        """Intact records not acknowledged."""
        return self.count(self.first_sequence, self._meta.next - 1)

    @property
    def full(self) -> bool:
        """Never: a full disk buffer drops its oldest records instead of refusing new ones."""
        return False

    @property
    def size_bytes(self) -> int:
        """Bytes the segment files take."""
        return self._files.size_bytes

    @property
    def offset(self) -> int | None:
        """What the agent adds to a record's number to get its wire sequence; None until set."""
        return self._meta.offset

    @offset.setter
    def offset(self, value: int) -> None:
        self._meta.offset = int(value)
        if not self._store_meta(durable=True):  # a lost offset would renumber sent records
            raise DiskBufferError(
                f"{self.directory}: the disk is full and the numbering offset cannot be "
                "recorded: free some space on it"
            )

    @property
    def gaps(self) -> list[Gap]:
        """Numbers lost (dropped or damaged) and not yet settled with the server, by number."""
        return sorted(self._meta.gaps, key=lambda g: (g.first, g.last))

    # -- writing ---------------------------------------------------------------------

    def append(self, payload: bytes) -> int:
        """Write one record and return its number; may first drop the oldest segment.

        The oldest segment goes when the record would take the buffer past
        ``max_bytes``, and also when the disk itself is full (ENOSPC, EDQUOT):
        a live sensor cannot wait for an operator. If even an emptied buffer
        has no room (another program filled the disk), the record's number
        becomes a ``buffer_full`` gap, so the server still hears of it.
        """
        sequence = self._meta.next
        record = encode_record(sequence, payload)
        if len(SEGMENT_HEADER) + len(record) > self.segment_bytes:
            raise ValueError(
                f"a record of {len(payload)} bytes does not fit a segment of "
                f"{self.segment_bytes} bytes (raise max_bytes)"
            )
        if not self._place(record):
            self._lose(sequence)
        self._meta.next = sequence + 1
        self._dirty = True
        if self.fsync is FsyncPolicy.ALWAYS or (
            self.fsync is FsyncPolicy.BATCH
            and time.monotonic() - self._synced_at >= BATCH_SYNC_SECONDS
        ):
            self.sync()  # batch: also while no batch leaves (an outage)
        return sequence

    def _place(self, record: bytes) -> bool:
        """Write ``record`` at the end of the log, making room; False if the disk has none."""
        first_try = True
        while True:
            try:
                if self._segments[-1].size + len(record) > self.segment_bytes:
                    self._roll()
                while self.size_bytes + len(record) > self.max_bytes and len(self._segments) > 1:
                    self._drop_oldest("buffer full")
                self._files.write(record)
            except OSError as exc:
                if not is_disk_full(exc):
                    raise
                first_try = False
                if not self._make_room():
                    return False
                continue
            if first_try:
                self._disk_full.end(self.dropped)
            return True

    def _make_room(self) -> bool:
        """The disk is full: drop the oldest records (the active segment's last); False if none."""
        self._disk_full.begin(self.dropped, self.size_bytes)
        if len(self._segments) > 1:
            self._drop_oldest("disk full")
            return True
        if not self._segments or self.count(self._segments[0].first, self._meta.next - 1) == 0:
            return False
        self._empty_active()
        return True

    def _empty_active(self) -> None:
        """Drop the only segment's records: truncated, renamed after `next_sequence` (no space)."""
        active = self._segments[-1]
        self._gap_for(active.first, active.end - 1, "disk full")
        written = self._store_meta(durable=True, make_room=False)
        self._files.empty_active(self._meta.next)
        if not written:
            self._store_meta(durable=True, make_room=False)

    def _lose(self, sequence: int) -> None:
        """No room even in an empty buffer: record ``sequence`` is lost, as a counted gap."""
        self._files.skip()  # its number stays taken in the segment
        self._meta.next = sequence + 1  # before the gap is written: gaps lie below next
        add_gap(self._meta, Gap(sequence, sequence, BUFFER_FULL))
        self.dropped += 1
        self._store_meta(durable=True, make_room=False)

    def sync(self) -> None:
        """Force appended records to the disk, unless the policy is ``never``."""
        if self._dirty and self.fsync is not FsyncPolicy.NEVER:
            self._files.sync()
            self._synced_at = time.monotonic()
        self._dirty = False

    def _roll(self) -> None:
        """Start a new segment whose first record will be `next_sequence`."""
        if self._segments:
            self.sync()
        self._files.roll(self._meta.next)

    def _drop_oldest(self, cause: str) -> None:
        """Delete the oldest segment; its unacknowledged records become a ``buffer_full`` gap.

        The gap is made durable first, so a crash cannot forget it. On a full
        disk that write may fail: the segment goes anyway (that frees the
        room) and the write follows; a crash in between leaves numbers missing
        below the oldest segment, which recovery reports as ``buffer_full``.
        """
        oldest = self._segments[0]
        fresh = self._gap_for(max(oldest.first, self._meta.acked + 1), oldest.end - 1, cause)
        written = not fresh or self._store_meta(durable=True, make_room=False)
        self._files.delete(oldest)
        if not written:
            self._store_meta(durable=True, make_room=False)

    def _gap_for(self, lo: int, hi: int, cause: str) -> int:
        """Make the held records ``lo..hi`` a ``buffer_full`` gap, logged; returns how many."""
        lo = max(lo, self._meta.acked + 1)
        lost = self.count(lo, hi) if lo <= hi else 0
        if not lost:
            return 0
        again = cause == "disk full" and self._disk_full.dropped_already(self.dropped)
        add_gap(self._meta, Gap(lo, hi, BUFFER_FULL))
        self.dropped += lost
        log.log(
            logging.DEBUG if again else logging.WARNING,
            "%s: %s (%d bytes): dropped the %d oldest unacknowledged revolutions, %d to %d",
            self.directory,
            cause,
            self.size_bytes if cause == "disk full" else self.max_bytes,
            lost,
            lo,
            hi,
        )
        return lost

    def _note_damage(self, lo: int, hi: int) -> int:
        """Report damaged numbers as a gap; returns how many were not known before."""
        fresh = note_damage(self._meta, lo, hi)
        for a, b in fresh:
            log.warning("%s: records %d to %d damaged on disk", self.directory, a, b)
        return sum(b - a + 1 for a, b in fresh)

    # -- reading and releasing -------------------------------------------------------

    def read(self, start: int, most: int, max_bytes: int) -> list[tuple[int, bytes]]:
        """Up to ``most`` intact records numbered ``start`` or above, oldest first.

        Records are taken while their payloads plus `RECORD_OVERHEAD` each fit
        in ``max_bytes`` (at least one). A record that fails its checksum now
        (damaged since it was written) is skipped, counted and reported as a gap.
        """
        out: list[tuple[int, bytes]] = []
        used = 0
        start = max(start, self.first_sequence)
        for segment in self._segments[self._files.index(start) :]:
            for sequence in range(max(start, segment.first), segment.end):
                if len(out) >= most:
                    return out
                if segment.offsets[sequence - segment.first] < 0:
                    continue  # a known hole
                payload = self._files.read_one(segment, sequence)
                if payload is None:  # damaged since it was written
                    self.damaged += self._note_damage(sequence, sequence)
                    self._write_meta(durable=True)
                    continue
                used += len(payload) + RECORD_OVERHEAD
                if out and used > max_bytes:
                    return out
                out.append((sequence, payload))
        return out

    def count(self, lo: int, hi: int) -> int:
        """Intact records numbered ``lo`` to ``hi`` inclusive."""
        return self._files.count(lo, hi)

    def release(self, upto: int) -> None:
        """The server has every record up to ``upto``: forget them (whole segments go)."""
        if upto <= self._meta.acked:
            return
        self._meta.acked = min(upto, self._meta.next - 1)
        done = [s for s in self._segments[:-1] if s.end - 1 <= self._meta.acked]
        if done:  # durable first: numbers below the oldest segment are acked or a gap
            self._store_meta(durable=True, make_room=False)
        for segment in done:
            self._files.delete(segment)
        if done and self._meta_stale:
            self._store_meta(durable=True, make_room=False)
        self._write_meta(durable=False)

    def settle_gaps(self, upto: int) -> None:
        """The server has accounted for every number up to ``upto``: forget those gaps.

        A settled gap right after the acknowledged position moves it past the
        gap (no record lies in a gap), so that numbers below the oldest
        segment stay acknowledged or in a gap (`recovery` relies on it).
        """
        gaps = self._meta.gaps
        kept = [Gap(max(g.first, upto + 1), g.last, g.reason) for g in gaps if g.last > upto]
        if kept != gaps:
            for gap in sorted(gaps, key=lambda g: g.first):
                if gap.first <= self._meta.acked + 1 <= gap.last:
                    self._meta.acked = min(gap.last, upto, self._meta.next - 1)
            self._meta.gaps = kept
            self._write_meta(durable=True)

    # -- metadata and closing -----------------------------------------------------------

    def _write_meta(self, *, durable: bool) -> None:
        """Write the metadata if ``durable``, stale, or not written for `_META_INTERVAL`."""
        if durable or self._meta_stale or time.monotonic() - self._meta_written >= _META_INTERVAL:
            self._store_meta(durable=durable or self._meta_stale, make_room=False)

    def _store_meta(self, *, durable: bool, make_room: bool = True) -> bool:
        """Write the metadata now; on a full disk drop the oldest records first if ``make_room``.

        Returns False if the disk had no room: the metadata is then stale, and
        the next write of any kind is forced (what it lacks is rebuilt by
        recovery after a crash: see `_drop_oldest`).
        """
        while True:
            try:
                write_meta(self.directory, self._meta, durable=durable)
            except OSError as exc:
                if not is_disk_full(exc):
                    raise
                if make_room and self._make_room():
                    continue
                if not (self._meta_stale or self._disk_full.active):
                    log.warning("%s: the disk is full: metadata not written yet", self.directory)
                self._meta_stale = True
                return False
            self._meta_stale = False
            self._meta_written = time.monotonic()
            return True

    def close(self) -> None:
        """Sync, write the metadata and release the folder; idempotent."""
        if not self._lock.held:
            return
        try:
            if self._segments:
                self.sync()
                self._store_meta(durable=True, make_room=False)
        finally:
            self._files.close()
            self._lock.release()

    def __enter__(self) -> DiskBuffer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

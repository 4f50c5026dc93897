"""Where the streaming client keeps unacknowledged revolutions: the store contract, and memory.

`RecordStore` is what `gearwatch.agent.send_buffer.SendBuffer` needs from a
store of numbered records; `gearwatch.agent.disk_buffer.DiskBuffer` is the
durable one, `MemoryStore` the one for replays of recordings. A record is one
revolution as `encode_revolution` makes it.
"""

from __future__ import annotations

from collections import deque
from typing import Protocol

from gearwatch.agent.config import BufferConfig
from gearwatch.agent.disk_buffer import RECORD_OVERHEAD, DiskBuffer, Gap
from gearwatch.v1 import ingest_pb2

__all__ = ["MemoryStore", "RecordStore", "encode_revolution", "open_store"]


def encode_revolution(
    samples: bytes,
    samples_per_rev: int,
    timestamp_ns: int,
    speed_rpm: float | None,
    *,
    load: float | None = None,
    channel: str = "",
) -> bytes:
    """One revolution as a record: a serialised ``gearwatch.v1.Frame`` without asset or number.

    The wire's own encoding, so a record read back needs only its asset and
    sequence set, and a newer agent reading an older buffer reads its fields.
    ``speed_rpm`` and ``load`` are left unset (absent on the wire) when unknown.

    The vibration ``channel`` travels in the record as ``Frame.channel`` (field
    8). The default channel ("") is not serialised at all (proto3 leaves an
    empty string out), so a default-channel record is byte for byte what an
    agent wrote before channels existed, and a buffer written by such an agent
    reads back as default-channel frames: the disk buffer's format (version 1,
    `gearwatch.agent.disk_buffer.record_format`) did not change.
    """
    return ingest_pb2.Frame(
        samples_per_rev=samples_per_rev,
        timestamp_unix_nano=timestamp_ns,
        speed_rpm=speed_rpm,
        samples=samples,
        load=load,
        channel=channel,
    ).SerializeToString()


class RecordStore(Protocol):
    """Numbered records kept until released; `DiskBuffer` and `MemoryStore` implement it."""

    @property
    def next_sequence(self) -> int:
        """The number the next `append` gives."""
        ...

    @property
    def first_sequence(self) -> int:
        """The oldest number held and not released (`next_sequence` if none)."""
        ...

    @property
    def held(self) -> int:
        """Records held and not released."""
        ...

    @property
    def full(self) -> bool:
        """True while `append` must wait (a store that drops its oldest is never full)."""
        ...

    @property
    def offset(self) -> int | None:
        """Wire sequence minus record number; None until first set."""
        ...

    @offset.setter
    def offset(self, value: int) -> None: ...

    @property
    def gaps(self) -> list[Gap]:
        """Lost numbers not yet settled with the server, by number."""
        ...

    dropped: int
    damaged: int

    def append(self, payload: bytes) -> int:
        """Keep ``payload``; return its number."""
        ...

    def read(self, start: int, most: int, max_bytes: int) -> list[tuple[int, bytes]]:
        """Up to ``most`` records numbered ``start`` or above, within ``max_bytes``."""
        ...

    def count(self, lo: int, hi: int) -> int:
        """Records held numbered ``lo`` to ``hi``."""
        ...

    def release(self, upto: int) -> None:
        """Forget records up to ``upto``."""
        ...

    def settle_gaps(self, upto: int) -> None:
        """Forget gaps up to ``upto``."""
        ...

    def sync(self) -> None:
        """Make appended records durable (as far as the store's policy goes)."""
        ...


class MemoryStore:
    """`RecordStore` in memory: up to ``capacity`` records, then `full` (the source waits).

    For replays of recordings, where pausing the source loses nothing and a
    crash is recovered by replaying again.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._records: deque[bytes] = deque()
        self._first = 0
        self._offset: int | None = None
        self.dropped = 0
        self.damaged = 0

    @property
    def next_sequence(self) -> int:
        """The number the next `append` gives."""
        return self._first + len(self._records)

    @property
    def first_sequence(self) -> int:
        """The oldest number held."""
        return self._first

    @property
    def held(self) -> int:
        """Records held."""
        return len(self._records)

    @property
    def full(self) -> bool:
        """True once ``capacity`` records are held."""
        return len(self._records) >= self.capacity

    @property
    def offset(self) -> int | None:
        """Wire sequence minus record number; None until the first Welcome."""
        return self._offset

    @offset.setter
    def offset(self, value: int) -> None:
        self._offset = value

    @property
    def gaps(self) -> list[Gap]:
        """Always empty: a memory store never drops."""
        return []

    def append(self, payload: bytes) -> int:
        """Keep ``payload`` (the caller waits while `full`)."""
        self._records.append(payload)
        return self.next_sequence - 1

    def read(self, start: int, most: int, max_bytes: int) -> list[tuple[int, bytes]]:
        """Up to ``most`` records from ``start``, within ``max_bytes`` (at least one)."""
        out: list[tuple[int, bytes]] = []
        used = 0
        for sequence in range(max(start, self._first), self.next_sequence):
            payload = self._records[sequence - self._first]
            used += len(payload) + RECORD_OVERHEAD
            if len(out) >= most or (out and used > max_bytes):
                break
            out.append((sequence, payload))
        return out

    def count(self, lo: int, hi: int) -> int:
        """Records held numbered ``lo`` to ``hi``."""
        return max(0, min(hi, self.next_sequence - 1) - max(lo, self._first) + 1)

    def release(self, upto: int) -> None:
        """Forget records up to ``upto``."""
        while self._records and self._first <= upto:
            self._records.popleft()
            self._first += 1

    def settle_gaps(self, upto: int) -> None:
        """Nothing to settle."""

    def sync(self) -> None:
        """Nothing to sync."""


def open_store(config: BufferConfig, asset: str) -> DiskBuffer | None:
    """The disk buffer ``config`` asks for, recovered, or None for the in-memory one.

    Raises `gearwatch.agent.disk_buffer.DiskBufferError` if the folder cannot
    be used (in use, another asset's, damaged metadata).
    """
    if config.type != "disk":
        return None
    assert config.path is not None
    return DiskBuffer(config.path, max_bytes=config.max_bytes, fsync=config.fsync, owner=asset)

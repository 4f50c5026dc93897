"""The agent's crash-safe buffer of unacknowledged revolutions (layout: `buffer`).

Modules: `buffer` (the `DiskBuffer` and its contract), `record_format` (the
bytes of segments and records), `segment_files` (the open segment files),
`meta` (the checksummed metadata file and the lock), `recovery` (reading a
buffer back after a crash), `space` (a full disk recognised and reported).
"""

from gearwatch.agent.disk_buffer.buffer import (
    BATCH_SYNC_SECONDS,
    BUFFER_DAMAGED,
    BUFFER_FULL,
    MAX_SEGMENT_BYTES,
    RECORD_OVERHEAD,
    DiskBuffer,
    DiskBufferError,
    FsyncPolicy,
    Gap,
    Recovery,
)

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

"""The disk buffer on real files: recovery after torn and damaged writes, bounds, ownership."""

from __future__ import annotations

import json
import os
import random
import time
import zlib
from pathlib import Path

import pytest

from gearwatch.agent.disk_buffer import (
    BUFFER_DAMAGED,
    BUFFER_FULL,
    RECORD_OVERHEAD,
    DiskBuffer,
    DiskBufferError,
    FsyncPolicy,
    Gap,
)

HEADER = 8  # segment header: b"GWSEG\0\0\1" (docs/delivery.md)
MB = 1 << 20


def payload(i: int, size: int = 100) -> bytes:
    """Distinct, recognisable payloads of varying length."""
    return (f"rev-{i:06d}-".encode() * size)[: size + i % 7]


def fill(folder: Path, count: int, **options: object) -> list[bytes]:
    written = [payload(i) for i in range(count)]
    with DiskBuffer(folder, max_bytes=options.pop("max_bytes", MB), **options) as log:  # type: ignore[arg-type]
        for i, p in enumerate(written):
            assert log.append(p) == i
    return written


def spans(written: list[bytes]) -> list[tuple[int, int]]:
    """Byte span of each record in a single segment, from the documented format."""
    out, pos = [], HEADER
    for p in written:
        out.append((pos, pos + RECORD_OVERHEAD + len(p)))
        pos += RECORD_OVERHEAD + len(p)
    return out


def only_segment(folder: Path) -> Path:
    (segment,) = sorted(folder.glob("*.seg"))
    return segment


def everything(log: DiskBuffer) -> list[tuple[int, bytes]]:
    return log.read(0, most=10**9, max_bytes=1 << 40)


def test_records_come_back_in_order_after_a_clean_close(tmp_path: Path) -> None:
    written = fill(tmp_path, 50)
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert everything(log) == list(enumerate(written))
        assert (log.recovery.records, log.recovery.damaged, log.recovery.torn_bytes) == (50, 0, 0)
        assert log.next_sequence == 50 and log.gaps == []


def test_read_honours_count_and_byte_limits(tmp_path: Path) -> None:
    written = fill(tmp_path, 20)
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert [s for s, _ in log.read(5, most=3, max_bytes=1 << 20)] == [5, 6, 7]
        one = len(written[0]) + RECORD_OVERHEAD
        assert len(log.read(0, most=10, max_bytes=2 * one + 10)) == 2
        assert len(log.read(0, most=10, max_bytes=1)) == 1  # always at least one


def test_acknowledged_records_are_not_pending_after_a_restart(tmp_path: Path) -> None:
    fill(tmp_path, 30)
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        log.release(19)
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert log.recovery.pending == 10 and log.first_sequence == 20
        assert [s for s, _ in everything(log)] == list(range(20, 30))


def test_a_torn_tail_is_cut_counted_and_its_number_reused(tmp_path: Path) -> None:
    """A kill -9 between the bytes of one write: the last record is half there."""
    written = fill(tmp_path, 10)
    segment = only_segment(tmp_path)
    # The record being written when the agent died: appended after the clean close,
    # so the metadata never learnt of it (as after a crash).
    record = bytearray(segment.read_bytes()[spans(written)[-1][0] :])
    record[12:20] = (10).to_bytes(8, "little")  # numbered 10
    with segment.open("ab") as fh:
        fh.write(bytes(record[: len(record) // 2]))
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert everything(log) == list(enumerate(written))
        assert log.recovery.damaged == 1 and log.recovery.torn_bytes == len(record) // 2
        assert log.next_sequence == 10 and log.gaps == []  # nobody ever had number 10
        assert log.append(b"next") == 10
    with DiskBuffer(tmp_path, max_bytes=MB) as log:  # the cut left a valid log
        assert log.recovery.damaged == 0
        assert everything(log)[-1] == (10, b"next")


def test_a_record_damaged_in_place_is_skipped_and_reported(tmp_path: Path) -> None:
    written = fill(tmp_path, 10)
    segment = only_segment(tmp_path)
    data = bytearray(segment.read_bytes())
    start, end = spans(written)[4]
    data[(start + end) // 2] ^= 0xFF  # one flipped bit pattern in record 4's payload
    segment.write_bytes(bytes(data))
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert everything(log) == [(i, p) for i, p in enumerate(written) if i != 4]
        assert log.recovery.damaged == 1
        assert log.gaps == [Gap(4, 4, BUFFER_DAMAGED)]
        assert log.next_sequence == 10


def test_damaged_last_records_keep_their_numbers(tmp_path: Path) -> None:
    """Corrupting the tail of a closed buffer: those records may have been sent."""
    written = fill(tmp_path, 10)
    segment = only_segment(tmp_path)
    data = bytearray(segment.read_bytes())
    start = spans(written)[7][0]
    data[start:] = bytes(random.Random(1).randrange(256) for _ in range(len(data) - start))
    segment.write_bytes(bytes(data))
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert everything(log) == list(enumerate(written[:7]))
        assert log.recovery.damaged == 3
        assert log.gaps == [Gap(7, 9, BUFFER_DAMAGED)]
        assert log.append(b"x") == 10


@pytest.mark.parametrize("trial", range(40))
def test_any_tail_corruption_keeps_every_intact_record(tmp_path: Path, trial: int) -> None:
    """Truncate, scribble or zero a random stretch near the end: the rest comes back whole."""
    rng = random.Random(trial)
    written = fill(tmp_path, rng.randrange(2, 40))
    segment = only_segment(tmp_path)
    data = bytearray(segment.read_bytes())
    records = spans(written)
    lo = rng.randrange(records[max(0, len(records) - 5)][0], len(data))
    hi = rng.randrange(lo + 1, len(data) + 1)
    mode = ("truncate", "scribble", "zero")[trial % 3]
    if mode == "truncate":
        del data[lo:]
        hi = len(written) and records[-1][1]
    elif mode == "scribble":
        data[lo:hi] = bytes(rng.randrange(256) for _ in range(hi - lo))
    else:
        data[lo:hi] = bytes(hi - lo)
    segment.write_bytes(bytes(data))
    intact = [
        (i, p)
        for i, (p, (a, b)) in enumerate(zip(written, records, strict=True))
        if b <= lo or a >= hi
    ]
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert everything(log) == intact, mode
        assert log.recovery.records == len(intact)
        assert log.recovery.damaged == len(written) - len(intact), mode
        lost = sorted(set(range(len(written))) - {i for i, _ in intact})
        assert [n for g in log.gaps for n in range(g.first, g.last + 1)] == lost
        assert log.next_sequence == len(written)  # the metadata knew them all
        log.append(b"after")
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert log.recovery.damaged == 0 and everything(log)[-1] == (len(written), b"after")


def test_a_crash_while_creating_a_segment_leaves_a_usable_buffer(tmp_path: Path) -> None:
    fill(tmp_path, 3)
    (tmp_path / f"{3:020d}.seg").write_bytes(b"GWS")  # died inside the header write
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert log.recovery.records == 3 and log.recovery.damaged == 0
        assert log.append(b"four") == 3
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert [s for s, _ in everything(log)] == [0, 1, 2, 3]


def test_a_full_buffer_drops_the_oldest_segment_with_a_gap(tmp_path: Path) -> None:
    size = 1000
    with DiskBuffer(tmp_path, max_bytes=64 * 1024, segment_bytes=8 * 1024) as log:
        for i in range(200):
            log.append(payload(i, size))
            assert log.size_bytes <= 64 * 1024
        kept = everything(log)
        first = kept[0][0]
        assert [s for s, _ in kept] == list(range(first, 200))  # the newest, contiguous
        assert log.gaps == [Gap(0, first - 1, BUFFER_FULL)]
        assert log.dropped == first
        assert all(p == payload(s, size) for s, p in kept)
    with DiskBuffer(tmp_path, max_bytes=64 * 1024, segment_bytes=8 * 1024) as log:
        assert log.gaps == [Gap(0, first - 1, BUFFER_FULL)]  # survives a restart
        log.settle_gaps(first - 1)
    with DiskBuffer(tmp_path, max_bytes=64 * 1024, segment_bytes=8 * 1024) as log:
        assert log.gaps == []


def test_acknowledged_records_never_become_a_gap(tmp_path: Path) -> None:
    with DiskBuffer(tmp_path, max_bytes=64 * 1024, segment_bytes=8 * 1024) as log:
        for i in range(200):
            log.append(payload(i, 1000))
            log.release(i)  # the server keeps up
        assert log.gaps == [] and log.dropped == 0
        assert log.held == 0 and log.size_bytes <= 8 * 1024


def test_release_deletes_whole_segments(tmp_path: Path) -> None:
    with DiskBuffer(tmp_path, max_bytes=MB, segment_bytes=4096) as log:
        for i in range(40):
            log.append(payload(i, 500))
        before = len(list(tmp_path.glob("*.seg")))
        log.release(29)
        after = len(list(tmp_path.glob("*.seg")))
        assert after < before and log.held == 10
        assert [s for s, _ in everything(log)] == list(range(30, 40))


def test_a_record_damaged_after_it_was_written_is_skipped_on_read(tmp_path: Path) -> None:
    written = [payload(i) for i in range(5)]
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        for p in written:
            log.append(p)
        log.sync()
        segment = only_segment(tmp_path)
        data = bytearray(segment.read_bytes())
        data[spans(written)[2][1] - 1] ^= 0x01
        segment.write_bytes(bytes(data))
        assert [s for s, _ in everything(log)] == [0, 1, 3, 4]
        assert log.damaged == 1 and log.gaps == [Gap(2, 2, BUFFER_DAMAGED)]


def test_the_offset_is_durable(tmp_path: Path) -> None:
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert log.offset is None
        log.offset = 42
    with DiskBuffer(tmp_path, max_bytes=MB) as log:
        assert log.offset == 42


@pytest.mark.parametrize("policy", list(FsyncPolicy))
def test_every_fsync_policy_keeps_the_same_records(tmp_path: Path, policy: FsyncPolicy) -> None:
    written = fill(tmp_path, 25, fsync=policy, segment_bytes=2048)
    with DiskBuffer(tmp_path, max_bytes=MB, fsync=policy) as log:
        assert everything(log) == list(enumerate(written))


def test_one_agent_at_a_time(tmp_path: Path) -> None:
    with DiskBuffer(tmp_path, max_bytes=MB), pytest.raises(DiskBufferError, match="in use"):
        DiskBuffer(tmp_path, max_bytes=MB)


def test_another_assets_buffer_is_refused(tmp_path: Path) -> None:
    with DiskBuffer(tmp_path, max_bytes=MB, owner="gb1") as log:
        log.append(b"x")
    with pytest.raises(DiskBufferError, match="'gb1', not 'gb2'"):
        DiskBuffer(tmp_path, max_bytes=MB, owner="gb2")


@pytest.mark.parametrize("text", ["{not json", '{"format": 99}', "[]"])
def test_damaged_metadata_is_refused_and_nothing_is_touched(tmp_path: Path, text: str) -> None:
    fill(tmp_path, 5)
    (tmp_path / "meta.json").write_text(text)
    before = {p.name: zlib.crc32(p.read_bytes()) for p in tmp_path.iterdir()}
    with pytest.raises(DiskBufferError, match=r"meta\.json: unreadable buffer metadata"):
        DiskBuffer(tmp_path, max_bytes=MB)
    assert {p.name: zlib.crc32(p.read_bytes()) for p in tmp_path.iterdir()} == before


def test_missing_metadata_with_segments_is_refused(tmp_path: Path) -> None:
    fill(tmp_path, 5)
    (tmp_path / "meta.json").unlink()
    with pytest.raises(DiskBufferError, match="missing"):
        DiskBuffer(tmp_path, max_bytes=MB)


def test_sizes_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="segment_bytes"):
        DiskBuffer(tmp_path, max_bytes=1000, segment_bytes=800)
    with (
        DiskBuffer(tmp_path, max_bytes=8192, segment_bytes=1024) as log,
        pytest.raises(ValueError, match="does not fit"),
    ):
        log.append(bytes(2000))


def test_metadata_is_plain_json(tmp_path: Path) -> None:
    fill(tmp_path, 3, owner="gb1")
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["owner"] == "gb1" and meta["next"] == 3 and meta["format"] == 2
    assert len(meta["crc32"]) == 8  # tests/agent/test_disk_buffer_meta.py


def test_batch_policy_syncs_each_second_while_no_batch_leaves(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """During an outage no batch leaves: the buffer still reaches the disk every second."""
    from gearwatch.agent.disk_buffer import buffer as disk_buffer

    clock = [1000.0]
    synced: list[int] = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        synced.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    with DiskBuffer(tmp_path, max_bytes=MB, fsync=FsyncPolicy.BATCH) as log:
        monkeypatch.setattr(os, "fsync", counting_fsync)
        log.append(b"a")
        clock[0] += disk_buffer.BATCH_SYNC_SECONDS / 2
        log.append(b"b")
        assert synced == []  # left for the batch's own sync
        clock[0] += disk_buffer.BATCH_SYNC_SECONDS
        log.append(b"c")
        assert len(synced) == 1
        log.sync()  # nothing new since: no second flush
        assert len(synced) == 1

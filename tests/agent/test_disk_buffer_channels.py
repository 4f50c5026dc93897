"""The disk buffer with several channels: the channel travels in the record, the format stays.

A record is a serialised ``Frame`` (`gearwatch.agent.record_stores.encode_revolution`);
the channel is its field 8, which proto3 leaves out when empty. So the format
did not change (segment format version 1): a buffer written by the agent of
before channels (`tests.old_tree`, the real old code) reads back unchanged as
default-channel frames, today's default-channel records are byte for byte the
old ones, and a named channel survives a restart of the agent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.disk_buffer import DiskBuffer
from gearwatch.agent.record_stores import encode_revolution
from gearwatch.v1 import ingest_pb2
from tests.old_tree import old_tree, run_old

SPR = 64
MB = 1 << 20

# The old agent's own path: DiskBuffer.append of encode_revolution, as its transport does.
WRITE = """
import sys
import numpy as np
from gearwatch.agent.disk_buffer import DiskBuffer
from gearwatch.agent.record_stores import encode_revolution
rows = np.random.default_rng(int(sys.argv[2])).standard_normal((6, 64)).astype("<f4")
with DiskBuffer(sys.argv[1], max_bytes=1 << 20) as log:
    for i, row in enumerate(rows):
        load = None if i % 2 else 0.5
        stamp = 1_700_000_000_000_000_000 + i
        log.append(encode_revolution(row.tobytes(), 64, stamp, 900.0, load=load))
"""


def _rows(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((6, SPR)).astype("<f4")


def _write_today(folder: Path, seed: int, channel: str = "") -> None:
    with DiskBuffer(folder, max_bytes=MB) as log:
        for i, row in enumerate(_rows(seed)):
            load = None if i % 2 else 0.5
            stamp = 1_700_000_000_000_000_000 + i
            log.append(
                encode_revolution(row.tobytes(), SPR, stamp, 900.0, load=load, channel=channel)
            )


def _segments(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.seg"))}


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return old_tree(tmp_path_factory.mktemp("old"))


@pytest.mark.parametrize("seed", [0, 7, 123])
def test_a_buffer_of_the_old_agent_reads_back_as_default_channel_frames(
    tree: Path, tmp_path: Path, seed: int
) -> None:
    old = tmp_path / "old-buffer"
    run_old(tree, WRITE, str(old), str(seed))
    with DiskBuffer(old, max_bytes=MB) as log:
        records = log.read(log.first_sequence, 100, MB)
    assert [n for n, _ in records] == list(range(6))
    for (_, payload), row in zip(records, _rows(seed), strict=True):
        frame = ingest_pb2.Frame.FromString(payload)
        assert frame.channel == "" and frame.samples == row.tobytes()
        assert (frame.samples_per_rev, frame.speed_rpm) == (SPR, 900.0)
    today = tmp_path / "today"
    _write_today(today, seed)
    assert _segments(today) == _segments(old)  # the same bytes: the format did not change


def test_a_named_channel_is_kept_in_the_record_across_a_restart(tmp_path: Path) -> None:
    folder = tmp_path / "buffer"
    _write_today(folder, 3, channel="nde")
    with DiskBuffer(folder, max_bytes=MB) as log:  # a new agent process: recovery reads it
        records = log.read(log.first_sequence, 100, MB)
    assert len(records) == 6
    assert {ingest_pb2.Frame.FromString(p).channel for _, p in records} == {"nde"}
    default = encode_revolution(b"\0" * 4 * SPR, SPR, 1, None)
    named = encode_revolution(b"\0" * 4 * SPR, SPR, 1, None, channel="nde")
    assert named.startswith(default) and len(named) == len(default) + 2 + len("nde")

"""#13.2: learning buffers and windows of revolutions are stored by what changed.

A learning buffer grows by each batch and a cepstrum window shifts by it;
the store must write about the batch's rows per commit, not the whole buffer
(before: the whole learning buffer as one base64 part at every commit), and
read back exactly what was committed.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest

from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.record_chunks import (
    CHUNK_MIN,
    CHUNK_TARGET,
    chunk_array,
    join_chunks,
    part_digests,
)
from gearwatch.server.record_codec import PartChecksumError, decode_record, encode_record
from gearwatch.server.state import capture, identify_pipeline
from gearwatch.server.store import SqliteStateStore

HOST = PluginHost(autoload=False)


def _pipeline(detector: str, learn: int) -> AssetPipeline:
    config = PipelineConfig(
        detectors=(DetectorSpec(detector, detector),), learn_revolutions=learn, sensor_faults=None
    )
    return AssetPipeline("gb", config, HOST)


def _commit_bytes(
    tmp_path: Path, detector: str, learn: int, length: int, batches: int, seed: int, rows: int = 8
) -> tuple[list[int], list[int]]:
    """State bytes written by each commit, and each record's full encoded size."""
    pipeline = _pipeline(detector, learn)
    identities = identify_pipeline(pipeline, HOST.registrations())
    rng = np.random.default_rng(seed)
    written, sizes = [], []
    with SqliteStateStore(tmp_path / f"{detector}-{seed}.sqlite", exclusive=True) as store:
        for i in range(batches):
            block = rng.standard_normal((rows, length)).astype(np.float32).astype(np.float64)
            pipeline.process(block)
            state = capture(
                pipeline, identities, latest={}, samples_per_rev=length, last_timestamp=1.7e9 + i
            )
            before = store.write_stats().state_bytes
            store.commit("gb", rows * (i + 1) - 1, state, pipeline.revolutions)
            written.append(store.write_stats().state_bytes - before)
            encoded = encode_record(state)
            sizes.append(len(encoded.text) + sum(len(b) for b, _ in encoded.parts.values()))
            loaded = store.load("gb")
            assert loaded is not None and loaded.state == state  # read back exactly
    return written, sizes


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("length", [1024, 3000])
def test_a_growing_learning_buffer_costs_each_commit_its_new_rows(
    tmp_path: Path, seed: int, length: int
) -> None:
    written, sizes = _commit_bytes(tmp_path, "optimal_filter", 400, length, 12, seed)
    batch = 8 * length * 4 * 4 / 3  # eight float32 rows in base64
    tail = 4 * CHUNK_TARGET * 4 / 3  # the chunk the new rows extend, rewritten
    assert sizes[-1] > 10 * batch  # the buffer grew to many batches...
    # (the first commits: the buffer is not yet long enough to be chunked)
    assert max(written[2:]) < batch + tail + 4096  # ...but each commit wrote about one


@pytest.mark.parametrize("seed", range(3))
def test_a_shifting_window_costs_each_commit_its_new_rows(tmp_path: Path, seed: int) -> None:
    length = 32768
    written, sizes = _commit_bytes(tmp_path, "cepstrum", 8, length, 16, seed, rows=1)
    row = length * 4 * 4 / 3  # one float32 row in base64
    monitoring = written[10:]  # after learning: the window of past revolutions shifts
    assert min(sizes[10:]) > 3 * row
    assert max(monitoring) < row + 4096


def test_chunks_cut_between_rows_by_content_and_are_verified() -> None:
    rng = np.random.default_rng(7)
    rows = rng.standard_normal((64, 1500)).astype("<f4")

    def encode(a: np.ndarray) -> dict[str, object]:
        return {"dtype": "float32", "shape": list(a.shape), "data": base64.b64encode(a).decode()}

    parts: dict[str, tuple[str, str]] = {}
    whole = chunk_array(encode(rows), parts)
    assert whole is not None and len(base64.b64encode(rows)) >= CHUNK_MIN
    shifted_parts: dict[str, tuple[str, str]] = {}
    shifted = chunk_array(encode(np.concatenate([rows[5:], rows[:3]])), shifted_parts)
    assert shifted is not None
    new = set(shifted_parts) - set(parts)
    assert len(new) <= 3 and len(shifted_parts) > 8  # only the chunks about the cuts are new
    bodies = {p: b for p, (b, _) in parts.items()}
    assert join_chunks("gb", whole["data"], bodies, part_digests(bodies)) == encode(rows)["data"]
    first = next(iter(bodies))
    damaged = {**bodies, first: base64.b64encode(b"x" * 12).decode()}
    with pytest.raises(PartChecksumError):
        join_chunks("gb", whole["data"], damaged, part_digests(damaged))


def test_a_record_with_chunks_decodes_to_the_same_state() -> None:
    pipeline = _pipeline("optimal_filter", 400)
    pipeline.process(np.random.default_rng(3).standard_normal((40, 2000)))
    state = capture(
        pipeline,
        identify_pipeline(pipeline, HOST.registrations()),
        latest={},
        samples_per_rev=2000,
        last_timestamp=1.7e9,
    )
    encoded = encode_record(state)
    assert any(path.startswith("#") for path in encoded.parts)
    bodies = {p: b for p, (b, _) in encoded.parts.items()}
    assert decode_record("gb", encoded.text, bodies) == state

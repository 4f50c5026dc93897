"""Property-based tests: chunks decode exactly; a growing array costs each commit its rows (#13.2).

For any array a detector may store (float32 or float64, rows of any width,
a 1-D vector, values including NaN, ±inf, −0.0 and subnormals), grown by
any sequence of appended row blocks and chunked after each block as a commit
does (`chunk_array`):

* joining the chunks (`join_chunks`) gives back the base64 text exactly, and
  decoding it the same bytes (NaN payloads included);
* an array below `CHUNK_MIN` characters is not chunked;
* each commit's chunks not held before (what the store writes) hold at most
  the appended rows plus the one chunk they extend (``4 * CHUNK_TARGET`` bytes
  and one row), so the bytes a commit writes are bounded by its batch, not by
  the array;
* a chunk whose text changed, or that is missing, is refused.
"""

from __future__ import annotations

import base64
import os
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gearwatch.server.record_chunks import (
    CHUNK_MIN,
    CHUNK_TARGET,
    CHUNKS_KEY,
    ChunkChecksumError,
    chunk_array,
    join_chunks,
    part_digests,
)

PROPERTIES = settings(
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "150")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

SPECIALS = (np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e-45, np.finfo(np.float32).max)


@st.composite
def growing_arrays(draw: st.DrawFn) -> tuple[str, int, list[np.ndarray]]:
    """A dtype, a row width (0: a 1-D vector) and the blocks of rows appended to it."""
    dtype = draw(st.sampled_from(["float32", "float64"]))
    width = draw(st.sampled_from([0, 1, 3, 16, 100, 1000, 2048, 3000, 5000]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    item = np.dtype(dtype).itemsize
    row_bytes = item * max(width, 1)
    target = draw(st.integers(CHUNK_MIN, 6 * CHUNK_MIN))  # base64 characters at the end
    rows_total = max(2, target * 3 // 4 // row_bytes)
    blocks_count = draw(st.integers(1, 8))
    cuts = sorted(draw(st.lists(st.integers(1, rows_total - 1), max_size=blocks_count - 1)))
    sizes = np.diff([0, *cuts, rows_total])
    blocks = []
    for size in sizes:
        if size == 0:
            continue
        shape = (int(size),) if width == 0 else (int(size), width)
        block = rng.standard_normal(shape).astype(dtype)
        specials = draw(st.lists(st.sampled_from(SPECIALS), max_size=5))
        flat = block.reshape(-1)
        for value, where in zip(specials, rng.integers(0, flat.size, len(specials)), strict=True):
            flat[where] = value
        if draw(st.booleans()):  # repeated rows: identical content, identical chunks
            block[...] = block[:1]
        blocks.append(block)
    return dtype, width, blocks


def _encoded(array: np.ndarray) -> dict[str, Any]:
    data = base64.b64encode(np.ascontiguousarray(array).tobytes()).decode()
    return {"dtype": str(array.dtype), "shape": list(array.shape), "data": data}


@PROPERTIES
@given(grown=growing_arrays())
def test_chunks_decode_exactly_and_each_commit_writes_about_its_new_rows(
    grown: tuple[str, int, list[np.ndarray]],
) -> None:
    dtype, width, blocks = grown
    held: dict[str, str] = {}  # what the store holds: every part written so far
    array = blocks[0][:0]
    for block in blocks:
        array = np.concatenate([array, block])
        value = _encoded(array)
        parts: dict[str, tuple[str, str]] = {}
        stored = chunk_array(value, parts)
        if len(value["data"]) < CHUNK_MIN:
            assert stored is None and not parts
            continue
        assert stored is not None
        assert {k: v for k, v in stored.items() if k != "data"} == {
            k: v for k, v in value.items() if k != "data"
        }
        bodies = {path: body for path, (body, _) in parts.items()}
        text = join_chunks("gb", stored["data"], bodies, part_digests(bodies))
        assert text == value["data"]
        decoded = np.frombuffer(base64.b64decode(text), dtype=dtype).reshape(array.shape)
        assert decoded.tobytes() == array.tobytes()  # NaN payloads and -0.0 too
        if held:
            new_raw = sum(len(base64.b64decode(b)) for p, b in bodies.items() if p not in held)
            row = array.itemsize * max(width, 1)
            extended = 4 * CHUNK_TARGET + row if row < CHUNK_TARGET else row
            assert new_raw <= block.nbytes + extended, (new_raw, block.nbytes, row)
        held.update(bodies)


@PROPERTIES
@given(grown=growing_arrays(), data=st.data())
def test_a_changed_or_missing_chunk_is_refused(
    grown: tuple[str, int, list[np.ndarray]], data: st.DataObject
) -> None:
    array = np.concatenate(grown[2])
    value = _encoded(array)
    parts: dict[str, tuple[str, str]] = {}
    stored = chunk_array(value, parts)
    if stored is None:
        return
    names = stored["data"][CHUNKS_KEY]
    bodies = {path: body for path, (body, _) in parts.items()}
    digests = part_digests(bodies)
    victim = f"#{data.draw(st.sampled_from(names))}"
    if data.draw(st.booleans()):
        body = bodies[victim]
        flip = data.draw(st.integers(0, len(body) - 1))
        bodies[victim] = body[:flip] + ("A" if body[flip] != "A" else "B") + body[flip + 1 :]
        digests = part_digests(bodies)  # what the store reads back: the changed text's digest
    else:
        del bodies[victim]
    with pytest.raises(ChunkChecksumError, match=f"part '{victim}'"):
        join_chunks("gb", stored["data"], bodies, digests)

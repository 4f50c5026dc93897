"""Large arrays of a stored record in content-defined chunks, so a commit writes what changed.

A detector keeps revolutions in its state: a learning buffer that grows by
each batch's rows, a window of the last revolutions that shifts by them.
Stored as one part (`gearwatch.server.record_codec`), either is rewritten
whole at every commit, though only the batch's rows are new: at long
revolutions that was hundreds of megabytes a minute for one asset.

Here an array of at least `CHUNK_MIN` bytes of base64 (a
`gearwatch.plugins.state_codec` array, or a list `record_codec.pack`ed) is
cut between rows into chunks, each stored as the part ``#SHA256`` of its
text. Where to cut depends on the rows' content only (after a row whose
crc32 is 0 modulo the rows per `CHUNK_TARGET` bytes, at most four times that
many rows apart), so appended rows leave every earlier chunk as it was, and
rows shifted out of a window leave the chunks of the rows that stay. The store
writes only parts it does not hold (`gearwatch.server.store`): per commit, about
the batch's rows and one chunk either side.

The record names each chunk's sha256, so the record's checksum covers them,
and a chunk changed on disk is refused like any part.

Examples
--------
>>> import base64, numpy as np
>>> rows = np.arange(4 * 10000, dtype="<f4").reshape(4, 10000)
>>> value = {"dtype": "float32", "shape": [4, 10000], "data": base64.b64encode(rows).decode()}
>>> parts = {}
>>> stored = chunk_array(value, parts)
>>> len(stored["data"]["$chunks"]), len(parts)
(4, 4)
>>> bodies = {path: body for path, (body, _) in parts.items()}
>>> join_chunks("gb", stored["data"], bodies, part_digests(bodies)) == value["data"]
True
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import math
import zlib
from collections.abc import Mapping
from typing import Any

from gearwatch.server.state import StateRecordError

__all__ = [
    "CHUNKS_KEY",
    "CHUNK_MIN",
    "CHUNK_TARGET",
    "ChunkChecksumError",
    "chunk_array",
    "join_chunks",
    "part_digests",
]

CHUNK_MIN = 128 * 1024
"""Characters of base64 from which an array is chunked (below it one part is as cheap)."""

CHUNK_TARGET = 16 * 1024
"""Bytes a chunk holds on average (rows longer than this are a chunk each).

A commit rewrites the chunk its new rows extend (at most ``4 * CHUNK_TARGET``
bytes) besides the rows themselves; smaller chunks mean more rows in the
parts table. 16 KiB keeps both small.
"""

CHUNKS_KEY = "$chunks"

_ITEMSIZE = {"float32": 4, "float64": 8, "f4": 4, "f8": 8}


class ChunkChecksumError(StateRecordError):
    """A chunk of a stored record is missing or fails the sha256 the record names."""


def part_digests(parts: Mapping[str, str]) -> dict[str, str]:
    """The sha256 (hex) of each part's text, by path."""
    return {path: hashlib.sha256(body.encode()).hexdigest() for path, body in parts.items()}


def _row_bytes(value: Mapping[str, Any]) -> int | None:
    """Bytes per row of an encoded array, or None if ``value`` is not one to chunk."""
    kind = value.get("dtype", value.get("$packed"))
    shape = value.get("shape")
    data = value.get("data")
    if not isinstance(kind, str) or kind not in _ITEMSIZE or not isinstance(data, str):
        return None
    if len(data) < CHUNK_MIN or not isinstance(shape, list) or not shape:
        return None
    if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape):
        return None
    return _ITEMSIZE[kind] * math.prod(shape[1:])


def _cuts(raw: bytes, row: int) -> list[int]:
    """Offsets where chunks end: content-defined between rows, or every `CHUNK_TARGET` bytes."""
    if row >= CHUNK_TARGET:
        return [*range(row, len(raw), row), len(raw)]
    rows_per_chunk = CHUNK_TARGET // row
    if rows_per_chunk > 1024 or len(raw) % row:  # a vector, not rows: fixed cuts
        return [*range(CHUNK_TARGET, len(raw), CHUNK_TARGET), len(raw)]
    view, cuts, start = memoryview(raw), [], 0
    for end in range(row, len(raw) + 1, row):
        crc = zlib.crc32(view[end - row : end])
        if crc % rows_per_chunk == 0 or end - start >= 4 * CHUNK_TARGET:
            cuts.append(end)
            start = end
    if start < len(raw):
        cuts.append(len(raw))
    return cuts


def chunk_array(value: Any, parts: dict[str, tuple[str, str]]) -> dict[str, Any] | None:
    """``value`` with its base64 ``data`` stored as chunks in ``parts``; None if not chunked.

    ``parts`` gains ``#SHA256`` → (chunk text, sha256) for every chunk.
    """
    if not isinstance(value, dict):
        return None
    row = _row_bytes(value)
    if row is None:
        return None
    try:
        raw = base64.b64decode(value["data"], validate=True)
    except (binascii.Error, ValueError):
        return None  # not base64 after all: stored as it is
    digests, start = [], 0
    for end in _cuts(raw, row):
        body = base64.b64encode(raw[start:end]).decode()
        digest = hashlib.sha256(body.encode()).hexdigest()
        parts[f"#{digest}"] = (body, digest)
        digests.append(digest)
        start = end
    return {**value, "data": {CHUNKS_KEY: digests}}


def join_chunks(
    asset: str, reference: Mapping[str, Any], parts: Mapping[str, str], digests: Mapping[str, str]
) -> str:
    """The base64 text `chunk_array` cut, every chunk checked against its sha256."""
    names = reference.get(CHUNKS_KEY)
    if not isinstance(names, list):
        raise StateRecordError(f"asset {asset!r}: stored state: a chunk list is malformed")
    raw = []
    for name in names:
        path = f"#{name}"
        body = parts.get(path)
        if body is None:
            raise ChunkChecksumError(f"asset {asset!r}: stored part {path!r} is missing")
        if digests.get(path) != name:
            raise ChunkChecksumError(f"asset {asset!r}: stored part {path!r} fails its sha256")
        raw.append(base64.b64decode(body))
    return base64.b64encode(b"".join(raw)).decode()

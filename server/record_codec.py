"""The stored text of an `AssetState`: compact JSON, float runs packed, large values apart.

Detectors hand their state to the server as plain JSON-able data, and some of
it is long lists of floats (a synchronous averager's ring of revolutions is
``window × samples_per_rev`` of them). Written as JSON decimals, such a list
costs about 22 bytes and 1.2 µs of ``json.dumps`` per float: in the default
pipeline that was two thirds of the server's CPU per batch and 420 kB written
per asset and batch. The store therefore writes every list of at least
`PACK_MIN` floats (or a rectangular list of such lists) as base64 bytes, 4 per
float when every value is exactly a float32 (samples travel as float32, so a
ring of revolutions is) and 8 otherwise, and unpacks them on load to the very
same Python floats: the round trip is bit-exact, NaN, infinities and −0.0
included, so a restored detector continues exactly where it stopped.

A packed list is the mapping ``{"$packed": "f4" | "f8", "shape": [...],
"data": BASE64}``; no detector state holds a ``"$packed"`` key (the codec of
`gearwatch.plugins.state_codec` uses ``dtype``/``shape``/``data``). Lists that
hold anything but floats (ints, bools, None, strings) are left as JSON, so
their types read back unchanged.

Large values (`PART_MIN` bytes or more) are split off as *parts*
(`encode_record`), so the store writes a learned model once and rewrites per
batch only the row (sequence, counters, latest results, small scorer memory)
and the parts that changed. Arrays of revolutions (learning buffers, windows)
are cut into content-defined chunks (`gearwatch.server.record_chunks`), so a
buffer that grows or a window that shifts costs the store only its new rows.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gearwatch.server.record_chunks import (
    CHUNK_MIN,
    CHUNKS_KEY,
    ChunkChecksumError,
    chunk_array,
    join_chunks,
    part_digests,
)
from gearwatch.server.state import AssetState, StateRecordError

__all__ = [
    "PACK_MIN",
    "PART_MIN",
    "EncodedRecord",
    "PartChecksumError",
    "decode_record",
    "encode_record",
    "pack",
    "part_digests",
    "unpack",
]

PACK_MIN = 32
"""Shortest list of floats that is packed: below it, JSON is as small and clearer."""

PART_MIN = 512
"""Bytes of JSON from which a value is stored as a part of its own (see `encode_record`)."""

_MARK = "$packed"
_PART = "$part"
_DTYPES: dict[str, np.dtype[Any]] = {"f4": np.dtype("<f4"), "f8": np.dtype("<f8")}


def _float_rows(value: list[Any]) -> tuple[int, ...] | None:
    """The shape of ``value`` if it is a list of floats or a rectangular list of them."""
    if not value:
        return None
    if type(value[0]) is list:
        width = len(value[0])
        if width == 0 or any(type(row) is not list or len(row) != width for row in value):
            return None
        kinds: set[type] = set()
        for row in value:
            kinds.update(map(type, row))  # C speed: a ring of 19,200 floats in 0.1 ms
        if kinds != {float}:
            return None
        return (len(value), width)
    if set(map(type, value)) != {float}:
        return None
    return (len(value),)


def _packed(value: list[Any], shape: tuple[int, ...]) -> dict[str, Any]:
    """``value`` as bytes: float32 when that loses nothing, else float64."""
    array = np.array(value, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # too large for float32: kept as f8
        narrow = array.astype(np.float32)
    # Equal values and equal sign bits (== takes -0.0 for 0.0); a NaN fails == and so
    # keeps float64, where its payload survives too.
    if np.array_equal(narrow, array) and np.array_equal(np.signbit(narrow), np.signbit(array)):
        code, raw = "f4", narrow.astype("<f4").tobytes()
    else:
        code, raw = "f8", array.astype("<f8").tobytes()
    return {_MARK: code, "shape": list(shape), "data": base64.b64encode(raw).decode("ascii")}


def pack(value: Any) -> Any:
    """``value`` with every long list of floats packed (a new structure; ``value`` is kept).

    Examples
    --------
    >>> packed = pack({"ring": [0.5] * 40, "n": 3})
    >>> packed["ring"]["$packed"], packed["n"]
    ('f4', 3)
    >>> unpack(packed) == {"ring": [0.5] * 40, "n": 3}
    True
    """
    if isinstance(value, dict):
        return {k: pack(v) for k, v in value.items()}
    if isinstance(value, list):
        shape = _float_rows(value)
        if shape is not None and int(np.prod(shape)) >= PACK_MIN:
            return _packed(value, shape)
        return [pack(v) for v in value]
    return value


def unpack(value: Any) -> Any:
    """The data `pack` was given: packed lists back to lists of Python floats."""
    if isinstance(value, dict):
        if _MARK in value:
            return _unpacked(value)
        return {k: unpack(v) for k, v in value.items()}
    if isinstance(value, list):
        return [unpack(v) for v in value]
    return value


def _unpacked(value: dict[str, Any]) -> list[Any]:
    try:
        dtype = _DTYPES[value[_MARK]]
        shape = tuple(int(s) for s in value["shape"])
        raw = base64.b64decode(value["data"], validate=True)
        array = np.frombuffer(raw, dtype=dtype).reshape(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"a packed list of floats is malformed: {exc}") from exc
    result: list[Any] = array.astype(np.float64).tolist()
    return result


@dataclass(frozen=True)
class EncodedRecord:
    """An `AssetState` as the store writes it: the row's text and its parts.

    Attributes
    ----------
    text : str
        Compact JSON, long float lists packed, every value of at least
        `PART_MIN` bytes replaced by ``{"$part": PATH, "sha256": HEX}``.
    parts : dict
        PATH → (JSON text of the value, its sha256 in hex).
    """

    text: str
    parts: dict[str, tuple[str, str]]


def encode_record(state: AssetState) -> EncodedRecord:
    """The row text and parts the store writes for ``state``.

    A part is a large value that usually stays as it is from batch to batch
    (a sensor calibration, a learned spectrum): the store rewrites it only
    when its sha256 changes, and the row names the sha256 of each part it
    uses, so the row's own checksum covers them all.
    """
    parts: dict[str, tuple[str, str]] = {}
    try:
        plain = _encode(state.to_plain(), "", parts)
        text = json.dumps(plain, separators=(",", ":"), allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise StateRecordError(
            f"asset {state.asset!r}: state is not JSON-serialisable: {exc}"
        ) from exc
    return EncodedRecord(text, parts)


def _encode(value: Any, path: str, parts: dict[str, tuple[str, str]]) -> Any:
    """``_split(pack(value), path, parts)`` in one walk of the tree instead of two.

    Every commit encodes the whole state, a tree of a few hundred nodes, and
    walking it twice in Python cost more than the JSON encoding. Where the
    two steps meet on a node this walk does not decide alone (an array large
    enough to be chunked, a mapping that holds the packed mark), it hands
    the node to them.
    """
    if isinstance(value, dict):
        data = value.get("data")
        if _MARK in value or (isinstance(data, str) and len(data) >= CHUNK_MIN):
            return _split(pack(value), path, parts)
        return {
            k: v if type(v) in _SCALARS else _encode(v, f"{path}/{k}", parts)
            for k, v in value.items()
        }
    if isinstance(value, list):
        shape = _float_rows(value)
        if shape is not None and math.prod(shape) >= PACK_MIN:
            return _split(_packed(value, shape), path, parts)
        if any(isinstance(v, dict | list) for v in value):
            return [
                v if type(v) in _SCALARS else _encode(v, f"{path}/{i}", parts)
                for i, v in enumerate(value)
            ]
    return _leaf(value, path, parts)


_SCALARS = frozenset({int, float, bool, type(None)})
"""Leaves both steps leave as they are; most of a state's nodes, told apart without a call."""


def _split(value: Any, path: str, parts: dict[str, tuple[str, str]]) -> Any:
    """``value`` with each large leaf moved to ``parts`` and replaced by its reference."""
    chunked = chunk_array(value, parts)
    if chunked is not None:
        return chunked
    if isinstance(value, dict) and _MARK not in value:
        return {k: _split(v, f"{path}/{k}", parts) for k, v in value.items()}
    if isinstance(value, list) and any(isinstance(v, dict | list) for v in value):
        return [_split(v, f"{path}/{i}", parts) for i, v in enumerate(value)]
    return _leaf(value, path, parts)


def _leaf(value: Any, path: str, parts: dict[str, tuple[str, str]]) -> Any:
    """``value`` itself, or moved to ``parts`` under ``path`` if its JSON is `PART_MIN` or more."""
    if not _may_be_large(value):
        return value
    body = json.dumps(value, separators=(",", ":"), allow_nan=True)
    if len(body) < PART_MIN:
        return value
    digest = hashlib.sha256(body.encode()).hexdigest()
    parts[path] = (body, digest)
    return {_PART: path, "sha256": digest}


def _may_be_large(value: Any) -> bool:
    """Cheap pre-check before encoding a leaf to measure it."""
    if isinstance(value, str):
        return len(value) >= PART_MIN - 2
    if isinstance(value, dict):  # a packed list
        return len(str(value.get("data", ""))) >= PART_MIN // 2
    return isinstance(value, list) and len(value) >= PART_MIN // 24


def decode_record(
    asset: str,
    text: str,
    parts: Mapping[str, str] | None = None,
    digests: Mapping[str, str] | None = None,
) -> AssetState:
    """The `AssetState` of ``asset`` from a row's text and its parts' texts, by path.

    Also reads a row of plain `AssetState` JSON (schema version 2). A part
    that is missing or whose sha256 is not the one the row names raises
    `PartChecksumError`. ``digests`` are the parts' sha256 if the caller has
    taken them already (`part_digests`).
    """
    parts = parts or {}
    digests = part_digests(parts) if digests is None else digests
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise StateRecordError(f"asset {asset!r}: stored state is not readable: {exc}") from None
    try:
        data = unpack(_joined(asset, data, parts, digests))
    except ValueError as exc:
        if isinstance(exc, PartChecksumError):
            raise
        raise StateRecordError(f"asset {asset!r}: stored state is not readable: {exc}") from None
    return AssetState.from_plain(asset, data)


PartChecksumError = ChunkChecksumError
"""A part (or chunk) of a stored record is missing or fails the sha256 its row names."""


def _joined(asset: str, value: Any, parts: Mapping[str, str], digests: Mapping[str, str]) -> Any:
    if isinstance(value, dict):
        if _PART in value:
            return _part(asset, value, parts, digests)
        if CHUNKS_KEY in value:
            return join_chunks(asset, value, parts, digests)
        return {k: _joined(asset, v, parts, digests) for k, v in value.items()}
    if isinstance(value, list):
        return [_joined(asset, v, parts, digests) for v in value]
    return value


def _part(
    asset: str, reference: Mapping[str, Any], parts: Mapping[str, str], digests: Mapping[str, str]
) -> Any:
    path = reference[_PART]
    body = parts.get(path)
    if body is None:
        raise PartChecksumError(f"asset {asset!r}: stored part {path!r} is missing")
    if digests.get(path) != reference.get("sha256"):
        raise PartChecksumError(f"asset {asset!r}: stored part {path!r} fails its sha256")
    return json.loads(body)

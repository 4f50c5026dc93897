"""The batch paths of validation and record encoding give what the per-frame, two-walk paths gave.

A batch is validated as a whole when every frame passes (`StreamValidator.check_batch`),
frame by frame otherwise; a record is encoded in one walk of its tree
(`record_codec._encode`) where it took `pack` then `_split`. Both are checked
against the former path on swept batches and trees, rejections and edge
cases included, and both are checked to take the cheap path when they can.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest

from gearwatch.common.wire import MAX_SEQUENCE
from gearwatch.server import frames as frames_module
from gearwatch.server import record_codec
from gearwatch.server.frames import (
    EARLIEST_TIMESTAMP_NS,
    MAX_SEQUENCE_JUMP,
    Rejection,
    StreamValidator,
    ValidFrame,
)
from gearwatch.v1 import ingest_pb2

SPR = 32


def _validator(last: int | None, *, max_channels: int = 4) -> StreamValidator:
    lengths = {"gb": SPR, "gb#b": SPR}
    return StreamValidator(
        ["gb", "other"],
        {"gb": last},
        lambda key: lengths.get(key),
        channels=lambda asset: {""},
        max_channels=max_channels,
    )


def _outcome(result: ValidFrame | Rejection) -> tuple[Any, ...]:
    if isinstance(result, Rejection):
        return ("rejected", result.asset, result.sequence, result.reason, result.message)
    return (
        "valid",
        result.asset,
        result.sequence,
        result.timestamp,
        result.speed_rpm,
        result.samples.tobytes(),
        result.samples.dtype.str,
        result.samples.flags.writeable,
        result.load,
        result.channel,
    )


_SPOILERS = (
    "nan",
    "inf",
    "short",
    "length",
    "backwards",
    "repeat",
    "jump",
    "top",
    "early",
    "ahead",
    "speed_zero",
    "speed_nan",
    "speed_high",
    "load_nan",
    "channel",
    "bad_channel",
    "asset",
    "stranger",
)


def _batch(rng: np.random.Generator, first: int, spoil: str | None) -> list[ingest_pb2.Frame]:
    count = int(rng.integers(1, 20))
    now = time.time_ns()
    out = []
    sequence = first - 1
    for _ in range(count):
        samples = rng.normal(size=SPR).astype("<f4")
        sequence += int(rng.integers(1, 3))  # rising, with holes
        frame = ingest_pb2.Frame(
            asset="gb",
            sequence=sequence,
            samples_per_rev=SPR,
            timestamp_unix_nano=now - int(rng.integers(0, 10**9)),
            samples=samples.tobytes(),
        )
        if rng.random() < 0.5:
            frame.speed_rpm = float(rng.uniform(1.0, 3000.0))
        if rng.random() < 0.3:
            frame.load = float(rng.uniform(0.0, 1.0))
        out.append(frame)
    if spoil is not None:
        _spoil(out[int(rng.integers(0, count))], spoil, rng)
    return out


def _spoil(frame: ingest_pb2.Frame, how: str, rng: np.random.Generator) -> None:
    samples = np.frombuffer(frame.samples, dtype="<f4").copy()
    if how in ("nan", "inf"):
        samples[int(rng.integers(0, SPR))] = np.nan if how == "nan" else np.inf
        frame.samples = samples.tobytes()
    elif how == "short":
        frame.samples = samples[:-1].tobytes()
    elif how == "length":
        frame.samples_per_rev = SPR + 1
        frame.samples = np.zeros(SPR + 1, dtype="<f4").tobytes()
    elif how == "backwards":
        frame.sequence = max(0, frame.sequence - 5)
    elif how == "repeat":
        frame.sequence = 0
    elif how == "jump":
        frame.sequence += MAX_SEQUENCE_JUMP + 1
    elif how == "top":
        frame.sequence = MAX_SEQUENCE + 1
    elif how == "early":
        frame.timestamp_unix_nano = EARLIEST_TIMESTAMP_NS - 1
    elif how == "ahead":
        frame.timestamp_unix_nano = time.time_ns() + 10**12
    elif how == "speed_zero":
        frame.speed_rpm = 0.0
    elif how == "speed_nan":
        frame.speed_rpm = math.nan
    elif how == "speed_high":
        frame.speed_rpm = 2e6
    elif how == "load_nan":
        frame.load = math.nan
    elif how == "channel":
        frame.channel = "b"
    elif how == "bad_channel":
        frame.channel = "-b"
    elif how == "asset":
        frame.asset = "other"
    elif how == "stranger":
        frame.asset = "stranger"


@pytest.mark.parametrize("seed", range(40))
def test_check_batch_equals_checking_frame_by_frame(seed: int) -> None:
    rng = np.random.default_rng(seed)
    last: int | None = None if seed % 5 == 0 else int(rng.integers(0, 1000))
    batched, single = (
        _validator(last, max_channels=1 + seed % 2),
        _validator(last, max_channels=1 + seed % 2),
    )
    first = 0 if last is None else last + 1
    for round_ in range(6):
        spoil = None if round_ % 2 == 0 else str(rng.choice(_SPOILERS))
        batch = _batch(rng, first, spoil)
        batched.begin_batch()
        single.begin_batch()
        at_once = [_outcome(r) for r in batched.check_batch(batch)]
        one_by_one = [_outcome(single.check(f)) for f in batch]
        assert at_once == one_by_one, (seed, round_, spoil)
        valid = [o[2] for o in at_once if o[0] == "valid"]
        first = (max(valid) if valid else first) + 1


def test_a_clean_batch_is_checked_as_a_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    """No frame-by-frame decode for a batch that passes, one for each frame of one that does not."""
    calls: list[int] = []
    original = frames_module.decode_frame

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(frames_module, "decode_frame", counted)
    rng = np.random.default_rng(1)
    validator = _validator(None)
    clean = _batch(rng, 0, None)
    results = validator.check_batch(clean)
    assert all(isinstance(r, ValidFrame) for r in results) and not calls
    rows = [r.samples for r in results if isinstance(r, ValidFrame)]
    assert all(row.base is rows[0].base for row in rows)  # one matrix for the batch
    spoiled = _batch(rng, len(clean) * 3, "nan")
    validator.check_batch(spoiled)
    assert len(calls) == len(spoiled)


# -- record encoding ----------------------------------------------------------------------


def _tree(rng: np.random.Generator, depth: int = 0) -> Any:
    kind = int(rng.integers(0, 12 if depth < 4 else 7))
    if kind == 0:
        return float(rng.normal())
    if kind == 1:
        return int(rng.integers(-5, 5))
    if kind == 2:
        return str(rng.choice(["a", "", "x" * 600, "NaN"]))
    if kind == 3:
        return [None, True, False, -0.0, math.nan, math.inf][int(rng.integers(0, 6))]
    if kind == 4:  # a float run, float32-exact or not, maybe long enough to pack
        values = rng.normal(size=int(rng.choice([3, 31, 32, 200])))
        if rng.random() < 0.5:
            values = values.astype(np.float32).astype(np.float64)
        out = values.tolist()
        if rng.random() < 0.2:
            out[0] = -0.0
        if rng.random() < 0.2:
            out[-1] = 1  # an int among the floats: not packed
        return out
    if kind == 5:  # rows of floats
        return rng.normal(size=(int(rng.integers(1, 5)), int(rng.choice([4, 40])))).tolist()
    if kind == 6:  # an encoded array, small or large enough to chunk
        size = int(rng.choice([8, 140_000]))
        raw = rng.normal(size=size // 4).astype("<f4").tobytes()
        import base64

        return {
            "dtype": "float32",
            "shape": [size // 16, 4],
            "data": base64.b64encode(raw).decode(),
        }
    if kind in (7, 8, 9):
        return {f"k{i}": _tree(rng, depth + 1) for i in range(int(rng.integers(0, 5)))}
    if kind == 10:
        return [_tree(rng, depth + 1) for _ in range(int(rng.integers(0, 5)))]
    return {"$packed": "f4", "shape": [1], "data": "AAAAAA==", "more": [0.5] * 40}


@pytest.mark.parametrize("seed", range(60))
def test_one_walk_encodes_as_pack_then_split(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tree = {"root": _tree(rng), "other": [_tree(rng), _tree(rng)]}
    parts_new: dict[str, tuple[str, str]] = {}
    parts_old: dict[str, tuple[str, str]] = {}
    new = record_codec._encode(tree, "", parts_new)
    old = record_codec._split(record_codec.pack(tree), "", parts_old)
    dumps = record_codec.json.dumps
    assert dumps(new, allow_nan=True) == dumps(old, allow_nan=True)
    assert parts_new == parts_old


def test_a_plain_tree_is_walked_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """`pack` (the first of the two walks) no longer runs on a state's tree."""
    calls: list[int] = []
    original = record_codec.pack

    def counted(value: Any) -> Any:
        calls.append(1)
        return original(value)

    monkeypatch.setattr(record_codec, "pack", counted)
    rng = np.random.default_rng(3)
    tree = {"detectors": {f"d{i}": {"state": rng.normal(size=64).tolist()} for i in range(4)}}
    record_codec._encode(tree, "", {})
    assert not calls

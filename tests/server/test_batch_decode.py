"""Decoding a batch at once gives what decoding each frame alone gives, rejections included."""

from __future__ import annotations

import time

import numpy as np

from gearwatch.server.frames import Rejection, StreamValidator, ValidFrame, decode_samples
from gearwatch.v1 import ingest_pb2

SPR = 16


def _frame(
    sequence: int,
    samples: np.ndarray,
    *,
    asset: str = "gb",
    spr: int | None = None,
    **fields: float,
) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=samples.size if spr is None else spr,
        timestamp_unix_nano=int(time.time() * 1e9),
        samples=samples.astype("<f4").tobytes(),
        **fields,
    )


def _mixed_batch() -> list[ingest_pb2.Frame]:
    rng = np.random.default_rng(3)
    good = [rng.normal(size=SPR) for _ in range(6)]
    nan = good[0].copy()
    nan[[2, 5]] = np.nan
    return [
        _frame(0, good[0]),
        _frame(1, nan),  # NON_FINITE, 2 samples named
        _frame(1, good[1]),
        _frame(1, good[2]),  # backwards: 1 is taken by now
        _frame(2, good[3], spr=SPR + 1),  # byte count does not fit
        _frame(3, rng.normal(size=SPR + 4)),  # another length than the asset's
        _frame(4, good[4], speed_rpm=float("nan")),
        _frame(5, good[5], asset="other"),
        _frame(6, good[5], speed_rpm=1000.0, load=0.5),
    ]


def _outcome(result: ValidFrame | Rejection) -> tuple[object, ...]:
    if isinstance(result, Rejection):
        return ("rejected", result.sequence, result.reason, result.message)
    return ("valid", result.sequence, result.samples.tobytes(), result.speed_rpm, result.load)


def _validator() -> StreamValidator:
    return StreamValidator(["gb"], {"gb": None}, lambda asset: None)


def test_check_batch_equals_checking_each_frame() -> None:
    batch = _mixed_batch()
    one_by_one = [_outcome(r) for r in _each(batch)]
    at_once = [_outcome(r) for r in _validator().check_batch(batch)]
    assert at_once == one_by_one
    assert [o[0] for o in at_once].count("valid") == 3


def _each(batch: list[ingest_pb2.Frame]) -> list[ValidFrame | Rejection]:
    validator = _validator()
    return [validator.check(frame) for frame in batch]


def test_a_batch_is_one_read_only_matrix() -> None:
    rows = np.arange(3 * SPR, dtype="<f4").reshape(3, SPR)
    decoded = decode_samples([_frame(i, r) for i, r in enumerate(rows)])
    assert all(d is not None for d in decoded)
    samples = [d.samples for d in decoded if d is not None]
    assert samples[0].base is samples[2].base  # rows of one array, no copy per revolution
    assert not samples[1].flags.writeable
    assert np.array_equal(np.stack(samples), rows.astype(np.float64))

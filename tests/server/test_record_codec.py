"""The stored form of a state: packed float runs read back bit for bit, large values as parts."""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np
import pytest

from gearwatch.server.record_codec import (
    PACK_MIN,
    PART_MIN,
    PartChecksumError,
    decode_record,
    encode_record,
    pack,
    unpack,
)
from gearwatch.server.state import AssetState


def _bits(values: list[float]) -> list[bytes]:
    return [struct.pack("<d", v) for v in values]


def test_float32_exact_values_pack_in_four_bytes_and_read_back_exactly() -> None:
    values = np.random.default_rng(1).normal(size=PACK_MIN).astype(np.float32).tolist()
    packed = pack({"ring": values})
    assert packed["ring"]["$packed"] == "f4"
    assert unpack(packed)["ring"] == values


def test_other_floats_keep_every_bit_nan_infinity_and_minus_zero_included() -> None:
    values = [0.1, -0.0, math.inf, -math.inf, math.nan, 1e300, 5e-324] * PACK_MIN
    packed = pack([values, values])
    assert packed["$packed"] == "f8"
    assert _bits(unpack(packed)[0]) == _bits(values)


@pytest.mark.parametrize(
    "value",
    [
        [1, 2.0] * PACK_MIN,  # ints must read back as ints
        [True, 1.0] * PACK_MIN,
        [None, 1.0] * PACK_MIN,
        [[1.0], [2.0, 3.0]] * PACK_MIN,  # ragged
        [1.0] * (PACK_MIN - 1),  # short: JSON is as small
    ],
)
def test_anything_but_a_run_of_floats_stays_json(value: list[Any]) -> None:
    assert pack(value) == value
    assert json.dumps(unpack(pack(value))) == json.dumps(value)


def _state(**faults: Any) -> AssetState:
    return AssetState("gb", learn_revolutions=5, revolutions=3, sensor_faults=faults)


def test_a_large_value_becomes_a_part_named_in_the_row_with_its_sha256() -> None:
    state = _state(calibration="x" * PART_MIN, small=[1.0, 2.0])
    encoded = encode_record(state)
    assert list(encoded.parts) == ["/sensor_faults/calibration"]
    _, digest = encoded.parts["/sensor_faults/calibration"]
    assert digest in encoded.text and "x" * 64 not in encoded.text
    bodies = {path: body for path, (body, _) in encoded.parts.items()}
    assert decode_record("gb", encoded.text, bodies) == state


def test_a_changed_or_missing_part_is_refused() -> None:
    encoded = encode_record(_state(calibration="x" * PART_MIN))
    with pytest.raises(PartChecksumError, match="missing"):
        decode_record("gb", encoded.text, {})
    changed = {"/sensor_faults/calibration": json.dumps("y" + "x" * (PART_MIN - 1))}
    with pytest.raises(PartChecksumError, match="fails its sha256"):
        decode_record("gb", encoded.text, changed)


def test_plain_state_json_of_schema_2_still_reads() -> None:
    state = _state(levels=[0.5] * 100)
    assert decode_record("gb", state.to_json()) == state

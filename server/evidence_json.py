"""Evidence as strict JSON records: what a detector's ``evidence()`` gives, made plottable data.

The records `gearwatch.server.evidence.EvidenceStore` keeps (flags, trends,
summaries) travel in the Admin service's ``Evidence`` response and are read by
``gearwatch inspect`` and the status page, so they are plain JSON: numpy
arrays and scalars converted, NaN and infinity as null, numeric arrays rounded
to `SIGNIFICANT_DIGITS` (plots, not arithmetic), which halves their text. Both
the flagged records and the score trends (`gearwatch.server.evidence_trend`)
are encoded here, so they follow one set of rules and name their asset and
channel the same way (`record_identity`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.server.frames import split_channel_key

__all__ = [
    "SIGNIFICANT_DIGITS",
    "decode_records",
    "encode_record",
    "finite_or_none",
    "json_array",
    "plain",
    "record_identity",
]

SIGNIFICANT_DIGITS = 7
"""Arrays are rounded to this many digits of their largest magnitude: plots, not arithmetic."""


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float, or None if it is NaN or infinite (strict JSON has neither)."""
    number = float(value)
    return number if math.isfinite(number) else None


def json_array(values: NDArray[Any]) -> list[Any]:
    """A numeric array as a list, rounded (`SIGNIFICANT_DIGITS`), NaN and Inf as None."""
    if values.dtype == np.bool_:
        return [bool(v) for v in values.ravel()]
    if np.issubdtype(values.dtype, np.integer):
        return [int(v) for v in values.ravel()]
    floats = np.asarray(values, dtype=np.float64).ravel()
    finite = np.isfinite(floats)
    biggest = float(np.max(np.abs(floats[finite]))) if finite.any() else 0.0
    if biggest > 0:
        floats = np.round(floats, SIGNIFICANT_DIGITS - 1 - math.floor(math.log10(biggest)))
    out: list[Any] = floats.tolist()
    if not finite.all():
        out = [v if ok else None for v, ok in zip(out, finite.tolist(), strict=True)]
    return out


def _numbers(items: Sequence[Any]) -> bool:
    return bool(items) and all(
        isinstance(v, int | float | np.number) and not isinstance(v, bool | np.bool_) for v in items
    )


def plain(value: Any) -> Any:
    """``value`` as strict-JSON data: numpy arrays and scalars converted, NaN as None.

    Numeric arrays (and lists of numbers) are rounded to `SIGNIFICANT_DIGITS`
    of their largest magnitude, which halves their JSON; scalars keep full
    precision. Raises `TypeError` for anything JSON cannot hold.

    Examples
    --------
    >>> plain({"tsa": np.array([1.0, np.nan, 0.123456789]), "teeth": np.int64(20)})
    {'tsa': [1.0, None, 0.123457], 'teeth': 20}
    """
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"an array of {value.dtype} is not JSON data")
        return json_array(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return finite_or_none(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        if _numbers(value) and any(isinstance(v, float | np.floating) for v in value):
            return json_array(np.asarray(value, dtype=np.float64))
        return [plain(v) for v in value]
    raise TypeError(f"{type(value).__name__} is not JSON data")


def encode_record(record: Mapping[str, Any]) -> bytes:
    """A record as compact UTF-8 JSON (it must already be `plain`)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_records(records: Sequence[bytes]) -> list[dict[str, Any]]:
    """The records of an ``Evidence`` response, as dicts."""
    return [json.loads(r) for r in records]


def record_identity(key: str) -> dict[str, str]:
    """The ``asset`` and ``channel`` fields of a record kept under ``key``.

    The store is keyed per pipeline (`gearwatch.server.frames.channel_key`:
    ``ASSET#CHANNEL`` for a non-default channel), but a record names the asset
    by its own id, as operators and ``gearwatch inspect`` know it, and the
    channel apart ("" for the default one), as the metrics do.
    """
    asset, channel = split_channel_key(key)
    return {"asset": asset, "channel": channel}

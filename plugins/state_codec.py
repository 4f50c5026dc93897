"""Arrays in a detector's plain-data state: small ones as lists, bulky ones as base64.

A detector state must be JSON-compatible. Short vectors (filter coefficients,
filter memory) are stored as lists of floats, which JSON round-trips exactly.
Bulky buffers (learning revolutions, a window of revolutions) are stored as
base64 of little-endian bytes: a third of the size of a float list, and exact.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError

__all__ = ["decode_array", "decode_vector", "encode_array"]

_DTYPES = {"float32": "<f4", "float64": "<f8"}


def encode_array(array: NDArray[Any], dtype: str = "float64") -> dict[str, Any]:
    """Encode ``array`` as ``{"dtype", "shape", "data"}`` with base64 data."""
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    raw = np.ascontiguousarray(array, dtype=_DTYPES[dtype]).tobytes()
    return {"dtype": dtype, "shape": list(array.shape), "data": base64.b64encode(raw).decode()}


def decode_array(encoded: Mapping[str, Any]) -> NDArray[np.float64]:
    """Decode `encode_array` output to float64; raises `StateError` if malformed."""
    try:
        dtype = _DTYPES[encoded["dtype"]]
        shape = tuple(int(s) for s in encoded["shape"])
        raw = base64.b64decode(encoded["data"], validate=True)
        array = np.frombuffer(raw, dtype=dtype).reshape(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise StateError(f"encoded array is malformed: {exc}") from exc
    return array.astype(np.float64)


def decode_vector(values: Any, length: int | None = None) -> NDArray[np.float64]:
    """A list of floats from a state, checked for finiteness and (optionally) length."""
    try:
        vector = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise StateError(f"expected a list of numbers, got {values!r}") from exc
    if vector.ndim != 1 or (length is not None and vector.shape[0] != length):
        raise StateError(f"expected a vector of length {length}, got shape {vector.shape}")
    if not np.isfinite(vector).all():
        raise StateError("vector holds NaN or Inf")
    return vector

"""Streaming time-synchronous average (TSA) over the last N revolutions.

Averaging N angularly sampled revolutions keeps what repeats every revolution
of the monitored shaft (its gear's meshing pattern, a local tooth fault) and
shrinks everything else (other shafts, noise) by 1/N in variance. The average
here slides: every revolution gets the TSA of the window that ends with it, at
O(p) cost per revolution from a running sum over a ring buffer of the last N
revolutions.

State is the ring (``window · samples_per_rev`` floats: 16 × 1200 is 19 200
floats, about 150 kB in memory and some 400 kB as JSON), the running sum and the
count of revolutions seen.
"""

from __future__ import annotations

import base64
import binascii
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["SynchronousAverager", "pack_array", "unpack_array"]


def pack_array(array: NDArray[np.float64]) -> dict[str, Any]:
    """``{"dtype", "shape", "data"}``, base64 little-endian, float32 when that is exact.

    Examples
    --------
    >>> pack_array(np.array([0.5, 2.0]))["dtype"], pack_array(np.array([0.1]))["dtype"]
    ('<f4', '<f8')
    >>> unpack_array(pack_array(np.array([[0.1, 3.0]]))).tolist()
    [[0.1, 3.0]]
    """
    narrow = array.astype("<f4")
    dtype = "<f4" if np.array_equal(narrow.astype(np.float64), array) else "<f8"
    raw = (narrow if dtype == "<f4" else array.astype("<f8")).tobytes()
    return {"dtype": dtype, "shape": list(array.shape), "data": base64.b64encode(raw).decode()}


def unpack_array(packed: Any) -> NDArray[np.float64]:
    """`pack_array` output (or a plain nested list, as older states hold) as float64.

    Raises `ValueError` if it is malformed.
    """
    if not isinstance(packed, Mapping):
        return np.asarray(packed, dtype=np.float64)
    try:
        dtype = {"<f4": "<f4", "<f8": "<f8"}[packed["dtype"]]
        shape = tuple(int(n) for n in packed["shape"])
        data = base64.b64decode(packed["data"], validate=True)
        return np.frombuffer(data, dtype=dtype).reshape(shape).astype(np.float64)
    except (KeyError, TypeError, ValueError, binascii.Error) as exc:
        raise ValueError(f"packed array is malformed: {exc}") from None


class SynchronousAverager:
    """Sliding TSA of the last ``window`` revolutions, updated a block at a time.

    Parameters
    ----------
    window : int
        Revolutions averaged, N ≥ 1.
    samples_per_rev : int
        Samples in one revolution, p ≥ 1 (every row of a block is one revolution).

    Notes
    -----
    The running sum ``S ← S + x_new − x_old`` rounds at every step, and the
    rounding does not cancel when ``x_old`` leaves the window: the error of a
    running sum is a random walk that grows without bound over an asset's life
    (10⁹ revolutions is a few years at 20 Hz), and one large transient is
    absorbed for good (``(1e16 + 1) − 1e16 == 0``). So every ``window``
    updates the sum is recomputed exactly from the ring. That costs one
    ``window · p`` sum per ``window`` revolutions, O(p) per revolution
    amortised, and bounds the error to what ``window`` updates can accumulate.
    The recomputation points are counted from the first revolution, not per
    block, so results do not depend on how the stream is cut into blocks.

    Examples
    --------
    >>> avg = SynchronousAverager(window=2, samples_per_rev=3)
    >>> avg.update(np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0], [5.0, 5.0, 5.0]]))
    array([[1. , 2. , 3. ],
           [2. , 2. , 2. ],
           [4. , 3.5, 3. ]])
    >>> avg.count, avg.ready
    (2, True)
    """

    def __init__(self, *, window: int, samples_per_rev: int) -> None:
        for name, value in (("window", window), ("samples_per_rev", samples_per_rev)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1; got {value!r}")
        self.window = int(window)
        self.samples_per_rev = int(samples_per_rev)
        self._ring = np.zeros((self.window, self.samples_per_rev))
        self._sum = np.zeros(self.samples_per_rev)
        self._seen = 0

    @property
    def count(self) -> int:
        """Revolutions in the current average: those seen, capped at ``window``."""
        return min(self._seen, self.window)

    @property
    def seen(self) -> int:
        """Revolutions seen since the start (or the last :meth:`reset`), uncapped."""
        return self._seen

    @property
    def ready(self) -> bool:
        """Whether the average is over a full window."""
        return self._seen >= self.window

    def reset(self) -> None:
        """Forget every revolution, as if just constructed."""
        self._ring.fill(0.0)
        self._sum.fill(0.0)
        self._seen = 0

    def update(self, block: ArrayLike) -> NDArray[np.float64]:
        """Add revolutions; return the TSA ending at each of them.

        Parameters
        ----------
        block : array_like, shape (n_revs, samples_per_rev)
            New revolutions, oldest first.

        Returns
        -------
        ndarray, shape (n_revs, samples_per_rev)
            Row i is the mean of the last ``window`` revolutions up to and
            including row i (of fewer, while fewer have been seen).

        Raises
        ------
        ValueError
            If the block is not 2-D with ``samples_per_rev`` columns or holds
            NaN or infinity; the state is then unchanged.
        """
        rows = np.asarray(block, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.samples_per_rev:
            raise ValueError(
                f"block must have shape (n_revs, {self.samples_per_rev}); got {np.shape(block)}"
            )
        if not np.isfinite(rows).all():
            bad = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
            raise ValueError(f"block row {bad} holds NaN or infinity; no revolution was added")
        out = np.empty_like(rows)
        start = 0
        while start < len(rows):
            start += self._segment(rows[start:], out[start:])
        return out

    def _segment(self, rows: NDArray[np.float64], out: NDArray[np.float64]) -> int:
        """Add rows up to the next exact recomputation of the sum; return how many were added.

        Within a segment the ring slots written are contiguous and none is
        written twice, so the revolution leaving the window for each new row is
        still in the ring (or is a zero slot while the ring fills), and the
        whole segment is one running sum.
        """
        w = self.window
        slot = self._seen % w
        n = min(len(rows), w - slot)
        new = rows[:n]
        sums = out[:n]
        np.subtract(new, self._ring[slot : slot + n], out=sums)
        # A running sum row by row: the same additions in the same order however
        # the stream is cut. (np.cumsum along axis 0 is ~4x slower than this loop.)
        np.add(sums[0], self._sum, out=sums[0])
        for i in range(1, n):
            np.add(sums[i - 1], sums[i], out=sums[i])
        self._ring[slot : slot + n] = new
        before = self._seen
        self._seen += n
        if self._seen % w == 0:
            sums[-1] = self._ring.sum(axis=0)
        self._sum[:] = sums[-1]
        if before >= w:  # the usual case: every row averages a full window
            sums *= 1.0 / w
        else:
            counts = np.minimum(np.arange(before + 1, before + n + 1), w)
            sums *= (1.0 / counts)[:, None]
        return n

    def state_dict(self) -> dict[str, Any]:
        """The state as plain JSON-able Python: ints and packed arrays.

        ``ring`` is ``window × samples_per_rev`` floats: packed (`pack_array`)
        rather than a list of decimals, because it changes with every
        revolution and a server persists it with every batch (as float32 when
        that is exact, as it is for revolutions from the wire). ``sum`` is
        saved rather than recomputed so a restored averager continues bit for
        bit.
        """
        return {
            "window": self.window,
            "samples_per_rev": self.samples_per_rev,
            "seen": self._seen,
            "ring": pack_array(self._ring),
            "sum": pack_array(self._sum),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> SynchronousAverager:
        """Rebuild an averager from :meth:`state_dict` output.

        Raises
        ------
        ValueError
            If a key is missing or an array has the wrong shape or non-finite values.
        """
        try:
            averager = cls(window=state["window"], samples_per_rev=state["samples_per_rev"])
            seen = state["seen"]
            ring = unpack_array(state["ring"])
            total = unpack_array(state["sum"])
        except KeyError as missing:
            raise ValueError(f"averager state lacks key {missing}") from None
        if isinstance(seen, bool) or not isinstance(seen, int) or seen < 0:
            raise ValueError(f"state 'seen' must be an integer >= 0; got {seen!r}")
        if ring.shape != averager._ring.shape or total.shape != averager._sum.shape:
            raise ValueError(
                f"state arrays have shapes ring {ring.shape}, sum {total.shape}; expected "
                f"{averager._ring.shape} and {averager._sum.shape}"
            )
        if not (np.isfinite(ring).all() and np.isfinite(total).all()):
            raise ValueError("state arrays hold NaN or infinity")
        averager._ring[:] = ring
        averager._sum[:] = total
        averager._seen = seen
        return averager

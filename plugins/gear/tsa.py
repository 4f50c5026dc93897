"""Streaming time-synchronous average (TSA) over the last N revolutions.

Averaging N angularly sampled revolutions keeps what repeats every revolution
of the monitored shaft (its gear's meshing pattern, a local tooth fault) and
shrinks everything else (other shafts, noise) by 1/N in variance. The average
here slides: every revolution gets the TSA of the window that ends with it, at
O(p) cost per revolution from a running sum over a ring buffer of the last N
revolutions.

State is the ring (``window · samples_per_rev`` floats: 16 × 1200 is 19 200
floats, about 150 kB in memory and some 100 kB packed), the running sum and the
count of revolutions seen.

A stream that needs the TSA only every ``step ≥ window`` revolutions (the
indicator streams in monitoring) needs no ring: the windows it averages do not
overlap, so `BlockAverager` keeps one partial sum of the revolutions since the
start of the next window, one vector instead of ``window``. `computation_points`
says where both compute, counted from the first revolution.
"""

from __future__ import annotations

import base64
import binascii
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "BlockAverager",
    "SynchronousAverager",
    "computation_points",
    "pack_array",
    "unpack_array",
]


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


def computation_points(first: int, rows: int, *, window: int, step: int) -> NDArray[np.bool_]:
    """Which of ``rows`` revolutions, the first of them number ``first`` (1-based), are computed.

    A stream computes on the TSA when the window is first full and every
    ``step`` revolutions after: at counts c ≥ ``window`` with
    (c − ``window``) mod ``step`` = 0. Counted from the first revolution, so
    how the stream is cut into blocks does not move them.

    Examples
    --------
    >>> computation_points(3, 5, window=4, step=2).tolist()
    [False, True, False, True, False]
    """
    counts = np.arange(first, first + rows)
    due: NDArray[np.bool_] = (counts >= window) & ((counts - window) % step == 0)
    return due


def _check_positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1; got {value!r}")


def _checked_rows(block: ArrayLike, samples_per_rev: int) -> NDArray[np.float64]:
    """``block`` as float64 revolutions; `ValueError` before anything is added if it is bad."""
    rows = np.asarray(block, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != samples_per_rev:
        raise ValueError(
            f"block must have shape (n_revs, {samples_per_rev}); got {np.shape(block)}"
        )
    if not np.isfinite(rows).all():
        bad = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
        raise ValueError(f"block row {bad} holds NaN or infinity; no revolution was added")
    return rows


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
        _check_positive("window", window)
        _check_positive("samples_per_rev", samples_per_rev)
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

    def last(self, revolutions: int) -> NDArray[np.float64]:
        """The last ``revolutions`` revolutions taken in, oldest first (a copy).

        What a `BlockAverager` taking over the stream needs: the revolutions
        the next window already holds. At most `count` (the ring holds no
        more); `ValueError` otherwise.

        Examples
        --------
        >>> avg = SynchronousAverager(window=2, samples_per_rev=1)
        >>> _ = avg.update(np.array([[1.0], [2.0], [3.0]]))
        >>> avg.last(2).ravel().tolist()
        [2.0, 3.0]
        """
        if isinstance(revolutions, bool) or not isinstance(revolutions, int | np.integer):
            raise ValueError(f"revolutions must be an integer; got {revolutions!r}")
        if not 0 <= revolutions <= self.count:
            raise ValueError(f"revolutions must be in [0, {self.count}]; got {revolutions}")
        slots = np.arange(self._seen - revolutions, self._seen) % self.window
        held: NDArray[np.float64] = self._ring[slots]
        return held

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
        rows = _checked_rows(block, self.samples_per_rev)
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


class BlockAverager:
    """The TSA of ``window`` revolutions every ``step ≥ window``, from one partial sum.

    The TSA is wanted only at the computation points (`computation_points`).
    With ``step ≥ window`` the window ending at one point starts after the
    previous point, so each revolution is needed at most once, by the next
    point, and only if it lies within ``window`` revolutions of it. The sum of
    those taken in so far (`count` of them) replaces `SynchronousAverager`'s
    ring: the state is one vector rather than ``window``, and none at all
    while the sum is empty (at a point, and between windows when
    ``step > window``).

    Each window's sum starts from zero and adds its revolutions one at a time,
    oldest first: the order `SynchronousAverager` sums its ring in when it
    recomputes its running sum, which it does exactly at the points when
    ``step`` is a multiple of ``window``. There (the default, step = window)
    the TSAs are bit for bit the sliding averager's; at other steps they agree
    to rounding (about 1e-16 relative). How the stream is cut changes nothing.

    Parameters
    ----------
    window : int
        Revolutions averaged, N ≥ 1.
    step : int
        Revolutions between computation points, ≥ ``window``.
    samples_per_rev : int
        Samples in one revolution, p ≥ 1.

    Examples
    --------
    >>> avg = BlockAverager(window=2, step=3, samples_per_rev=2)
    >>> tsa, computed = avg.update(np.arange(12.0).reshape(6, 2))
    >>> computed.tolist()
    [False, True, False, False, True, False]
    >>> tsa.tolist()
    [[1.0, 2.0], [7.0, 8.0]]
    >>> avg.seen, avg.count
    (6, 0)
    """

    def __init__(self, *, window: int, step: int, samples_per_rev: int) -> None:
        _check_positive("window", window)
        _check_positive("step", step)
        _check_positive("samples_per_rev", samples_per_rev)
        if step < window:
            raise ValueError(
                f"step={step} is below window={window}: the windows would overlap, which "
                "needs the sliding SynchronousAverager"
            )
        self.window, self.step = int(window), int(step)
        self.samples_per_rev = int(samples_per_rev)
        self._sum = np.zeros(self.samples_per_rev)
        self._seen = 0

    @classmethod
    def following(cls, averager: SynchronousAverager, *, step: int) -> BlockAverager:
        """A block averager that continues ``averager``'s stream from its next revolution.

        Its partial sum is made of the revolutions at the end of the ring
        that the next window holds (fewer than ``window``), added as they
        would have been one at a time, so the TSAs from here on are those a
        block averager fed from the first revolution gives.
        """
        block = cls(window=averager.window, step=step, samples_per_rev=averager.samples_per_rev)
        block._seen = averager.seen
        for row in averager.last(block.count):
            np.add(block._sum, row, out=block._sum)
        return block

    @property
    def seen(self) -> int:
        """Revolutions seen since the start of the stream (the sliding averager's included)."""
        return self._seen

    @property
    def count(self) -> int:
        """Revolutions in the partial sum: those seen that the next point's window holds.

        A function of `seen` alone, so the state need not (and cannot
        contradict it to) say it.
        """
        following = self._seen + 1
        if following <= self.window:
            upcoming = self.window
        else:
            upcoming = self.window + -(-(following - self.window) // self.step) * self.step
        return max(0, self._seen - (upcoming - self.window))

    def update(self, block: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Add revolutions; return the TSA at each computation point among them, and where.

        Parameters
        ----------
        block : array_like, shape (n_revs, samples_per_rev)
            New revolutions, oldest first.

        Returns
        -------
        tsa : ndarray, shape (points, samples_per_rev)
            The mean of the ``window`` revolutions ending at each point, in order.
        computed : ndarray of bool, shape (n_revs,)
            Which revolutions are points (`computation_points`).

        Raises
        ------
        ValueError
            As `SynchronousAverager.update`; the state is then unchanged.
        """
        rows = _checked_rows(block, self.samples_per_rev)
        w, first = self.window, self._seen + 1
        computed = computation_points(first, len(rows), window=w, step=self.step)
        counts = np.arange(first, first + len(rows))
        # (w - c) mod step is how far revolution c is from the next point at or after it
        wanted = (w - counts) % self.step < w
        out = np.empty((int(computed.sum()), self.samples_per_rev))
        done = 0
        for i in np.flatnonzero(wanted):
            np.add(self._sum, rows[i], out=self._sum)
            if computed[i]:
                np.multiply(self._sum, 1.0 / w, out=out[done])
                done += 1
                self._sum.fill(0.0)
        self._seen += len(rows)
        return out, computed

    def state_dict(self) -> dict[str, Any]:
        """The state as plain JSON-able Python: ints and the packed partial sum.

        ``sum`` is ``None`` while it is empty (it is then zero), so between
        windows, and after a point, the state holds no array at all.
        """
        return {
            "window": self.window,
            "step": self.step,
            "samples_per_rev": self.samples_per_rev,
            "seen": self._seen,
            "sum": pack_array(self._sum) if self.count else None,
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> BlockAverager:
        """Rebuild a block averager from :meth:`state_dict` output.

        Raises
        ------
        ValueError
            If a key is missing, ``seen`` is not a count, or ``sum`` is absent
            with revolutions pending (present without), of the wrong shape or
            not finite.
        """
        try:
            averager = cls(
                window=state["window"],
                step=state["step"],
                samples_per_rev=state["samples_per_rev"],
            )
            seen, packed = state["seen"], state["sum"]
        except KeyError as missing:
            raise ValueError(f"block averager state lacks key {missing}") from None
        if isinstance(seen, bool) or not isinstance(seen, int) or seen < 0:
            raise ValueError(f"state 'seen' must be an integer >= 0; got {seen!r}")
        averager._seen = seen
        if (packed is None) != (averager.count == 0):
            raise ValueError(
                f"state 'sum' is {'missing' if packed is None else 'present'} with "
                f"{averager.count} revolutions pending"
            )
        if packed is not None:
            total = unpack_array(packed)
            if total.shape != averager._sum.shape or not np.isfinite(total).all():
                raise ValueError(
                    f"state 'sum' has shape {total.shape} or non-finite values; expected "
                    f"{averager._sum.shape} finite"
                )
            averager._sum[:] = total
        return averager

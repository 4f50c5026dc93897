"""The streaming front end every gear detector shares: the TSA, hop, indicator values.

`IndicatorStream` averages the last ``window`` revolutions and, every ``hop``
revolutions once the window is full, transforms the TSA
(`~gearwatch.plugins.gear.gear_signals`) and computes the named indicators on
it. The revolutions in between repeat the last computed values: the TSA moves
by 1/``window`` of its content per revolution, so a value per revolution
would mostly restate the previous one, and the transform (≈ 0.1–0.2 ms for
one 1,200-sample TSA) is what the per-revolution budget cannot afford. The
computation points are counted from the first revolution, so how the stream
is cut into blocks changes nothing. Revolutions before the window is full get
NaN.

**Two averagers.** Learning computes at every revolution (``hop=1``), on a
sliding TSA: a `~gearwatch.plugins.gear.SynchronousAverager` and its ring of
the last ``window`` revolutions. Monitoring with ``hop ≥ window`` (the
default, 16 and 16) averages windows that do not overlap, and a ring whose
content changes every revolution would be persisted with every batch
(≈ 100 kB per asset at 16 × 1,200 samples) for nothing: at the first update
with a step ≥ ``window`` the stream hands over to a
`~gearwatch.plugins.gear.tsa.BlockAverager` (one partial sum, its state at
most one vector) and keeps it. The values are those of the sliding TSA (bit
for bit when the step is a multiple of ``window``, to rounding otherwise).
There is no way back: a stream in monitoring never learns again (relearning
builds a new detector), and a smaller step afterwards is refused.

The indicators it knows (`INDICATORS`), all from `gearwatch.plugins.gear`:

========================  ==========================================  ===========
name                      value                                       needs teeth
========================  ==========================================  ===========
``fm0``                   FM0 of the TSA over the mesh harmonics      yes
``fm4``                   FM4 of the difference signal                no
``m6a``, ``m8a``          M6A, M8A of the difference signal           no
``energy_ratio``          rms(difference) / rms(regular)              yes
``sideband_level``        sideband level factor about the mesh        yes
``tsa_rms``               RMS of the TSA (AC part)                    no
``tsa_crest``             crest factor of the TSA (AC part)           no
``tsa_kurtosis``          kurtosis of the TSA (AC part)               no
``residual_kurtosis``     m4/m2² of the residual signal               no
``residual_m2``, ``_m4``  variance, 4th moment of the residual (NA4)  no
``envelope_m2``, ``_m4``  the same of the mesh-band envelope (NB4)    yes
========================  ==========================================  ===========

Without ``teeth`` the regular signal is the shaft orders ``1..shaft_harmonics``
alone, so the residual and difference signals are the TSA without them (and
still hold the mesh harmonics).

`IndicatorStream.evidence` gives what a vibration analyst reads when a
detector on the stream alarms: the TSA (the current one while sliding, that of
the last computation point once in blocks), its residual and difference
signals, the order spectrum and the orders it was cut at, and the last values.
It is computed only when asked (the server asks for flagged revolutions, rate
limited: `gearwatch.server.evidence`), never per revolution.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError
from gearwatch.plugins.gear import (
    SynchronousAverager,
    central_moments,
    envelope_about_mesh,
    gear_signals,
)
from gearwatch.plugins.gear.indicator_set import (
    SET_INDICATOR_ORDER,
    SET_INDICATORS,
    indicator_set,
)
from gearwatch.plugins.gear.tsa import (
    BlockAverager,
    computation_points,
    unpack_array,
)

__all__ = [
    "INDICATORS",
    "MAX_EVIDENCE_ORDER",
    "MAX_EVIDENCE_SAMPLES",
    "NEED_TEETH",
    "IndicatorStream",
    "check_int",
    "check_stream_params",
]

NEED_TEETH = frozenset({"fm0", "energy_ratio", "sideband_level", "envelope_m2", "envelope_m4"})
"""Indicators that are defined only about the mesh order, so only with ``teeth``."""

INDICATORS = (*SET_INDICATOR_ORDER, "envelope_m2", "envelope_m4")
"""Every value `IndicatorStream` can compute, in a fixed order: the stacked set, then the rest."""

MAX_EVIDENCE_SAMPLES = 4096
"""Longest signal `IndicatorStream.evidence` gives; longer revolutions are reduced for display.

1,200 samples (the paper's bench) pass whole. A 262,144-sample revolution
would make each signal some 2.5 MB of JSON, more than the server keeps for a
record, so it is cut into buckets that each keep their largest-magnitude
sample: an impact stays visible, which every-n-th-sample decimation would lose.
"""

MAX_EVIDENCE_ORDER = 2048
"""Highest order of the spectrum in `IndicatorStream.evidence` (all of it up to p/2 = 2048)."""


def check_int(name: str, value: Any, *, minimum: int, optional: bool = False) -> None:
    """Raise `ValueError` unless ``value`` is an int ≥ ``minimum`` (or ``None`` if ``optional``)."""
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        extra = " (or null)" if optional else ""
        raise ValueError(f"{name} must be an integer >= {minimum}{extra}, got {value!r}")


def check_stream_params(
    window: int, hop: int, teeth: int | None, shaft_harmonics: int, sidebands: int
) -> None:
    """Raise `ValueError` for a window, hop or mesh description a TSA stream cannot use.

    The mesh order must lie above the shaft orders, or the regular signal
    would take the mesh out as a shaft order.
    """
    check_int("window", window, minimum=1)
    check_int("hop", hop, minimum=1)
    check_int("teeth", teeth, minimum=2, optional=True)
    check_int("shaft_harmonics", shaft_harmonics, minimum=0)
    check_int("sidebands", sidebands, minimum=0)
    if teeth is not None and teeth <= shaft_harmonics:
        raise ValueError(
            f"teeth={teeth} is not above shaft_harmonics={shaft_harmonics}: the mesh order "
            "would be removed as a shaft order; lower shaft_harmonics"
        )


class IndicatorStream:
    """TSA of ``window`` revolutions and the named indicators every ``hop``.

    Sliding while updated with a step below ``window``, in blocks from the
    first update with a step at or above it (see the module docstring).

    Parameters
    ----------
    names : iterable of str
        Indicators to compute, from `INDICATORS`.
    window : int
        Revolutions in the TSA, ≥ 1.
    hop : int
        Revolutions between computations, ≥ 1.
    teeth : int or None
        Tooth count of the gear on the monitored shaft; required by `NEED_TEETH`.
    shaft_harmonics, sidebands : int
        As in `~gearwatch.plugins.gear.gear_signals`.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> s = IndicatorStream(["fm4", "tsa_rms"], window=4, hop=2, teeth=None)
    >>> values, computed = s.update(rng.standard_normal((7, 64)))
    >>> computed.tolist()
    [False, False, False, True, False, True, False]
    >>> bool(np.isnan(values["fm4"][2])), bool(values["fm4"][4] == values["fm4"][3])
    (True, True)
    """

    def __init__(
        self,
        names: Iterable[str],
        *,
        window: int,
        hop: int,
        teeth: int | None,
        shaft_harmonics: int = 10,
        sidebands: int = 1,
    ) -> None:
        self.names = tuple(names)
        unknown = sorted(set(self.names) - set(INDICATORS))
        if unknown:
            raise ValueError(f"unknown indicators {unknown} (known: {', '.join(INDICATORS)})")
        check_stream_params(window, hop, teeth, shaft_harmonics, sidebands)
        needing = sorted(set(self.names) & NEED_TEETH)
        if teeth is None and needing:
            raise ValueError(
                f"{', '.join(needing)}: defined about the mesh order, so needs the tooth count of "
                "the monitored gear: set teeth"
            )
        self.window, self.hop, self.teeth = window, hop, teeth
        self.shaft_harmonics, self.sidebands = shaft_harmonics, sidebands
        self._averager: SynchronousAverager | None = None  # while sliding
        self._block: BlockAverager | None = None  # from the first step >= window on
        # the evidence TSA: after the last revolution while sliding, at the last point in blocks
        self._tsa: NDArray[np.float64] | None = None
        self._tsa_revolutions = 0  # how many revolutions self._tsa averages
        self._last = np.full(len(self.names), np.nan)
        self._wanted = frozenset(self.names)

    @property
    def seen(self) -> int:
        """Revolutions taken in so far."""
        if self._block is not None:
            return self._block.seen
        return 0 if self._averager is None else self._averager.seen

    @property
    def in_blocks(self) -> bool:
        """Whether the stream has handed over to the block averager (for good)."""
        return self._block is not None

    def update(
        self, block: NDArray[np.float64], *, hop: int | None = None
    ) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.bool_]]:
        """Take in revolutions; return each indicator per revolution and where it was computed.

        ``hop`` overrides the configured hop for this call (learning computes
        at every revolution). Values are NaN until the window is full. The
        first call with a step ≥ ``window`` hands the stream over to the block
        averager; a step below ``window`` after that raises `ValueError`.
        """
        values, computed = self.update_rows(block, hop=hop)
        return {n: values[:, i] for i, n in enumerate(self.names)}, computed

    def update_rows(
        self, block: NDArray[np.float64], *, hop: int | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """As `update`, the values as one array: a row per revolution, a column per name."""
        step = self.hop if hop is None else hop
        if self._block is None and step < self.window:
            tsa, computed = self._slide(block, step)
        else:
            tsa, computed = self._average_blocks(block, step)
        return self._values(tsa, computed), computed

    def _slide(
        self, block: NDArray[np.float64], step: int
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """The sliding TSA at the computation points among ``block``'s rows, and where they are."""
        rows, p = block.shape
        if self._averager is None:
            self._averager = SynchronousAverager(window=self.window, samples_per_rev=p)
        first = self._averager.seen + 1  # 1-based count of the block's first revolution
        tsa = self._averager.update(block)
        if rows:
            self._tsa, self._tsa_revolutions = tsa[-1].copy(), self._averager.count
        computed = computation_points(first, rows, window=self.window, step=step)
        return tsa[computed], computed

    def _average_blocks(
        self, block: NDArray[np.float64], step: int
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """As `_slide`, from the block averager; the first call hands the stream over to it.

        The hand-over is kept only once the block is in, so a refused block
        leaves the stream as it was, sliding.
        """
        averager = self._block
        if averager is None:
            averager = self._hand_over(step, block.shape[1])
        elif step != averager.step:
            raise ValueError(
                f"the stream computes every {averager.step} revolutions from one partial sum "
                f"and keeps no ring to compute every {step} (learning again takes a new detector)"
            )
        tsa, computed = averager.update(block)
        self._block, self._averager = averager, None
        if tsa.shape[0]:
            self._tsa, self._tsa_revolutions = tsa[-1].copy(), self.window
        return tsa, computed

    def _hand_over(self, step: int, samples_per_rev: int) -> BlockAverager:
        """A block averager continuing the sliding one (or starting the stream, if none)."""
        if self._averager is None:
            return BlockAverager(window=self.window, step=step, samples_per_rev=samples_per_rev)
        return BlockAverager.following(self._averager, step=step)

    def _values(self, tsa: NDArray[np.float64], computed: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Each indicator per revolution: computed on ``tsa`` where ``computed``, else carried."""
        # row 0 the values carried in, then one row per point of this block
        values = np.empty((tsa.shape[0] + 1, len(self.names)))
        values[0] = self._last
        if tsa.shape[0]:
            values[1:] = self.compute(tsa)
            self._last = values[-1].copy()
        # each revolution repeats the last point at or before it: the n-th of the block, or
        # none (0, the values carried in)
        out: NDArray[np.float64] = values[np.cumsum(computed)]
        return out

    def compute(self, tsa: NDArray[np.float64]) -> NDArray[np.float64]:
        """The indicators of TSA rows, shape (rows, len(names)), in ``names`` order.

        One `~gearwatch.plugins.gear.gear_signals` transform, then the wanted
        indicators together (`~gearwatch.plugins.gear.indicator_set`: the
        expressions of their functions in `gearwatch.plugins.gear`, equal bit
        for bit, in a few calls over stacked signals), so a definition lives
        in one place.
        """
        names = self._wanted
        s = gear_signals(
            tsa, teeth=self.teeth, shaft_harmonics=self.shaft_harmonics, sidebands=self.sidebands
        )
        got = indicator_set(s, names & SET_INDICATORS, teeth=self.teeth)
        if names & {"envelope_m2", "envelope_m4"}:
            assert self.teeth is not None
            env = envelope_about_mesh(s.tsa, teeth=self.teeth, sidebands=self.sidebands)
            got["envelope_m2"], got["envelope_m4"] = central_moments(env)
        return np.stack([got[n] for n in self.names], axis=1)

    def last_values(self) -> dict[str, float]:
        """The values computed last, by name (NaN before the window is first full)."""
        return {n: float(v) for n, v in zip(self.names, self._last, strict=True)}

    def evidence(self) -> dict[str, Any] | None:
        """The TSA, its signals and order spectrum, the orders named, the last values.

        The TSA is the current one while the stream slides. In blocks it is
        the TSA of the last computation point: the one the indicator values
        (``indicators``) were computed on, and the only one the stream keeps
        (until that point, the sliding TSA it was handed over with).
        ``None`` before the first revolution (in blocks from the start: before
        the first point), and after a restore in blocks until the next point
        (the evidence TSA is not saved: `state_dict`). One `gear_signals`
        transform of the TSA (≈ 0.2 ms at 1,200 samples), so call it for a
        flagged revolution, not for every one. Keys (numpy arrays are one value
        per sample or order):

        ``kind``
            ``"tsa"``: the layout `gearwatch inspect` plots.
        ``samples_per_rev``, ``decimation``
            p, and the bucket size the signals were reduced by (1: whole;
            see `MAX_EVIDENCE_SAMPLES`); sample i spans shaft angle
            ``[i·d, (i+1)·d) / p`` revolutions.
        ``window``, ``hop``, ``revolutions_averaged``
            The TSA's window, the computation hop, and how many revolutions
            the TSA averages (``window`` once full).
        ``teeth``, ``shaft_harmonics``, ``sidebands``
            The configuration the signals were cut with.
        ``tsa``, ``residual``, ``difference``
            The TSA as averaged (its mean included) and its residual and
            difference signals (`~gearwatch.plugins.gear.signals`).
        ``orders``
            One-sided amplitude at orders ``0..min(p/2, MAX_EVIDENCE_ORDER)``
            of the TSA, DC set to 0.
        ``shaft_orders``, ``mesh_orders``, ``sideband_orders``
            The orders the regular signal holds, within that range.
        ``indicators``
            `last_values`: the values computed at the last hop.
        """
        if self._tsa is None:
            return None
        p = int(self._tsa.shape[0])
        s = gear_signals(
            self._tsa,
            teeth=self.teeth,
            shaft_harmonics=self.shaft_harmonics,
            sidebands=self.sidebands,
        )
        top = min(p // 2, MAX_EVIDENCE_ORDER)
        step = -(-p // MAX_EVIDENCE_SAMPLES)
        return {
            "kind": "tsa",
            "samples_per_rev": p,
            "decimation": step,
            "window": self.window,
            "hop": self.hop,
            "revolutions_averaged": self._tsa_revolutions,
            "teeth": self.teeth,
            "shaft_harmonics": self.shaft_harmonics,
            "sidebands": self.sidebands,
            "tsa": _peak_buckets(self._tsa.copy(), step),
            "residual": _peak_buckets(s.residual[0], step),
            "difference": _peak_buckets(s.difference[0], step),
            "orders": s.spectrum[0, : top + 1],
            "shaft_orders": _orders_up_to(np.flatnonzero(s.masks.shaft), top),
            "mesh_orders": _orders_up_to(s.masks.mesh_orders, top),
            "sideband_orders": _orders_up_to(np.flatnonzero(s.masks.sidebands), top),
            "indicators": self.last_values(),
        }

    def state_dict(self) -> dict[str, Any]:
        """The averager and the last values (NaN as null), JSON-compatible.

        Sliding: ``averager`` (its ring), ``block`` null. In blocks:
        ``averager`` null and ``block`` the block averager's state (a partial
        sum at most: none at a computation point, 12.8 kB packed mid-window at
        1,200 samples, where the ring is 100 kB).

        The evidence TSA is not saved. In blocks it is new at every point, so
        with it every batch would write 12.8 kB more, for a value only an
        alarm in the few revolutions between a restart and the next point
        could use, and which the server's evidence ring (in memory, empty
        after a restart) would not keep across the restart anyway. A restored
        stream in blocks has no evidence until its next point (`evidence`
        returns None: the server records the score alone). States saved with
        it (``block.tsa``) still restore it.
        """
        block = None
        if self._block is not None:
            block = {"averager": self._block.state_dict()}
        return {
            "averager": None if self._averager is None else self._averager.state_dict(),
            "block": block,
            "last": [float(v) if np.isfinite(v) else None for v in self._last],
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict` output; raises `StateError` if it does not fit."""
        try:
            last = [np.nan if v is None else float(v) for v in state["last"]]
            block = state.get("block")  # absent from states saved before blocks
            if block is None:
                averaging = self._sliding_state(state["averager"])
            else:
                averaging = self._block_state(block)
        except StateError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateError(f"indicator stream state is incomplete: {exc}") from exc
        if len(last) != len(self.names):
            raise StateError(
                f"indicator stream state holds {len(last)} values, expected {len(self.names)}"
            )
        self._averager, self._block, self._tsa, self._tsa_revolutions = averaging
        self._last = np.array(last, dtype=np.float64)

    def _sliding_state(self, averager: Any) -> _Averaging:
        """The sliding averager of a state, and the TSA it stands at."""
        if averager is None:
            return None, None, None, 0
        restored = SynchronousAverager.from_state(averager)
        if restored.window != self.window:
            raise StateError(f"averager window {restored.window}, configured {self.window}")
        if not restored.seen:
            return restored, None, None, 0
        return restored, None, _current_tsa(averager), restored.count

    def _block_state(self, block: Mapping[str, Any]) -> _Averaging:
        """The block averager of a state, and the evidence TSA if the state holds one.

        States saved before the evidence TSA was left out hold it as
        ``tsa`` with ``tsa_revolutions``; it is checked and restored.
        """
        restored = BlockAverager.from_state(block["averager"])
        if restored.window != self.window:
            raise StateError(f"block averager window {restored.window}, configured {self.window}")
        if block.get("tsa") is None:
            return None, restored, None, 0
        tsa = unpack_array(block["tsa"])
        revolutions = block.get("tsa_revolutions")
        if tsa.shape != (restored.samples_per_rev,) or not np.isfinite(tsa).all():
            raise StateError(f"evidence TSA of shape {tsa.shape} or not finite")
        if type(revolutions) is not int or not 1 <= revolutions <= self.window:
            raise StateError(
                f"tsa_revolutions {revolutions!r} is not an integer in [1, {self.window}]"
            )
        return None, restored, tsa, revolutions


_Averaging = tuple[
    SynchronousAverager | None, BlockAverager | None, NDArray[np.float64] | None, int
]
"""What a stream averages with: sliding or in blocks, the evidence TSA and its revolution count."""


def _current_tsa(state: Mapping[str, Any]) -> NDArray[np.float64]:
    """The TSA a restored averager stands at: its running sum over the revolutions it holds.

    Multiplied by the reciprocal, as the averager itself does, so it is the
    row its last update returned.
    """
    count = min(int(state["seen"]), int(state["window"]))
    return unpack_array(state["sum"]) * (1.0 / count)


def _orders_up_to(orders: NDArray[np.integer[Any]], top: int) -> list[int]:
    return [int(k) for k in orders if k <= top]


def _peak_buckets(signal: NDArray[np.float64], step: int) -> NDArray[np.float64]:
    """``signal`` in buckets of ``step`` samples, each kept as its largest-magnitude sample.

    A display reduction that keeps impacts (every ``step``-th sample would
    miss a one-sample peak); ``step`` 1 returns ``signal`` itself.

    Examples
    --------
    >>> _peak_buckets(np.array([0.1, -3.0, 0.2, 0.5, 1.0]), 2).tolist()
    [-3.0, 0.5, 1.0]
    """
    if step == 1:
        return signal
    buckets = -(-signal.shape[0] // step)
    padded = np.zeros(buckets * step)
    padded[: signal.shape[0]] = signal
    rows = padded.reshape(buckets, step)
    peaks: NDArray[np.float64] = rows[np.arange(buckets), np.argmax(np.abs(rows), axis=1)]
    return peaks

"""Operating-state bins: which baseline a revolution belongs to, by its speed and load.

A gearbox's vibration changes with its speed and its load, so one healthy
baseline learned at 600 rpm and light load would flag every revolution at
1800 rpm and full load (or, learned at full load, miss a fault at light load).
A detector configured with ``operating_bins`` keeps one baseline per bin
instead, and scores each revolution against its own bin's threshold only::

    operating_bins: {speed_rpm: [600, 1200, 1800], load: [25, 50, 75]}

The numbers are bin **edges**, strictly increasing; the bins are the intervals
between and around them, closed below and open above, so the speed edges above
make ``(-inf,600)``, ``[600,1200)``, ``[1200,1800)`` and ``[1800,inf)``. With
both quantities the bins are their combinations, labelled like
``speed_rpm=[600,1200) load=[25,50)``; the label is the ``bin`` label of the
``gearwatch_operating_bin_*`` metrics. A revolution that lacks a quantity its
binning needs (the frame carried no speed, or no load) falls in the bin
`UNKNOWN_BIN`, which never learns and is never scored.

At most `MAX_OPERATING_BINS` bins per detector (16, plus ``unknown``): each bin
is a baseline to learn (``learn_revolutions`` in that operating state) and three
series per detector and asset in the exposition, so the budget is 3 x 17
series per binned detector of an asset.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MAX_OPERATING_BINS",
    "OPERATING_QUANTITIES",
    "UNKNOWN_BIN",
    "UNKNOWN_CODE",
    "OperatingBins",
    "parse_operating_bins",
]

MAX_OPERATING_BINS = 16
"""The most bins one detector may keep (``unknown`` not counted): the cardinality budget."""

OPERATING_QUANTITIES = ("speed_rpm", "load")
"""The quantities a revolution can be binned by, in label order (the frame fields' names)."""

UNKNOWN_BIN = "unknown"
"""The bin of a revolution that lacks a quantity its binning needs: never learned nor scored."""

UNKNOWN_CODE = -1
"""`OperatingBins.route`'s code for `UNKNOWN_BIN`."""


def _edge_text(edge: float) -> str:
    """The shortest text that reads back as ``edge``: ``600``, ``0.25``, ``1e+16``."""
    text = repr(float(edge))
    return text[:-2] if text.endswith(".0") else text


def _intervals(name: str, edges: tuple[float, ...]) -> list[str]:
    """``name=(-inf,a)``, ``name=[a,b)``, ..., ``name=[z,inf)`` for ``edges`` a..z."""
    bounds = ["-inf", *map(_edge_text, edges), "inf"]
    return [
        f"{name}={'(' if low == '-inf' else '['}{low},{high})"
        for low, high in itertools.pairwise(bounds)
    ]


@dataclass(frozen=True)
class OperatingBins:
    """The bin edges of each quantity; a quantity without edges is not binned on.

    Parameters
    ----------
    speed_rpm : tuple of float
        Shaft-speed edges in rpm, strictly increasing and above 0.
    load : tuple of float
        Load edges, in the unit the plant gives the asset's load, strictly increasing.

    Raises
    ------
    ValueError
        If no quantity has edges, an edge is not finite, the edges do not
        increase, or there would be more than `MAX_OPERATING_BINS` bins.

    Examples
    --------
    >>> import numpy as np
    >>> bins = OperatingBins(speed_rpm=(600.0, 1200.0))
    >>> bins.labels
    ('speed_rpm=(-inf,600)', 'speed_rpm=[600,1200)', 'speed_rpm=[1200,inf)')
    >>> bins.route(3, speed_rpm=np.array([599.0, 600.0, np.nan])).tolist()
    [0, 1, -1]
    """

    speed_rpm: tuple[float, ...] = ()
    load: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.speed_rpm and not self.load:
            raise ValueError("give the edges of speed_rpm, of load, or of both")
        for name, edges in self._quantities():
            if not all(math.isfinite(e) for e in edges):
                raise ValueError(f"{name}: every edge must be a finite number, got {list(edges)}")
            if any(b <= a for a, b in itertools.pairwise(edges)):
                raise ValueError(f"{name}: edges must strictly increase, got {list(edges)}")
        if self.speed_rpm and self.speed_rpm[0] <= 0:
            raise ValueError(
                f"speed_rpm: edges must be above 0 (a frame's speed is), got {list(self.speed_rpm)}"
            )
        if self.count > MAX_OPERATING_BINS:
            raise ValueError(
                f"{self.count} bins, more than {MAX_OPERATING_BINS}: each bin is a baseline to "
                "learn and a set of metric series; use fewer edges"
            )

    def _quantities(self) -> list[tuple[str, tuple[float, ...]]]:
        """The binned quantities with their edges, in label order."""
        edges = {"speed_rpm": self.speed_rpm, "load": self.load}
        return [(name, edges[name]) for name in OPERATING_QUANTITIES if edges[name]]

    @property
    def count(self) -> int:
        """How many bins (``unknown`` not counted)."""
        return math.prod(len(edges) + 1 for _, edges in self._quantities())

    @cached_property
    def labels(self) -> tuple[str, ...]:
        """Each bin's label, indexed by the code `route` gives it."""
        labels = [""]
        for name, edges in self._quantities():
            labels = [f"{a} {b}".lstrip() for a in labels for b in _intervals(name, edges)]
        return tuple(labels)

    def plain(self) -> dict[str, list[float]]:
        """The edges as JSON data: what a binned detector's parameters and fingerprint hold."""
        return {name: list(edges) for name, edges in self._quantities()}

    def route(
        self,
        count: int,
        *,
        speed_rpm: NDArray[np.float64] | None = None,
        load: NDArray[np.float64] | None = None,
    ) -> NDArray[np.intp]:
        """The bin code of each of ``count`` revolutions; `UNKNOWN_CODE` where a value is NaN.

        ``speed_rpm`` and ``load`` hold one value per revolution (NaN where
        unknown); None means unknown for every revolution.
        """
        given = {"speed_rpm": speed_rpm, "load": load}
        codes = np.zeros(count, dtype=np.intp)
        unknown = np.zeros(count, dtype=bool)
        for name, edges in self._quantities():
            values = given[name]
            if values is None:
                return np.full(count, UNKNOWN_CODE, dtype=np.intp)
            if values.shape != (count,):
                raise ValueError(f"{name}: expected {count} values, got shape {values.shape}")
            codes = codes * (len(edges) + 1) + np.searchsorted(edges, values, side="right")
            unknown |= np.isnan(values)
        codes[unknown] = UNKNOWN_CODE
        return codes

    def label(self, code: int) -> str:
        """The label of bin ``code`` (`UNKNOWN_BIN` for `UNKNOWN_CODE`)."""
        return UNKNOWN_BIN if code == UNKNOWN_CODE else self.labels[code]


def _edges(value: Any, name: str) -> tuple[float, ...]:
    """A quantity's edges from YAML: a non-empty list of numbers."""
    if not isinstance(value, list) or not value:
        raise ValueError(f"{name}: expected a non-empty list of edges, got {value!r}")
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in value):
        raise ValueError(f"{name}: expected numbers, got {value!r}")
    return tuple(float(v) for v in value)


def parse_operating_bins(data: Any) -> OperatingBins | None:
    """Read an ``operating_bins`` value: ``false`` (no bins) or a mapping of edges.

    Raises
    ------
    ValueError
        Naming the key and what was expected; the caller adds the file and section.

    Examples
    --------
    >>> parse_operating_bins({"load": [50]}).labels
    ('load=(-inf,50)', 'load=[50,inf)')
    >>> parse_operating_bins(False) is None
    True
    """
    if data is False:
        return None
    if not isinstance(data, Mapping):
        raise ValueError(
            f"expected false or a mapping of {' and/or '.join(OPERATING_QUANTITIES)} to bin "
            f"edges, got {data!r}"
        )
    unknown = sorted(str(k) for k in data if k not in OPERATING_QUANTITIES)
    if unknown:
        raise ValueError(f"unknown keys {unknown} (expected {', '.join(OPERATING_QUANTITIES)})")
    edges = {str(k): _edges(v, str(k)) for k, v in data.items()}
    return OperatingBins(**edges)

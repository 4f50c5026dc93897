"""What the status page shows: a fleet snapshot, and a bounded trend ring per asset.

The page reads what already exists, never the detector hot path: the
ingest's `status()` (the rows ``gearwatch status`` prints: phase, S_d, C_dd
per detector) and the metrics registry, collected by metric name, the names
the README's metric table documents (``gearwatch_score``,
``gearwatch_severity_ratio``, ``gearwatch_last_revolution_timestamp_seconds``,
...). A family that is absent (an older server, a renamed metric) shows as
"–" on the page, it is not an error.

The trend ring (`TrendStore`) keeps, per asset and detector, the score and
S_d seen at each sample. Its budget:

* `TREND_POINTS` = 240 samples per series, one each sampling interval (10 s
  by default: the last 40 minutes), the oldest overwritten;
* per asset 240 × 8 bytes of sample times, and per detector 240 × 9 bytes
  (score and S_d as float32, C_dd as int8): 1.9 kB + 2.2 kB per detector,
  10.5 kB for the default four-detector pipeline;
* at most `MAX_TREND_DETECTORS` = 16 detectors per asset and
  `MAX_TREND_ASSETS` = 5,000 assets (52 MB at most with four detectors each);
  assets beyond are shown in the table without a trend, which the asset page
  says. Assets the server no longer serves are dropped at the next sample.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from prometheus_client import CollectorRegistry

from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData

__all__ = [
    "CONNECTED_METRIC",
    "MAX_TREND_ASSETS",
    "MAX_TREND_DETECTORS",
    "METRIC_NAMES",
    "TREND_POINTS",
    "AssetView",
    "DetectorView",
    "FleetSnapshot",
    "Trend",
    "TrendStore",
    "build_snapshot",
    "parse_exposition",
    "read_registry",
]

TREND_POINTS = 240
"""Samples kept per asset and detector (at 10 s, the last 40 minutes)."""

MAX_TREND_DETECTORS = 16
"""Detectors of one asset that get a trend; more are shown without one."""

MAX_TREND_ASSETS = 5000
"""Assets that get a trend ring; beyond, the table still lists them."""

CONNECTED_METRIC = "gearwatch_asset_connected"
"""The per-asset connected gauge (1/0), where the server exposes one."""

_DETECTOR_METRICS = (
    "gearwatch_score",
    "gearwatch_residual_variance",
    "gearwatch_severity_ratio",
    "gearwatch_threshold",
    "gearwatch_cdd",
)
_ASSET_METRICS = ("gearwatch_last_revolution_timestamp_seconds", CONNECTED_METRIC)
METRIC_NAMES = (*_DETECTOR_METRICS, *_ASSET_METRICS)
"""The families the page collects from the registry (a restricted collect)."""

_Samples = dict[str, dict[tuple[str, str], float]]
"""Family name → (asset, detector or "") → value."""


def read_registry(registry: CollectorRegistry) -> _Samples:
    """The page's families from ``registry``, by name, keyed by asset and detector.

    Collected through ``restricted_registry``, so only the collectors that
    own these names run (the results board's, once), not the process ones.
    """
    samples: _Samples = {name: {} for name in METRIC_NAMES}
    for family in registry.restricted_registry(list(METRIC_NAMES)).collect():
        for sample in family.samples:
            kept = samples.get(sample.name)
            if kept is None or "asset" not in sample.labels:
                continue
            kept[(sample.labels["asset"], sample.labels.get("detector", ""))] = float(sample.value)
    return samples


_VALUE = r'"((?:[^"\\\n]|\\.)*)"'
_LINE = re.compile(
    rf"^(gearwatch_[A-Za-z0-9_]+)\{{asset={_VALUE}(?:,detector={_VALUE})?(?:,[^\n]*)?\}} (\S+)",
    re.MULTILINE,
)
"""A sample line with ``asset`` (and ``detector``) first, as prometheus_client orders them."""
_UNESCAPE = {"\\\\": "\\", '\\"': '"', "\\n": "\n"}


def _unescape(value: str) -> str:
    if "\\" not in value:
        return value
    return re.sub(r"\\[\\\"n]", lambda m: _UNESCAPE[m.group(0)], value)


def parse_exposition(text: str) -> _Samples:
    r"""The page's families from Prometheus text (what ``/metrics?name[]=...`` serves).

    The same values `read_registry` collects, read from the endpoint's own
    exposition, which the results board renders once per change: a tenth of
    the cost of collecting the registry at 1,000 assets.

    Examples
    --------
    >>> text = 'gearwatch_cdd{asset="gb-1",detector="fm4"} 1.0\n'
    >>> parse_exposition(text)["gearwatch_cdd"]
    {('gb-1', 'fm4'): 1.0}
    """
    samples: _Samples = {name: {} for name in METRIC_NAMES}
    for name, asset, detector, value in _LINE.findall(text):
        kept = samples.get(name)
        if kept is not None:
            kept[(_unescape(asset), _unescape(detector))] = float(value)
    return samples


def _finite(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


@dataclass(frozen=True)
class DetectorView:
    """One detector of an asset on the page; None where there is no value (yet)."""

    name: str
    phase: str
    learning_progress: float
    cdd: int
    score: float | None
    threshold: float | None
    severity: float | None
    residual_variance: float | None


@dataclass(frozen=True)
class AssetView:
    """One asset's row: its detectors, last revolution time and connection state.

    ``connected`` is None when the server exposes no per-asset connection
    gauge (`CONNECTED_METRIC`).
    """

    asset: str
    revolutions: int
    committed_sequence: int | None
    last_revolution: float | None
    connected: bool | None
    detectors: tuple[DetectorView, ...]

    @property
    def flagged(self) -> bool:
        """Some detector's last revolution has C_dd = 1."""
        return any(d.cdd == 1 for d in self.detectors)

    @property
    def severity(self) -> float | None:
        """The largest severity of its detectors (None: none reports one)."""
        values = [d.severity for d in self.detectors if d.severity is not None]
        return max(values) if values else None

    @property
    def tier(self) -> int:
        """0 alarm (C_dd = 1), 1 warning (severity ≥ 0.75), 2 the rest: the table's order."""
        if self.flagged:
            return 0
        severity = self.severity
        return 1 if severity is not None and severity >= 0.75 else 2


@dataclass(frozen=True)
class FleetSnapshot:
    """The fleet at one moment: assets flagged first, then warnings, then the rest, by id."""

    taken: float
    """Unix time of the sample."""
    generation: int
    """Counts samples: a page rendered from an older one is stale."""
    assets: tuple[AssetView, ...]

    def find(self, asset: str) -> AssetView | None:
        """The row of ``asset``, or None if the server does not serve it."""
        for view in self.assets:
            if view.asset == asset:
                return view
        return None

    @property
    def flagged(self) -> int:
        """Assets with a detector at C_dd = 1."""
        return sum(1 for a in self.assets if a.flagged)


def _detector(asset: str, d: DetectorStatusData, samples: _Samples) -> DetectorView:
    """One detector's view: phase from the status row, values from the registry."""
    key = (asset, d.name)
    cdd = samples["gearwatch_cdd"].get(key)
    return DetectorView(
        name=d.name,
        phase=d.phase,
        learning_progress=d.learning_progress,
        cdd=int(cdd) if cdd is not None and math.isfinite(cdd) else d.cdd,
        score=_finite(samples["gearwatch_score"].get(key)),
        threshold=_finite(samples["gearwatch_threshold"].get(key, d.threshold)),
        severity=_finite(samples["gearwatch_severity_ratio"].get(key)),
        residual_variance=_finite(samples["gearwatch_residual_variance"].get(key)),
    )


def build_snapshot(
    rows: Iterable[AssetStatusData], samples: _Samples, *, taken: float, generation: int
) -> FleetSnapshot:
    """The snapshot of the assets in ``rows`` with the registry's values in ``samples``."""
    connected = samples[CONNECTED_METRIC]
    last = samples["gearwatch_last_revolution_timestamp_seconds"]
    views = []
    for row in rows:
        flag = connected.get((row.asset, ""))
        views.append(
            AssetView(
                asset=row.asset,
                revolutions=row.revolutions,
                committed_sequence=row.committed_sequence,
                last_revolution=_finite(last.get((row.asset, ""))),
                connected=None if flag is None else flag >= 1,
                detectors=tuple(_detector(row.asset, d, samples) for d in row.detectors),
            )
        )
    views.sort(key=lambda v: (v.tier, v.asset))
    return FleetSnapshot(taken=taken, generation=generation, assets=tuple(views))


@dataclass(frozen=True)
class Trend:
    """One asset's trend, oldest first: sample times, and per detector score, S_d, C_dd."""

    times: NDArray[np.float64]
    series: Mapping[str, tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int8]]]


class _Ring:
    """One asset's ring: `TREND_POINTS` sample times and each detector's three columns."""

    def __init__(self, points: int) -> None:
        self.times = np.full(points, np.nan)
        self.values: dict[str, tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int8]]]
        self.values = {}
        self.size = 0
        self.next = 0

    def add(self, taken: float, view: AssetView) -> None:
        points = self.times.shape[0]
        slot = self.next
        self.times[slot] = taken
        for d in view.detectors:
            columns = self.values.get(d.name)
            if columns is None:
                if len(self.values) >= MAX_TREND_DETECTORS:
                    continue
                columns = (
                    np.full(points, np.nan, dtype=np.float32),
                    np.full(points, np.nan, dtype=np.float32),
                    np.zeros(points, dtype=np.int8),
                )
                self.values[d.name] = columns
            score, threshold, cdd = columns
            score[slot] = np.nan if d.score is None else d.score
            threshold[slot] = np.nan if d.threshold is None else d.threshold
            cdd[slot] = d.cdd
        present = {d.name for d in view.detectors}
        for name, (score, threshold, cdd) in self.values.items():
            if name not in present:
                score[slot] = threshold[slot] = np.nan
                cdd[slot] = 0
        self.next = (slot + 1) % points
        self.size = min(self.size + 1, points)

    def trend(self) -> Trend:
        points = self.times.shape[0]
        order = np.arange(self.next - self.size, self.next) % points
        return Trend(
            times=self.times[order].copy(),
            series={
                name: (s[order].copy(), t[order].copy(), c[order].copy())
                for name, (s, t, c) in self.values.items()
            },
        )

    def nbytes(self) -> int:
        return int(self.times.nbytes) + sum(
            sum(int(c.nbytes) for c in cols) for cols in self.values.values()
        )


class TrendStore:
    """The trend rings of the fleet, fed one `FleetSnapshot` at a time (thread-safe).

    Parameters
    ----------
    points : int
        Samples per series (`TREND_POINTS`).
    max_assets : int
        Assets that get a ring (`MAX_TREND_ASSETS`).
    """

    def __init__(self, *, points: int = TREND_POINTS, max_assets: int = MAX_TREND_ASSETS) -> None:
        if points < 2 or max_assets < 1:
            raise ValueError(f"points must be >= 2 and max_assets >= 1, got {points}, {max_assets}")
        self.points, self.max_assets = points, max_assets
        self._rings: dict[str, _Ring] = {}
        self._lock = threading.Lock()

    def add(self, snapshot: FleetSnapshot) -> None:
        """Append one sample of every asset; forget the assets no longer in the snapshot."""
        with self._lock:
            served = {v.asset for v in snapshot.assets}
            for gone in [a for a in self._rings if a not in served]:
                del self._rings[gone]
            for view in sorted(snapshot.assets, key=lambda v: v.asset):
                ring = self._rings.get(view.asset)
                if ring is None:
                    if len(self._rings) >= self.max_assets:
                        continue
                    ring = self._rings[view.asset] = _Ring(self.points)
                ring.add(snapshot.taken, view)

    def trend(self, asset: str) -> Trend | None:
        """A copy of ``asset``'s trend, or None if it has no ring (unknown, or over the cap)."""
        with self._lock:
            ring = self._rings.get(asset)
            return None if ring is None else ring.trend()

    def nbytes(self) -> int:
        """Bytes of the rings' arrays: what the budget bounds."""
        with self._lock:
            return sum(r.nbytes() for r in self._rings.values())

    def assets(self) -> Sequence[str]:
        """The assets with a ring."""
        with self._lock:
            return sorted(self._rings)

"""The per-asset values the results board keeps, and how a block of results becomes them.

`gearwatch.server.metrics_board.ResultsBoard` holds one `AssetValues` per
asset; stream threads turn a block's `Scored` rows into a `LatestRow` (and a
binned slot into a `BinReport`) before taking the board's lock, so the lock
covers only a few assignments. Scrapes read deep copies (`copy_asset`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from gearwatch.plugins.detector import Phase
from gearwatch.server.operating_bins import UNKNOWN_BIN
from gearwatch.server.pipeline import BinnedSlot, Scored

__all__ = [
    "NAN",
    "RESIDUAL_VARIANCE_EXTRA",
    "AssetValues",
    "BinReport",
    "BinValues",
    "DetectorValues",
    "LatestRow",
    "apply_latest",
    "bin_report",
    "copy_asset",
    "copy_detector",
    "float_or_nan",
    "latest_row",
    "take_bins",
]

RESIDUAL_VARIANCE_EXTRA = "residual_variance"
"""The `DetectorResults.extras` key exported as ``gearwatch_residual_variance``."""

NAN = float("nan")


@dataclass
class BinValues:
    """One operating bin of a binned detector: its learning progress and revolutions routed."""

    learning_progress: float = 0.0
    revolutions: int = 0


@dataclass
class DetectorValues:
    """The latest values of one detector of one asset; ``bins`` only for a binned one."""

    cdd: int = 0
    score: float = NAN
    threshold: float = NAN
    residual_variance: float | None = None
    severity: float = NAN
    learning_progress: float = 0.0
    flagged: int = 0
    errors: int = 0
    bins: dict[str, BinValues] | None = None
    active_bin: str | None = None

    def ensure_bins(self, labels: Sequence[str]) -> dict[str, BinValues]:
        """The bins ``labels`` and ``unknown``, existing values kept, others dropped."""
        old = self.bins or {}
        self.bins = {label: old.get(label) or BinValues() for label in [*labels, UNKNOWN_BIN]}
        return self.bins

    def unscored(self) -> None:
        """The last revolution's bin does not monitor: no decision, score or threshold of it."""
        self.cdd = 0
        self.score = self.threshold = self.severity = NAN
        self.residual_variance = None


@dataclass(frozen=True)
class BinReport:
    """A binned slot's bins after a block, read before taking the board's lock."""

    name: str
    progress: Mapping[str, float]
    routed: Mapping[str, int]
    active: str | None
    monitoring: bool


def bin_report(slot: BinnedSlot) -> BinReport:
    """What a binned slot's bins say after a block, read before taking the board's lock."""
    baselines = slot.baselines
    return BinReport(
        slot.name,
        baselines.progress(),
        dict(baselines.last_routed),
        baselines.active_bin,
        baselines.phase is Phase.MONITORING,
    )


def take_bins(values: DetectorValues, report: BinReport) -> None:
    """Put a binned slot's report on its values (routed counts are added)."""
    bins = values.ensure_bins(list(report.progress))
    for label, ratio in report.progress.items():
        bins[label].learning_progress = ratio
    for label, count in report.routed.items():
        bins[label].revolutions += count
    if report.active is not None:
        values.active_bin = report.active
    if not report.monitoring:
        values.unscored()


@dataclass
class AssetValues:
    """The latest values of one asset.

    ``served`` is False for rejection-only entries; ``hidden`` is True while the
    asset is only reserved by a stream's Hello and has committed nothing
    (`gearwatch.server.stream_admission`): it is not shown until it exists.
    ``connected`` says whether it has a live stream.
    """

    served: bool = False
    hidden: bool = False
    connected: bool = False
    revolutions: int = 0
    last_timestamp: float | None = None
    detectors: dict[str, DetectorValues] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    sensor_faults: dict[str, int] = field(default_factory=dict)
    version: int = 0
    """Bumped at every change: the rendered lines of an older version are stale."""


@dataclass(frozen=True)
class LatestRow:
    """One detector's last row of a block, read from the arrays before taking the lock."""

    cdd: int
    score: float
    threshold: float
    residual_variance: float | None
    severity: float
    flagged: int


def latest_row(scored: Scored) -> LatestRow | None:
    """The last row and the flagged count of one `Scored`, without a per-row loop."""
    results = scored.results
    if len(results) == 0:
        return None
    extra = results.extras.get(RESIDUAL_VARIANCE_EXTRA)
    flagged = int(np.count_nonzero(results.cdd)) if results.phase is Phase.MONITORING else 0
    return LatestRow(
        cdd=int(results.cdd[-1]),
        score=float(results.score[-1]),
        threshold=float(results.threshold),
        residual_variance=None if extra is None or len(extra) == 0 else float(extra[-1]),
        severity=NAN if results.severity is None else float(results.severity[-1]),
        flagged=flagged,
    )


def copy_asset(e: AssetValues) -> AssetValues:
    """A deep copy of one asset's values (what a scrape or a rendering reads outside the lock)."""
    return AssetValues(
        served=e.served,
        hidden=e.hidden,
        connected=e.connected,
        revolutions=e.revolutions,
        last_timestamp=e.last_timestamp,
        detectors={d: copy_detector(v) for d, v in e.detectors.items()},
        rejected=dict(e.rejected),
        dropped=dict(e.dropped),
        sensor_faults=dict(e.sensor_faults),
        version=e.version,
    )


def float_or_nan(value: float | None) -> float:
    """``value`` as a float, NaN for None (a gauge without a sample)."""
    return NAN if value is None else float(value)


def apply_latest(values: DetectorValues, latest: LatestRow) -> None:
    """Put a block's last row on a detector's values; its flagged count is added."""
    values.cdd = latest.cdd
    values.score = latest.score
    values.threshold = latest.threshold
    values.severity = latest.severity
    if latest.residual_variance is not None:
        values.residual_variance = latest.residual_variance
    values.flagged += latest.flagged


def copy_detector(values: DetectorValues) -> DetectorValues:
    """A deep copy of one detector's values, bins included."""
    copied = DetectorValues(**vars(values))
    if values.bins is not None:
        copied.bins = {label: replace(b) for label, b in values.bins.items()}
    return copied

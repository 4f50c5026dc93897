"""The server's Prometheus metrics: per-asset detector results and the server's own.

Per-asset values live on a `ResultsBoard`, a thread-safe board of the latest
results that the ingest path writes and a custom collector reads at scrape
time. Reading a board instead of keeping labelled client metrics means an
asset removed from the server disappears from the exposition at once, and the
hot path only stores a few numbers. The server's own processing-latency
histogram is ordinary direct instrumentation.

Counters are kept as well as gauges for decisions
(``gearwatch_revolutions_flagged_total``) so that no flagged revolution is lost
between two scrapes. ``gearwatch_revolutions_total`` shows the asset's life
total, which the state store persists, so it does not restart at zero with the
server.

A detector with operating bins (`gearwatch.server.operating_bins`) shows in its
``gearwatch_cdd``, ``gearwatch_score``, ``gearwatch_threshold`` and
``gearwatch_learning_progress_ratio`` the bin of its last revolution: while
that bin learns (or the revolution's bin is ``unknown``) C_dd is 0 and there is
no score or threshold, whatever the other bins learned. Three families per bin
say which bin that is and how far each has learned:
``gearwatch_operating_bin_active`` (1 for the last revolution's bin, 0 for the
others), ``gearwatch_operating_bin_learning_progress_ratio`` and
``gearwatch_operating_bin_revolutions_total`` (``unknown`` included), all
created at start for every configured bin; a detector without bins has none.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import metadata

import numpy as np
from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.gc_collector import GCCollector
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector

from gearwatch.plugins.detector import Phase
from gearwatch.server.metrics_text import FamilyLines, compose, family_lines, family_text, headers
from gearwatch.server.operating_bins import UNKNOWN_BIN
from gearwatch.server.pipeline import BinnedSlot, DetectorSlot, Scored
from gearwatch.server.sensor_faults import SensorFault

__all__ = [
    "LATENCY_BUCKETS",
    "RESIDUAL_VARIANCE_EXTRA",
    "VERSION",
    "BoardCollector",
    "ResultsBoard",
    "ServerMetrics",
    "default_registry",
]

RESIDUAL_VARIANCE_EXTRA = "residual_variance"
"""The `DetectorResults.extras` key exported as ``gearwatch_residual_variance``."""

LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
)
"""Processing-latency buckets in seconds: 0.5 ms (one block, one detector) to 10 s (stalled)."""

_NAN = float("nan")


def _package_version() -> str:
    try:
        return metadata.version("gearwatch")
    except metadata.PackageNotFoundError:
        return "unknown"


VERSION = _package_version()
"""The installed gearwatch version, the default of ``gearwatch_build_info{version}``."""


@dataclass
class _BinValues:
    """One operating bin of a binned detector: its learning progress and revolutions routed."""

    learning_progress: float = 0.0
    revolutions: int = 0


@dataclass
class _DetectorValues:
    """The latest values of one detector of one asset; ``bins`` only for a binned one."""

    cdd: int = 0
    score: float = _NAN
    threshold: float = _NAN
    residual_variance: float | None = None
    severity: float = _NAN
    learning_progress: float = 0.0
    flagged: int = 0
    errors: int = 0
    bins: dict[str, _BinValues] | None = None
    active_bin: str | None = None

    def ensure_bins(self, labels: Sequence[str]) -> dict[str, _BinValues]:
        """The bins ``labels`` and ``unknown``, existing values kept, others dropped."""
        old = self.bins or {}
        self.bins = {label: old.get(label) or _BinValues() for label in [*labels, UNKNOWN_BIN]}
        return self.bins

    def unscored(self) -> None:
        """The last revolution's bin does not monitor: no decision, score or threshold of it."""
        self.cdd = 0
        self.score = self.threshold = self.severity = _NAN
        self.residual_variance = None


@dataclass(frozen=True)
class _BinReport:
    """A binned slot's bins after a block, read before taking the board's lock."""

    name: str
    progress: Mapping[str, float]
    routed: Mapping[str, int]
    active: str | None
    monitoring: bool


def _bin_report(slot: BinnedSlot) -> _BinReport:
    baselines = slot.baselines
    return _BinReport(
        slot.name,
        baselines.progress(),
        dict(baselines.last_routed),
        baselines.active_bin,
        baselines.phase is Phase.MONITORING,
    )


def _take_bins(values: _DetectorValues, report: _BinReport) -> None:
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
class _AssetValues:
    """The latest values of one asset; ``served`` is False for rejection-only entries."""

    served: bool = False
    revolutions: int = 0
    last_timestamp: float | None = None
    detectors: dict[str, _DetectorValues] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    sensor_faults: dict[str, int] = field(default_factory=dict)
    version: int = 0
    """Bumped at every change: the rendered lines of an older version are stale."""


@dataclass(frozen=True)
class _Latest:
    """One detector's last row of a block, read from the arrays before taking the lock."""

    cdd: int
    score: float
    threshold: float
    residual_variance: float | None
    severity: float
    flagged: int


def _latest(scored: Scored) -> _Latest | None:
    """The last row and the flagged count of one `Scored`, without a per-row loop."""
    results = scored.results
    if len(results) == 0:
        return None
    extra = results.extras.get(RESIDUAL_VARIANCE_EXTRA)
    flagged = int(np.count_nonzero(results.cdd)) if results.phase is Phase.MONITORING else 0
    return _Latest(
        cdd=int(results.cdd[-1]),
        score=float(results.score[-1]),
        threshold=float(results.threshold),
        residual_variance=None if extra is None or len(extra) == 0 else float(extra[-1]),
        severity=_NAN if results.severity is None else float(results.severity[-1]),
        flagged=flagged,
    )


class ResultsBoard:
    """The latest per-asset results, written by stream threads, read at scrape time.

    Every method takes one lock for a few dictionary updates, so stream
    threads do not wait on each other or on a scrape for long; a scrape copies
    the board under the lock and builds the exposition outside it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._assets: dict[str, _AssetValues] = {}
        self._agents = 0
        self._lines: dict[str, tuple[int, FamilyLines]] = {}
        """Each asset's exposition lines and the version they were rendered from."""

    def ensure_asset(
        self,
        asset: str,
        detectors: Sequence[str],
        revolutions: int = 0,
        last_timestamp: float | None = None,
        bins: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        """Put ``asset`` on the board with its detectors, so its series exist from the start.

        Detector values already on the board are kept; detectors not in
        ``detectors`` are removed (the pipeline changed). ``revolutions`` is the
        persisted life total and ``last_timestamp`` the stored time of the last
        revolution, if known. ``bins`` gives a binned detector's bin labels
        (`AssetPipeline.bin_labels`), so its per-bin series exist from the start too.
        """
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            entry.served = True
            entry.revolutions = revolutions
            if last_timestamp is not None:
                entry.last_timestamp = last_timestamp
            entry.detectors = {
                name: entry.detectors.get(name) or _DetectorValues() for name in detectors
            }
            for name, labels in (bins or {}).items():
                if name in entry.detectors:
                    entry.detectors[name].ensure_bins(labels)

    def record(
        self,
        asset: str,
        scored: Sequence[Scored],
        slots: Sequence[DetectorSlot],
        revolutions: int,
        last_timestamp: float,
    ) -> None:
        """Take in the outcome of one block of revolutions.

        Parameters
        ----------
        asset : str
            The asset id.
        scored : sequence of Scored
            What `AssetPipeline.process` returned for the block; each
            detector's last row becomes its gauges, its monitoring rows with
            C_dd = 1 are added to its flagged counter.
        slots : sequence of DetectorSlot
            The pipeline's slots: learning progress and error count.
        revolutions : int
            The asset's life total after the block.
        last_timestamp : float
            Unix time of the block's last revolution.
        """
        latest = [(s.detector, _latest(s)) for s in scored]
        progress = [(s.name, s.learning_progress, s.errors) for s in slots]
        bins = [_bin_report(s) for s in slots if isinstance(s, BinnedSlot)]
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            entry.served = True
            entry.revolutions = revolutions
            entry.last_timestamp = last_timestamp
            for name, value in latest:
                if value is not None:
                    _apply(entry.detectors.setdefault(name, _DetectorValues()), value)
            for name, ratio, errors in progress:
                values = entry.detectors.setdefault(name, _DetectorValues())
                values.learning_progress = ratio
                values.errors = errors
            for report in bins:
                _take_bins(entry.detectors.setdefault(report.name, _DetectorValues()), report)
        self._render(asset)  # here, once per change, so a scrape only joins lines

    def restore(
        self,
        asset: str,
        latest: Mapping[str, Mapping[str, float | None]],
        slots: Sequence[DetectorSlot],
    ) -> None:
        """Put back the last values stored with an asset's state, after a restart.

        ``latest`` maps a detector to its last ``cdd``, ``score``, ``threshold``,
        ``residual_variance`` and ``severity`` (None or absent when it has none),
        so S_d and C_dd are exposed again before the first new frame arrives.
        Counters are untouched.
        """
        bins = {s.name: _bin_report(s) for s in slots if isinstance(s, BinnedSlot)}
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            for slot in slots:
                values = entry.detectors.setdefault(slot.name, _DetectorValues())
                values.learning_progress = slot.learning_progress
                if slot.name in bins:
                    _take_bins(values, replace(bins[slot.name], routed={}))
                last = latest.get(slot.name)
                if last is None:
                    continue
                values.cdd = int(last.get("cdd") or 0)
                values.score = _float_or_nan(last.get("score"))
                values.threshold = _float_or_nan(last.get("threshold"))
                residual = last.get("residual_variance")
                values.residual_variance = None if residual is None else float(residual)
                values.severity = _float_or_nan(last.get("severity"))

    def reject(self, asset: str, reason: str) -> None:
        """Count one rejected frame of ``asset`` (served or not) for ``reason``."""
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            entry.rejected[reason] = entry.rejected.get(reason, 0) + 1

    def drop(self, asset: str, reason: str, frames: int = 1) -> None:
        """Count ``frames`` frames of ``asset`` lost before reaching the server (a gap)."""
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            entry.dropped[reason] = entry.dropped.get(reason, 0) + frames

    def sensor_faults(self, asset: str, counts: Mapping[str, int]) -> None:
        """Add one block's revolutions kept from the detectors, per fault kind."""
        with self._lock:
            entry = self._assets.setdefault(asset, _AssetValues())
            entry.version += 1
            faults = entry.sensor_faults
            for kind, count in counts.items():
                faults[kind] = faults.get(kind, 0) + count

    def remove_asset(self, asset: str) -> None:
        """Take ``asset`` off the board: its series disappear from the next scrape."""
        with self._lock:
            self._assets.pop(asset, None)
            self._lines.pop(asset, None)

    def agents(self, delta: int) -> None:
        """Change the count of connected agents by ``delta`` (+1 on connect, -1 on close)."""
        with self._lock:
            self._agents += delta

    def _snapshot(self) -> tuple[dict[str, _AssetValues], int]:
        """A deep copy of the board and the agent count, for one scrape."""
        with self._lock:
            assets = {name: _copy_asset(e) for name, e in self._assets.items()}
            return assets, self._agents

    def _render(self, asset: str) -> None:
        """Render ``asset``'s exposition lines from a copy (outside the lock) and keep them."""
        with self._lock:
            entry = self._assets.get(asset)
            if entry is None:
                return
            values = _copy_asset(entry)
        families = _Families()
        families.add_asset(asset, values)
        lines = family_lines(families.all())
        with self._lock:
            kept = self._lines.get(asset)
            if asset in self._assets and (kept is None or kept[0] < values.version):
                self._lines[asset] = (values.version, lines)

    def text(self, names: frozenset[str] | None = None) -> tuple[str, int, int]:
        """The exposition of every asset's families (of ``names``), served and agent counts.

        Lines are rendered when an asset changes (`record`); the few assets
        changed otherwise since (a rejection, a restore) are rendered here.
        """
        with self._lock:
            stale = [
                name
                for name, e in self._assets.items()
                if self._lines.get(name, (-1, None))[0] != e.version
            ]
        for name in stale:
            self._render(name)
        with self._lock:
            assets = sorted(self._assets)
            lines = [self._lines[a][1] for a in assets if a in self._lines]
            served = sum(1 for e in self._assets.values() if e.served)
            agents = self._agents
        return compose(_headers(), lines, names), served, agents


def _copy_asset(e: _AssetValues) -> _AssetValues:
    return _AssetValues(
        served=e.served,
        revolutions=e.revolutions,
        last_timestamp=e.last_timestamp,
        detectors={d: _copy(v) for d, v in e.detectors.items()},
        rejected=dict(e.rejected),
        dropped=dict(e.dropped),
        sensor_faults=dict(e.sensor_faults),
        version=e.version,
    )


@functools.cache
def _headers() -> list[tuple[str, str]]:
    """Every per-asset family's header, in exposition order (the same for every scrape)."""
    return headers(_Families().all())


def _float_or_nan(value: float | None) -> float:
    return _NAN if value is None else float(value)


def _apply(values: _DetectorValues, latest: _Latest) -> None:
    values.cdd = latest.cdd
    values.score = latest.score
    values.threshold = latest.threshold
    values.severity = latest.severity
    if latest.residual_variance is not None:
        values.residual_variance = latest.residual_variance
    values.flagged += latest.flagged


def _copy(values: _DetectorValues) -> _DetectorValues:
    copied = _DetectorValues(**vars(values))
    if values.bins is not None:
        copied.bins = {label: replace(b) for label, b in values.bins.items()}
    return copied


class _Families:
    """The metric families of one scrape, filled asset by asset."""

    def __init__(self) -> None:
        det = ["asset", "detector"]
        self.cdd = GaugeMetricFamily(
            "gearwatch_cdd", "Decision C_dd of the last revolution (1 = fault).", labels=det
        )
        self.score = GaugeMetricFamily(
            "gearwatch_score", "The detector's score of the last revolution.", labels=det
        )
        self.residual_variance = GaugeMetricFamily(
            "gearwatch_residual_variance",
            "Residual variance sigma_r^2 of the last revolution (detectors that report it).",
            labels=det,
        )
        self.threshold = GaugeMetricFamily(
            "gearwatch_threshold", "Threshold S_d the score is held against.", labels=det
        )
        self.severity = GaugeMetricFamily(
            "gearwatch_severity_ratio",
            "Health index of the last revolution: 0 healthy, 0.75 warning, 1 alarm (C_dd = 1).",
            labels=det,
        )
        self.learning = GaugeMetricFamily(
            "gearwatch_learning_progress_ratio",
            "Fraction of the learning period done (1 = monitoring).",
            labels=det,
        )
        self.last_timestamp = GaugeMetricFamily(
            "gearwatch_last_revolution_timestamp_seconds",
            "Unix time of the asset's last processed revolution.",
            labels=["asset"],
        )
        self.revolutions = CounterMetricFamily(
            "gearwatch_revolutions_total",
            "Revolutions processed over the asset's life (persisted).",
            labels=["asset"],
        )
        self.flagged = CounterMetricFamily(
            "gearwatch_revolutions_flagged_total",
            "Monitored revolutions with C_dd = 1 since the server started.",
            labels=det,
        )
        self.rejected = CounterMetricFamily(
            "gearwatch_frames_rejected_total",
            "Frames rejected by the server, by reason.",
            labels=["asset", "reason"],
        )
        self.errors = CounterMetricFamily(
            "gearwatch_detector_errors_total",
            "Blocks a detector failed on (isolated and logged).",
            labels=det,
        )
        self.dropped = CounterMetricFamily(
            "gearwatch_frames_dropped_total",
            "Frames lost before reaching the server (agent buffer full, gap), by reason.",
            labels=["asset", "reason"],
        )
        self.sensor_faults = CounterMetricFamily(
            "gearwatch_sensor_faults_total",
            "Revolutions kept from the detectors for a sensor fault since the server started.",
            labels=["asset", "kind"],
        )
        binned = [*det, "bin"]
        self.bin_active = GaugeMetricFamily(
            "gearwatch_operating_bin_active",
            "1 for the operating bin of the detector's last revolution, 0 for its other bins.",
            labels=binned,
        )
        self.bin_learning = GaugeMetricFamily(
            "gearwatch_operating_bin_learning_progress_ratio",
            "Fraction of an operating bin's learning period done (1 = the bin monitors).",
            labels=binned,
        )
        self.bin_revolutions = CounterMetricFamily(
            "gearwatch_operating_bin_revolutions_total",
            "Revolutions routed to an operating bin since the server started (unknown: no "
            "speed or load where the bins need one; never scored).",
            labels=binned,
        )

    def add_asset(self, asset: str, values: _AssetValues) -> None:
        for reason, count in sorted(values.rejected.items()):
            self.rejected.add_metric([asset, reason], count)
        for reason, count in sorted(values.dropped.items()):
            self.dropped.add_metric([asset, reason], count)
        if not values.served:
            return
        self.revolutions.add_metric([asset], values.revolutions)
        if values.last_timestamp is not None:
            self.last_timestamp.add_metric([asset], values.last_timestamp)
        for detector, d in values.detectors.items():
            self._add_detector([asset, detector], d)
        for kind in SensorFault:  # every kind from the start, so rate() sees the first one
            count = values.sensor_faults.get(kind.value, 0)
            self.sensor_faults.add_metric([asset, kind.value], count)

    def _add_detector(self, labels: list[str], d: _DetectorValues) -> None:
        self.cdd.add_metric(labels, d.cdd)
        self.learning.add_metric(labels, d.learning_progress)
        self.flagged.add_metric(labels, d.flagged)
        self.errors.add_metric(labels, d.errors)
        if not math.isnan(d.score):
            self.score.add_metric(labels, d.score)
        if not math.isnan(d.threshold):
            self.threshold.add_metric(labels, d.threshold)
        if not math.isnan(d.severity):
            self.severity.add_metric(labels, d.severity)
        if d.residual_variance is not None and not math.isnan(d.residual_variance):
            self.residual_variance.add_metric(labels, d.residual_variance)
        for label, b in (d.bins or {}).items():
            binned = [*labels, label]
            self.bin_active.add_metric(binned, 1 if label == d.active_bin else 0)
            self.bin_revolutions.add_metric(binned, b.revolutions)
            if label != UNKNOWN_BIN:
                self.bin_learning.add_metric(binned, b.learning_progress)

    def all(self) -> list[Metric]:
        return [
            self.cdd,
            self.score,
            self.residual_variance,
            self.threshold,
            self.severity,
            self.learning,
            self.last_timestamp,
            self.revolutions,
            self.flagged,
            self.rejected,
            self.errors,
            self.dropped,
            self.sensor_faults,
            self.bin_active,
            self.bin_learning,
            self.bin_revolutions,
        ]


class BoardCollector:
    """A Prometheus collector that turns a `ResultsBoard` into metric families.

    Parameters
    ----------
    board : ResultsBoard
        The board to read at every scrape.
    version : str
        Reported as ``gearwatch_build_info{version}``.
    """

    def __init__(self, board: ResultsBoard, version: str) -> None:
        self._board = board
        self._version = version
        self._skip = threading.local()

    @contextlib.contextmanager
    def left_out(self) -> Iterator[None]:
        """Collect nothing in this thread meanwhile (`text` serves the board's part)."""
        self._skip.on = True
        try:
            yield
        finally:
            self._skip.on = False

    def text(self, names: frozenset[str] | None = None) -> str:
        """The board's exposition text (of the families ``names`` only, if given).

        Each asset's lines are rendered once per change (`ResultsBoard.text`).
        """
        assets, served, agents = self._board.text(names)
        server = [
            f for f in self._server_families(served, agents) if names is None or f.name in names
        ]
        return assets + family_text(server)

    def describe(self) -> Iterable[Metric]:
        """The families without samples, so registering does not run a scrape."""
        return [*_Families().all(), *self._server_families(0, 0)]

    def collect(self) -> Iterable[Metric]:
        """Every family, from one consistent copy of the board."""
        if getattr(self._skip, "on", False):
            return []
        assets, agents = self._board._snapshot()
        families = _Families()
        for asset in sorted(assets):
            families.add_asset(asset, assets[asset])
        served = sum(1 for v in assets.values() if v.served)
        return [*families.all(), *self._server_families(served, agents)]

    def _server_families(self, assets: int, agents: int) -> list[Metric]:
        build = GaugeMetricFamily(
            "gearwatch_build_info", "gearwatch build (always 1).", labels=["version"]
        )
        build.add_metric([self._version], 1)
        return [
            GaugeMetricFamily("gearwatch_assets", "Assets the server serves.", value=assets),
            GaugeMetricFamily(
                "gearwatch_connected_agents", "Agent streams currently open.", value=agents
            ),
            build,
        ]


class _WithoutCreated:
    """One client metric, exposed without its ``_created`` sample.

    The ``_created`` series prometheus_client adds to histograms and counters
    carry nothing a scrape needs and would be one more name for dashboards to
    ignore. ``prometheus_client.disable_created_metrics()`` would drop them for
    every metric of the process, ours or not; this drops them for ours only.
    """

    def __init__(self, metric: Histogram) -> None:
        self._metric = metric

    def describe(self) -> Iterable[Metric]:
        return self._metric.describe()

    def collect(self) -> Iterable[Metric]:
        for family in self._metric.collect():  # fresh families at every scrape
            family.samples = [s for s in family.samples if not s.name.endswith("_created")]
            yield family


def default_registry() -> CollectorRegistry:
    """A fresh registry with the process, platform and GC collectors.

    Not the global ``prometheus_client.REGISTRY``: two servers in one process
    (tests, ``gearwatch demo``) would clash on it, while the process metrics
    (``process_resident_memory_bytes``) are what memory-per-asset checks read.
    """
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    return registry


class ServerMetrics:
    """The server's metrics: the results board, its collector and the latency histogram.

    Parameters
    ----------
    registry : CollectorRegistry or None
        Where to register; None makes `default_registry`. Tests pass a fresh
        ``CollectorRegistry()``.
    version : str
        Reported by ``gearwatch_build_info``; defaults to the installed version.

    Attributes
    ----------
    board : ResultsBoard
        Where the ingest path writes per-asset results.
    registry : CollectorRegistry
        What the metrics endpoint serves.

    Examples
    --------
    >>> from prometheus_client import CollectorRegistry, generate_latest
    >>> metrics = ServerMetrics(CollectorRegistry(), version="0.1.0")
    >>> metrics.board.ensure_asset("gearbox-01", ["optimal_filter"])
    >>> b'gearwatch_cdd{asset="gearbox-01",detector="optimal_filter"} 0.0' in generate_latest(
    ...     metrics.registry
    ... )
    True
    """

    def __init__(self, registry: CollectorRegistry | None = None, version: str = VERSION) -> None:
        self.registry = default_registry() if registry is None else registry
        self.version = version
        self.board = ResultsBoard()
        self.collector = BoardCollector(self.board, self.version)
        self.registry.register(self.collector)
        self._latency = Histogram(
            "gearwatch_processing_latency_seconds",
            "Time from receiving a message to committing its revolutions.",
            buckets=LATENCY_BUCKETS,
            registry=None,
        )
        self.registry.register(_WithoutCreated(self._latency))

    def observe_latency(self, seconds: float) -> None:
        """Record the processing time of one message."""
        self._latency.observe(seconds)

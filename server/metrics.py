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

Known label sets exist from the start, as exporters do: every rejection and
gap reason of a served asset, every refusal reason of
``gearwatch_streams_refused_total`` (`gearwatch.server.stream_admission`),
and ``gearwatch_asset_connected`` beside the global
``gearwatch_connected_agents``. An asset that a Hello only reserved shows
nothing until it commits a frame or gap.

The parts: `gearwatch.server.metrics_values` (what is kept per asset),
`gearwatch.server.metrics_families` (the per-asset families),
`gearwatch.server.metrics_board` (the board), and this module (the collector,
the registry and the server's own instruments).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable, Iterator
from importlib import metadata

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.gc_collector import GCCollector
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.platform_collector import PlatformCollector
from prometheus_client.process_collector import ProcessCollector

from gearwatch.server.metrics_board import ResultsBoard, ServerValues, add_retired
from gearwatch.server.metrics_families import AssetFamilies
from gearwatch.server.metrics_text import family_text
from gearwatch.server.metrics_values import RESIDUAL_VARIANCE_EXTRA
from gearwatch.server.store_errors import REASONS as STORE_ERROR_REASONS
from gearwatch.server.stream_admission import StreamRefusal

__all__ = [
    "LATENCY_BUCKETS",
    "RESIDUAL_VARIANCE_EXTRA",
    "VERSION",
    "BoardCollector",
    "ResultsBoard",
    "ServerMetrics",
    "default_registry",
]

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


def _package_version() -> str:
    try:
        return metadata.version("gearwatch")
    except metadata.PackageNotFoundError:
        return "unknown"


VERSION = _package_version()
"""The installed gearwatch version, the default of ``gearwatch_build_info{version}``."""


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
        assets, values = self._board.text(names)
        server = [f for f in self._server_families(values) if names is None or f.name in names]
        return assets + family_text(server)

    def describe(self) -> Iterable[Metric]:
        """The families without samples, so registering does not run a scrape."""
        return [*AssetFamilies().all(), *self._server_families(ServerValues(0, 0, {}))]

    def collect(self) -> Iterable[Metric]:
        """Every family, from one consistent copy of the board."""
        if getattr(self._skip, "on", False):
            return []
        assets, values = self._board._snapshot()
        retired = self._board.retired()
        families = AssetFamilies()
        for asset in sorted({*assets, *retired}):
            entry = assets.get(asset)
            if entry is not None and (entry.served or asset not in retired):
                families.add_asset(asset, entry)
            else:  # no longer served here: its life revolutions only (`ResultsBoard.retire`)
                add_retired(families, asset, retired[asset])
        return [*families.all(), *self._server_families(values)]

    def _server_families(self, values: ServerValues) -> list[Metric]:
        build = GaugeMetricFamily(
            "gearwatch_build_info", "gearwatch build (always 1).", labels=["version"]
        )
        build.add_metric([self._version], 1)
        refused = CounterMetricFamily(
            "gearwatch_streams_refused_total",
            "Agent streams (or assets of a Hello) the server refused since it started, by reason.",
            labels=["reason"],
        )
        for reason, count in values.refused.items():
            refused.add_metric([reason.value], count)
        return [
            GaugeMetricFamily("gearwatch_assets", "Assets the server serves.", value=values.assets),
            GaugeMetricFamily(
                "gearwatch_connected_agents", "Agent streams currently open.", value=values.agents
            ),
            refused,
            build,
        ]


class _WithoutCreated:
    """One client metric, exposed without its ``_created`` sample.

    The ``_created`` series prometheus_client adds to histograms and counters
    carry nothing a scrape needs and would be one more name for dashboards to
    ignore. ``prometheus_client.disable_created_metrics()`` would drop them for
    every metric of the process, ours or not; this drops them for ours only.
    """

    def __init__(self, metric: Histogram | Counter) -> None:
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
        self._store_errors = Counter(
            "gearwatch_store_errors",
            "State-store commits that failed, by reason (disk_full, ownership_lost, other).",
            labelnames=["reason"],
            registry=None,
        )
        for reason in STORE_ERROR_REASONS:  # each exists at 0 from the first scrape
            self._store_errors.labels(reason=reason)
        self.registry.register(_WithoutCreated(self._store_errors))

    def store_failed(self, reason: str) -> None:
        """Count a failed commit (``gearwatch_store_errors_total{reason}``)."""
        self._store_errors.labels(reason=reason).inc()

    def observe_latency(self, seconds: float) -> None:
        """Record the processing time of one message."""
        self._latency.observe(seconds)

    # -- gearwatch.server.stream_admission.AdmissionSignals --------------------------

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count refused streams (``gearwatch_streams_refused_total{reason}``)."""
        self.board.refused(reason, count)

    def asset_connected(self, asset: str, connected: bool) -> None:
        """Set ``gearwatch_asset_connected{asset}``."""
        self.board.connected(asset, connected)

    def asset_reserved(self, asset: str) -> None:
        """Hide an asset a Hello reserved until it commits something."""
        self.board.reserve(asset)

    def asset_released(self, asset: str) -> None:
        """Forget a reserved asset that committed nothing."""
        self.board.release(asset)

"""The Prometheus exposition (names, labels, types, values) and its HTTP endpoint."""

from __future__ import annotations

import gzip
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.frames import RejectReason
from gearwatch.server.gaps import GAP_REASONS
from gearwatch.server.metrics import LATENCY_BUCKETS, ServerMetrics
from gearwatch.server.metrics_http import MetricsHttpServer, start_metrics_http
from gearwatch.server.pipeline import AssetPipeline, Scored
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost

DETECTORS = ("optimal_filter", "kurtosis")
LEARN = 20


Samples = dict[str, dict[tuple[str, ...], float]]


def _scrape(metrics: ServerMetrics) -> Samples:
    """Sample name -> {label values, in sorted label-name order: value}, parsed from the text."""
    text = generate_latest(metrics.registry).decode()
    out: Samples = {}
    for family in text_string_to_metric_families(text):
        out.setdefault(family.name, {})
        for sample in family.samples:
            key = tuple(v for _, v in sorted(sample.labels.items()))
            out.setdefault(sample.name, {})[key] = sample.value
    return out


def _types(metrics: ServerMetrics) -> dict[str, str]:
    text = generate_latest(metrics.registry).decode()
    return {f.name: f.type for f in text_string_to_metric_families(text)}


def _values(metrics: ServerMetrics, sample: str) -> dict[tuple[str, ...], float]:
    return _scrape(metrics).get(sample, {})


@pytest.fixture
def metrics() -> ServerMetrics:
    return ServerMetrics(CollectorRegistry(), version="1.2.3")


@pytest.fixture
def pipeline() -> AssetPipeline:
    config = PipelineConfig(tuple(DetectorSpec(d, d) for d in DETECTORS), learn_revolutions=LEARN)
    return AssetPipeline("gearbox-01", config, PluginHost(autoload=False))


def _feed(
    metrics: ServerMetrics, pipeline: AssetPipeline, rows: int, seed: int = 0
) -> list[Scored]:
    block = np.random.default_rng(seed).standard_normal((rows, 256))
    scored = pipeline.process(block)
    metrics.board.record(
        "gearbox-01", scored, pipeline.slots, pipeline.revolutions, 1_700_000_000.0 + rows
    )
    return scored


def test_families_and_types(metrics: ServerMetrics) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS)
    types = _types(metrics)
    gauges = [
        "gearwatch_cdd",
        "gearwatch_score",
        "gearwatch_residual_variance",
        "gearwatch_threshold",
        "gearwatch_learning_progress_ratio",
        "gearwatch_last_revolution_timestamp_seconds",
        "gearwatch_assets",
        "gearwatch_connected_agents",
        "gearwatch_build_info",
    ]
    counters = [
        "gearwatch_revolutions",
        "gearwatch_revolutions_flagged",
        "gearwatch_frames_rejected",
        "gearwatch_detector_errors",
        "gearwatch_frames_dropped",
    ]
    for name in gauges:
        assert types[name] == "gauge", name
    for name in counters:
        assert types[name] == "counter", name
    assert types["gearwatch_processing_latency_seconds"] == "histogram"


def test_known_label_sets_exist_from_the_start(metrics: ServerMetrics) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS, revolutions=1234)
    scrape = _scrape(metrics)
    labels = {("gearbox-01", d) for d in DETECTORS}
    assert scrape["gearwatch_cdd"] == dict.fromkeys(labels, 0.0)
    assert scrape["gearwatch_learning_progress_ratio"] == dict.fromkeys(labels, 0.0)
    assert scrape["gearwatch_revolutions_flagged_total"] == dict.fromkeys(labels, 0.0)
    assert scrape["gearwatch_detector_errors_total"] == dict.fromkeys(labels, 0.0)
    assert scrape["gearwatch_revolutions_total"] == {("gearbox-01",): 1234.0}
    assert scrape["gearwatch_assets"] == {(): 1.0}
    assert scrape["gearwatch_build_info"] == {("1.2.3",): 1.0}
    for unknown_yet in ("gearwatch_score", "gearwatch_threshold", "gearwatch_residual_variance"):
        assert scrape[unknown_yet] == {}, unknown_yet
    assert scrape["gearwatch_last_revolution_timestamp_seconds"] == {}


def test_threshold_omitted_while_learning(metrics: ServerMetrics, pipeline: AssetPipeline) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS)
    _feed(metrics, pipeline, LEARN // 2)
    assert _values(metrics, "gearwatch_threshold") == {}
    progress = _values(metrics, "gearwatch_learning_progress_ratio")
    assert progress == {("gearbox-01", d): 0.5 for d in DETECTORS}
    assert _values(metrics, "gearwatch_revolutions_total") == {("gearbox-01",): LEARN // 2}
    assert _values(metrics, "gearwatch_last_revolution_timestamp_seconds") == {
        ("gearbox-01",): 1_700_000_000.0 + LEARN // 2
    }


def test_monitoring_values_are_the_last_row(
    metrics: ServerMetrics, pipeline: AssetPipeline
) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS)
    _feed(metrics, pipeline, LEARN)
    scored = _feed(metrics, pipeline, 7, seed=1)
    by_detector = {s.detector: s.results for s in scored}
    scrape = _scrape(metrics)
    for detector, results in by_detector.items():
        key = ("gearbox-01", detector)
        assert scrape["gearwatch_score"][key] == results.score[-1]
        assert scrape["gearwatch_threshold"][key] == results.threshold
        assert scrape["gearwatch_cdd"][key] == results.cdd[-1]
        assert scrape["gearwatch_learning_progress_ratio"][key] == 1.0
    rv = scrape["gearwatch_residual_variance"]
    assert rv == {
        ("gearbox-01", "optimal_filter"): by_detector["optimal_filter"].extras["residual_variance"][
            -1
        ]
    }


def _monitoring(cdd: list[int], threshold: float = 2.0) -> DetectorResults:
    return DetectorResults(
        phase=Phase.MONITORING,
        score=np.arange(len(cdd), dtype=np.float64),
        threshold=threshold,
        cdd=np.array(cdd, dtype=np.int8),
        extras={"residual_variance": np.linspace(0.1, 0.2, len(cdd))},
    )


def test_flagged_counts_monitoring_rows_and_counters_are_monotone(
    metrics: ServerMetrics, pipeline: AssetPipeline
) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS)
    slots = pipeline.slots
    learning = DetectorResults(
        phase=Phase.LEARNING,
        score=np.ones(3),
        threshold=2.0,
        cdd=np.ones(3, dtype=np.int8),  # learning rows never count, whatever they say
    )
    history: list[tuple[float, float]] = []
    blocks = [
        [Scored("kurtosis", 0, learning), Scored("kurtosis", 3, _monitoring([1, 0, 1, 1]))],
        [Scored("kurtosis", 7, _monitoring([0, 0]))],
        [Scored("kurtosis", 9, _monitoring([1]))],
        [],
    ]
    revolutions = 0
    for block in blocks:
        revolutions += sum(len(s.results) for s in block)
        metrics.board.record("gearbox-01", block, slots, revolutions, 0.0)
        flagged = _values(metrics, "gearwatch_revolutions_flagged_total")
        total = _values(metrics, "gearwatch_revolutions_total")
        history.append((flagged[("gearbox-01", "kurtosis")], total[("gearbox-01",)]))
    assert [h[0] for h in history] == [3.0, 3.0, 4.0, 4.0]
    assert [h[1] for h in history] == [7.0, 9.0, 10.0, 10.0]
    assert _values(metrics, "gearwatch_cdd")[("gearbox-01", "kurtosis")] == 1.0
    assert _values(metrics, "gearwatch_score")[("gearbox-01", "kurtosis")] == 0.0


def test_detector_errors_come_from_the_slots(
    metrics: ServerMetrics, pipeline: AssetPipeline
) -> None:
    pipeline.slots[1].errors = 3
    metrics.board.record("gearbox-01", [], pipeline.slots, 0, 0.0)
    errors = _values(metrics, "gearwatch_detector_errors_total")
    assert errors == {("gearbox-01", "optimal_filter"): 0.0, ("gearbox-01", "kurtosis"): 3.0}


def test_removed_asset_disappears(metrics: ServerMetrics, pipeline: AssetPipeline) -> None:
    metrics.board.ensure_asset("gearbox-01", DETECTORS)
    metrics.board.ensure_asset("gearbox-02", ["kurtosis"])
    _feed(metrics, pipeline, LEARN + 3)
    metrics.board.reject("gearbox-01", "wrong_length")
    metrics.board.remove_asset("gearbox-01")
    text = generate_latest(metrics.registry).decode()
    assert 'asset="gearbox-01"' not in text
    assert 'asset="gearbox-02"' in text
    assert _values(metrics, "gearwatch_assets") == {(): 1.0}


def test_rejections_per_reason_and_refused_assets(metrics: ServerMetrics) -> None:
    metrics.board.ensure_asset("gearbox-01", ["kurtosis"])
    metrics.board.reject("gearbox-01", "non_finite")
    metrics.board.reject("gearbox-01", "non_finite")
    metrics.board.reject("gearbox-01", "wrong_length")
    metrics.board.reject("intruder", "unknown_asset")
    rejected = _values(metrics, "gearwatch_frames_rejected_total")
    # A served asset has every reason from the start (0 until it happens).
    assert rejected == {
        **{("gearbox-01", reason.value): 0.0 for reason in RejectReason},
        ("gearbox-01", "non_finite"): 2.0,
        ("gearbox-01", "wrong_length"): 1.0,
        ("intruder", "unknown_asset"): 1.0,
    }
    # A refused asset is not served: it has rejections only.
    assert _values(metrics, "gearwatch_assets") == {(): 1.0}
    assert ("intruder",) not in _values(metrics, "gearwatch_revolutions_total")


def test_dropped_frames(metrics: ServerMetrics) -> None:
    metrics.board.ensure_asset("gearbox-01", ["kurtosis"])
    zeros = {("gearbox-01", reason): 0.0 for reason in GAP_REASONS.values()}
    assert _values(metrics, "gearwatch_frames_dropped_total") == zeros
    metrics.board.drop("gearbox-01", "buffer_full", frames=5)
    dropped = _values(metrics, "gearwatch_frames_dropped_total")
    assert dropped == {**zeros, ("gearbox-01", "buffer_full"): 5.0}


def test_connected_agents(metrics: ServerMetrics) -> None:
    metrics.board.agents(+1)
    metrics.board.agents(+1)
    metrics.board.agents(-1)
    assert _values(metrics, "gearwatch_connected_agents") == {(): 1.0}


def test_latency_histogram(metrics: ServerMetrics) -> None:
    metrics.observe_latency(0.0004)
    metrics.observe_latency(0.2)
    buckets = _values(metrics, "gearwatch_processing_latency_seconds_bucket")
    assert buckets[("0.0005",)] == 1.0
    assert buckets[("0.25",)] == 2.0
    assert buckets[("+Inf",)] == 2.0
    assert len(buckets) == len(LATENCY_BUCKETS) + 1
    assert LATENCY_BUCKETS[0] == 0.0005 and LATENCY_BUCKETS[-1] == 10.0
    assert _values(metrics, "gearwatch_processing_latency_seconds_count") == {(): 2.0}


def test_default_registry_carries_process_metrics() -> None:
    metrics = ServerMetrics(version="x")
    types = _types(metrics)
    assert "python_info" in types
    assert "process_resident_memory_bytes" in types


def test_two_servers_in_one_process_do_not_clash() -> None:
    ServerMetrics(version="x")
    ServerMetrics(version="x")


# -- HTTP ----------------------------------------------------------------------

_NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def _get(url: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    request = urllib.request.Request(url, headers=headers or {})
    try:
        with _NO_PROXY.open(request, timeout=30) as response:
            return response.status, dict(response.headers), response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


@pytest.fixture
def served(metrics: ServerMetrics) -> Iterator[tuple[MetricsHttpServer, str]]:
    metrics.board.ensure_asset("gearbox-01", ["kurtosis"])
    server, port = start_metrics_http("127.0.0.1:0", metrics.registry, version="1.2.3")
    try:
        assert port == server.port and port > 0
        yield server, f"http://127.0.0.1:{port}"
    finally:
        server.stop()


def test_http_metrics_in_prometheus_text(served: tuple[MetricsHttpServer, str]) -> None:
    _, base = served
    status, headers, body = _get(f"{base}/metrics")
    assert status == 200
    assert headers["Content-Type"].startswith("text/plain; version=0.0.4")
    families = {f.name: f for f in text_string_to_metric_families(body.decode())}
    assert families["gearwatch_cdd"].samples[0].labels == {
        "asset": "gearbox-01",
        "detector": "kurtosis",
    }


def test_http_openmetrics_negotiation(served: tuple[MetricsHttpServer, str]) -> None:
    _, base = served
    status, headers, body = _get(
        f"{base}/metrics", {"Accept": "application/openmetrics-text; version=1.0.0"}
    )
    assert status == 200
    assert headers["Content-Type"].startswith("application/openmetrics-text")
    assert body.endswith(b"# EOF\n")


def test_http_gzip_negotiation(served: tuple[MetricsHttpServer, str]) -> None:
    _, base = served
    status, headers, body = _get(f"{base}/metrics", {"Accept-Encoding": "gzip"})
    assert status == 200
    assert headers["Content-Encoding"] == "gzip"
    assert b"gearwatch_cdd" in gzip.decompress(body)


def test_http_landing_page(served: tuple[MetricsHttpServer, str]) -> None:
    server, base = served
    status, headers, body = _get(f"{base}/")
    assert status == 200
    assert headers["Content-Type"].startswith("text/html")
    assert b"gearwatch 1.2.3" in body
    assert b'href="/metrics"' in body
    assert server.url == f"{base}/"


def test_http_unknown_path_is_404(served: tuple[MetricsHttpServer, str]) -> None:
    _, base = served
    for path in ("/nope", "/metrics/extra", "/favicon.ico"):
        status, _, _ = _get(f"{base}{path}")
        assert status == 404, path


def test_http_stop_is_idempotent_and_frees_the_port(metrics: ServerMetrics) -> None:
    server, port = start_metrics_http("127.0.0.1:0", metrics.registry)
    server.stop()
    server.stop()
    again, again_port = start_metrics_http(f"127.0.0.1:{port}", metrics.registry)
    try:
        assert again_port == port
        assert _get(f"http://127.0.0.1:{port}/metrics")[0] == 200
    finally:
        again.stop()


def test_http_bad_listen_address(metrics: ServerMetrics) -> None:
    with pytest.raises(ValueError, match="HOST:PORT"):
        start_metrics_http("9109", metrics.registry)


def test_ensure_asset_follows_a_changed_pipeline(metrics: ServerMetrics) -> None:
    metrics.board.ensure_asset("gearbox-01", ["kurtosis", "cepstrum"])
    metrics.board.reject("gearbox-01", "non_finite")
    metrics.board.ensure_asset("gearbox-01", ["kurtosis"], revolutions=5, last_timestamp=12.5)
    assert set(_values(metrics, "gearwatch_cdd")) == {("gearbox-01", "kurtosis")}
    assert _values(metrics, "gearwatch_frames_rejected_total")[("gearbox-01", "non_finite")] == 1.0
    assert _values(metrics, "gearwatch_last_revolution_timestamp_seconds") == {
        ("gearbox-01",): 12.5
    }


def test_records_from_several_threads_while_scraping(
    metrics: ServerMetrics, pipeline: AssetPipeline
) -> None:
    threads_count, blocks = 4, 200
    block = [Scored("kurtosis", 0, _monitoring([0, 1]))]
    start = threading.Barrier(threads_count + 1)

    def stream(index: int) -> None:
        start.wait()
        for i in range(blocks):
            metrics.board.record(f"gearbox-{index}", block, pipeline.slots, 2 * (i + 1), 0.0)

    threads = [threading.Thread(target=stream, args=(i,)) for i in range(threads_count)]
    for thread in threads:
        thread.start()
    start.wait()
    for _ in range(20):
        generate_latest(metrics.registry)
    for thread in threads:
        thread.join()
    flagged = _values(metrics, "gearwatch_revolutions_flagged_total")
    for index in range(threads_count):
        assert flagged[(f"gearbox-{index}", "kurtosis")] == blocks
    assert _values(metrics, "gearwatch_assets") == {(): threads_count}


def test_a_burst_of_batches_renders_once_per_interval_and_a_scrape_shows_the_last(
    monkeypatch: pytest.MonkeyPatch, pipeline: AssetPipeline
) -> None:
    """A saturated stream renders its lines at most once per interval; no value is lost.

    Rendering on every batch was the board's largest cost (≈ 150 µs a batch);
    the scrape must still show the very last batch's values, equal to those
    of a board whose clock lets it render every batch.
    """
    from gearwatch.server import metrics_board

    renders: dict[int, int] = {}
    original = metrics_board.ResultsBoard._render

    def counted(self: metrics_board.ResultsBoard, asset: str) -> None:
        renders[id(self)] = renders.get(id(self), 0) + 1
        original(self, asset)

    monkeypatch.setattr(metrics_board.ResultsBoard, "_render", counted)
    batches, step = 40, 0.01  # 100 batches a second: 0.4 s of them
    slow, fast = [0.0], [0.0]
    monkeypatch.setattr(metrics_board.time, "monotonic", lambda: fast[0])
    reference = ServerMetrics(CollectorRegistry(), version="1.2.3")
    monkeypatch.setattr(metrics_board.time, "monotonic", lambda: slow[0])
    throttled = ServerMetrics(CollectorRegistry(), version="1.2.3")
    for i in range(batches):
        scored = pipeline.process(np.random.default_rng(i).standard_normal((4, 256)))
        for m in (throttled, reference):
            m.board.record("gearbox-01", scored, pipeline.slots, pipeline.revolutions, 1e9 + i)
        slow[0] += step
        fast[0] += 1.0  # one batch a second: rendered every time
    assert renders[id(reference.board)] == batches
    by_stream = renders[id(throttled.board)]
    assert by_stream <= 1 + batches * step / metrics_board.RENDER_INTERVAL_SECONDS
    assert _scrape(throttled) == _scrape(reference)  # the scrape rendered what was stale
    assert _values(throttled, "gearwatch_revolutions_total")[("gearbox-01",)] == 4.0 * batches

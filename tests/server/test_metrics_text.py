"""The cached ``/metrics`` text equals prometheus_client's own rendering of the board."""

from __future__ import annotations

import gzip
import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.metrics_families import AssetFamilies
from gearwatch.server.metrics_http import MetricsHttpServer, start_metrics_http
from gearwatch.server.metrics_text import family_lines, reference_lines

Sample = tuple[str, tuple[tuple[str, str], ...], float]


def _samples(text: str) -> set[Sample]:
    return {
        (s.name, tuple(sorted(s.labels.items())), s.value)
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


@pytest.fixture
def served() -> Iterator[tuple[ServerMetrics, MetricsHttpServer]]:
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    for i in range(5):
        metrics.board.ensure_asset(f"gb-{i}", ["optimal_filter", "kurtosis"], revolutions=i)
    metrics.observe_latency(0.01)
    server, _ = start_metrics_http("127.0.0.1:0", metrics.registry, board=metrics.collector)
    yield metrics, server
    server.stop()


def _get(server: MetricsHttpServer, **headers: str) -> tuple[str, str | None]:
    request = urllib.request.Request(f"{server.url}metrics", headers=headers)
    with urllib.request.urlopen(request) as response:
        body, encoding = response.read(), response.headers.get("Content-Encoding")
    return (gzip.decompress(body) if encoding == "gzip" else body).decode(), encoding


def test_the_scrape_equals_the_classic_exposition_through_every_kind_of_change(
    served: tuple[ServerMetrics, MetricsHttpServer],
) -> None:
    metrics, server = served
    board = metrics.board
    board.reject("gb-1", "non_finite")  # changes that are not a record: rendered at the scrape
    board.drop("gb-2", "buffer_full", 3)
    board.sensor_faults("gb-3", {"flatline": 2})
    board.reject("stranger", "unknown_asset")
    board.remove_asset("gb-4")
    text, _ = _get(server)
    assert _samples(text) == _samples(generate_latest(metrics.registry).decode())
    assert 'asset="gb-4"' not in text and text.count("# HELP gearwatch_cdd ") == 1
    assert 'gearwatch_frames_dropped_total{asset="gb-2",reason="buffer_full"} 3.0' in text


def test_gzip_and_openmetrics_are_served_too(
    served: tuple[ServerMetrics, MetricsHttpServer],
) -> None:
    metrics, server = served
    zipped, encoding = _get(server, **{"Accept-Encoding": "gzip"})
    assert encoding == "gzip"
    assert _samples(zipped) == _samples(generate_latest(metrics.registry).decode())
    open_metrics, _ = _get(server, Accept="application/openmetrics-text; version=1.0.0")
    assert open_metrics.rstrip().endswith("# EOF")  # the classic path serves it


def test_lines_are_rendered_when_an_asset_changes_not_at_every_scrape() -> None:
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    metrics.board.ensure_asset("gb", ["kurtosis"])
    first = metrics.collector.text()
    assert metrics.collector.text() == first  # nothing changed: the same lines
    metrics.board.reject("gb", "bad_speed")
    assert 'reason="bad_speed"' in metrics.collector.text()


def test_the_lines_are_byte_for_byte_what_prometheus_client_writes() -> None:
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    board = metrics.board
    board.ensure_asset('gb-"odd"\\id', ["optimal_filter", "cepstrum"], revolutions=7)
    board.reject('gb-"odd"\\id', "non_finite")
    board.sensor_faults('gb-"odd"\\id', {"flatline": 2})
    assets, _ = board._snapshot()
    for name, values in assets.items():
        families = AssetFamilies()
        families.add_asset(name, values)
        assert family_lines(families.all()) == reference_lines(families.all())


def test_a_scrape_of_some_names_is_served_from_the_kept_lines_too(
    served: tuple[ServerMetrics, MetricsHttpServer],
) -> None:
    metrics, server = served
    wanted = ("gearwatch_last_revolution_timestamp_seconds", "gearwatch_revolutions_total")
    query = "&".join(f"name[]={name}" for name in wanted)
    request = urllib.request.Request(f"{server.url}metrics?{query}")
    with urllib.request.urlopen(request) as response:
        text = response.read().decode()
    classic = metrics.registry.restricted_registry(wanted)
    assert _samples(text) == _samples(generate_latest(classic).decode())
    assert {name for name, _, _ in _samples(text)} == {"gearwatch_revolutions_total"}

"""The status page at ``/`` on the metrics port: real server, real HTTP, its bounds and escaping."""

from __future__ import annotations

import html
import math
import random
import re
import ssl
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.app import ServerApp
from gearwatch.server.config import MetricsConfig
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.metrics_http import start_metrics_http
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.security_config import TlsFiles
from gearwatch.server.status_page import ASSET_PAGES_CACHED, StatusPage
from gearwatch.server.status_page_data import (
    METRIC_NAMES,
    AssetView,
    DetectorView,
    FleetSnapshot,
    TrendStore,
    build_snapshot,
)
from gearwatch.server.status_page_html import asset_page, fleet_page
from gearwatch.server.status_page_svg import MAX_LINE_POINTS, Line, line_chart, reduce_points
from tests.server.pki import make_pki
from tests.server.running import scrape
from tests.server.status_fleet import DETECTORS, FAULTY, HEALTHY, fleet_config, fleet_server

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT = 10.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    with fleet_server(tmp_path_factory.mktemp("status") / "state.sqlite") as app:
        yield app


def get(url: str, context: ssl.SSLContext | None = None) -> tuple[int, str, dict[str, str]]:
    """Status, body and headers of a GET; error statuses returned, not raised."""
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT, context=context) as response:
            return response.status, response.read().decode(), dict(response.headers)
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode(), dict(err.headers)


def base(app: ServerApp) -> str:
    return f"http://127.0.0.1:{app.metrics_port}/"


def table_rows(page: str) -> list[tuple[str, str]]:
    """(asset, row class) of each asset's first row in the fleet table, in order."""
    found = re.findall(r'<tr class="(\w+)" data-asset="([^"]+)"><td(?: rowspan="\d+")?><a ', page)
    return [(asset, css) for css, asset in found]


# -- the fleet table ---------------------------------------------------------------------------


def test_the_fleet_table_lists_every_asset_flagged_first_with_the_metrics_values(
    server: ServerApp,
) -> None:
    status, page, headers = get(base(server))
    assert status == 200 and headers["Content-Type"] == "text/html; charset=utf-8"
    samples = scrape(server)
    rows = table_rows(page)
    assert sorted(a for a, _ in rows) == sorted([FAULTY, *HEALTHY])

    def cdd(asset: str, detector: str) -> float:
        return samples[("gearwatch_cdd", (("asset", asset), ("detector", detector)))]

    flagged = {a for a, _ in rows if any(cdd(a, d) == 1 for d in DETECTORS)}
    assert FAULTY in flagged  # the spalled gearbox alarms on its last revolution
    assert [a for a, _ in rows[: len(flagged)]] == sorted(flagged)  # flagged first, by id
    for asset, css in rows:
        assert (css == "alarm") == (asset in flagged)
    # each detector's cells carry the registry's values: C_dd, severity, S_d
    for detector in DETECTORS:
        labels = (("asset", FAULTY), ("detector", detector))
        severity = samples[("gearwatch_severity_ratio", labels)]
        threshold = samples[("gearwatch_threshold", labels)]
        cells = (
            f'<td>{detector}</td><td>monitoring</td><td class="num">1</td>'
            f'<td class="num">{severity:.3g}</td>'
        )
        assert cells in page
        assert f'<td class="num">{threshold:.4g}</td>' in page
    assert f"{len(flagged)} flagged" in page
    assert '<meta http-equiv="refresh" content="3600">' in page
    last = samples[("gearwatch_last_revolution_timestamp_seconds", (("asset", FAULTY),))]
    assert html.escape(_utc(last)) in page


def _utc(timestamp: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(timestamp))


def test_a_page_is_rendered_once_per_sample_however_often_it_is_read(server: ServerApp) -> None:
    page = server.status_page
    assert page is not None
    page.sample()
    before = page.renders
    bodies = {get(base(server))[1] for _ in range(5)}
    bodies |= {get(base(server) + f"asset/{FAULTY}")[1] for _ in range(5)}
    assert len(bodies) == 2 and page.renders == before + 2
    page.sample()
    get(base(server))
    assert page.renders == before + 3  # a new sample: rendered again


def test_the_asset_page_has_its_trend_and_its_alarm_evidence_as_images(server: ServerApp) -> None:
    page = server.status_page
    assert page is not None
    for _ in range(3):
        page.sample()
    status, body, headers = get(base(server) + f"asset/{FAULTY}")
    assert status == 200
    assert "script-src" not in headers["Content-Security-Policy"]  # default-src 'none': no script
    assert "<script" not in body
    titles = re.findall(r"<svg [^>]*><title>([^<]*)</title>", body)
    for detector in DETECTORS:
        assert f"{detector} trend" in titles and f"{detector} life trend" in titles
    assert {"TSA", "residual", "difference signal", "order spectrum"} <= set(titles)
    # the trend chart of each detector draws score and S_d with one vertex per sample
    trend = page.trends.trend(FAULTY)
    assert trend is not None and trend.times.shape[0] >= 4
    chart = body[body.index("<title>gear_health trend</title>") :].split("</svg>")[0]
    paths = re.findall(r'<path d="([^"]+)"', chart)
    assert len(paths) == 2 and all(
        p.count("M") + p.count("L") == trend.times.shape[0] for p in paths
    )
    assert '<table id="flags">' in body and "tsa" in body


def test_an_unknown_asset_is_a_404_page_and_a_malformed_id_a_400_page(server: ServerApp) -> None:
    status, body, _ = get(base(server) + "asset/no-such-gearbox")
    assert status == 404 and "no asset &#x27;no-such-gearbox&#x27; on this server" in body
    for path, shown in (
        ("asset/%3Cscript%3Ealert(1)%3C%2Fscript%3E", "&lt;script&gt;alert(1)&lt;/script&gt;"),
        ("asset/gearbox-01%0A", "gearbox-01\\n"),
        ("asset/", "asset id &#x27;&#x27;"),
        ("asset/g%C3%A9ar", "g\u00e9ar"),
    ):
        status, body, _ = get(base(server) + path)
        assert status == 400, path
        assert shown in body and "<script>" not in body
    assert get(base(server) + "?page=x")[0] == 400
    assert get(base(server) + "?page=0")[0] == 404
    assert get(base(server) + "?page=2")[0] == 404  # three assets: one page
    assert get(base(server) + "nothing-here")[0] == 404
    request = urllib.request.Request(base(server), method="POST", data=b"")
    with pytest.raises(urllib.error.HTTPError) as caught:
        urllib.request.urlopen(request, timeout=TIMEOUT)
    assert caught.value.code == 405


def test_the_connection_column_is_the_per_asset_gauge_where_there_is_one(
    server: ServerApp,
) -> None:
    page = get(base(server))[1]
    samples = scrape(server)
    for asset in (FAULTY, *HEALTHY):
        gauge = samples.get(("gearwatch_asset_connected", (("asset", asset),)))
        shown = "–" if gauge is None else "connected" if gauge == 1 else "not connected"
        row = page[page.index(f'data-asset="{asset}"') :]
        assert row.split("</td>")[1].endswith(f'<td rowspan="2">{shown}')


def test_the_values_read_from_the_exposition_are_the_registrys(server: ServerApp) -> None:
    assert server.status_page is not None
    from_text = server.status_page._read_metrics()  # what the endpoint hands the page
    scraped: dict[str, dict[tuple[str, str], float | None]] = {name: {} for name in METRIC_NAMES}
    for (name, labels), value in scrape(server).items():
        named = dict(labels)
        if name in scraped and "asset" in named:
            key = (named["asset"], named.get("detector", ""))
            scraped[name][key] = None if math.isnan(value) else value
    plain = {
        name: {key: None if math.isnan(v) else v for key, v in values.items()}
        for name, values in from_text.items()
    }
    assert plain == scraped
    assert plain["gearwatch_score"] and plain["gearwatch_last_revolution_timestamp_seconds"]


def test_metrics_are_served_beside_the_page(server: ServerApp) -> None:
    status, body, _ = get(base(server) + "metrics")
    assert status == 200 and "gearwatch_cdd{" in body


def test_the_page_reads_the_metrics_the_readme_documents() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"^\| `(gearwatch_[a-z_]+)` \|", readme, re.MULTILINE))
    served = set(METRIC_NAMES) - {"gearwatch_asset_connected"}  # read where it exists
    assert served <= documented


# -- paging, ordering, budget ------------------------------------------------------------------


def _rows(
    seed: int, count: int
) -> tuple[list[AssetStatusData], dict[str, dict[tuple[str, str], float]]]:
    rng = random.Random(seed)
    rows, samples = [], {name: {} for name in METRIC_NAMES}
    for i in rng.sample(range(10 * count), count):
        asset = f"gb-{i:04d}"
        cdd = rng.random() < 0.3
        severity = rng.choice([0.1, 0.8, 1.2 if cdd else 0.5])
        rows.append(
            AssetStatusData(
                asset, i, 100, (DetectorStatusData("d", "monitoring", 1.0, 2.0, int(cdd)),)
            )
        )
        samples["gearwatch_cdd"][(asset, "d")] = float(cdd)
        samples["gearwatch_severity_ratio"][(asset, "d")] = severity
        samples["gearwatch_score"][(asset, "d")] = rng.random() * 4
    return rows, samples


@pytest.mark.parametrize("seed", range(20))
def test_the_order_is_alarms_then_warnings_then_the_rest_each_by_id(seed: int) -> None:
    rows, samples = _rows(seed, 30)
    snapshot = build_snapshot(rows, samples, taken=0.0, generation=1)
    tiers = [v.tier for v in snapshot.assets]
    assert tiers == sorted(tiers)
    for tier in set(tiers):
        ids = [v.asset for v in snapshot.assets if v.tier == tier]
        assert ids == sorted(ids)
    for view in snapshot.assets:
        severity = samples["gearwatch_severity_ratio"][(view.asset, "d")]
        flagged = samples["gearwatch_cdd"][(view.asset, "d")] == 1
        assert view.tier == (0 if flagged else 1 if severity >= 0.75 else 2)


def test_paging_says_which_assets_of_how_many_and_links_the_next() -> None:
    metrics = ServerMetrics(CollectorRegistry())
    rows, _ = _rows(3, 45)

    class Source:
        def status(self) -> list[AssetStatusData]:
            return rows

        def evidence(self, asset: str) -> list[bytes] | None:
            return None

    page = StatusPage(metrics.registry, version="t", per_page=20)
    page._source = Source()  # sample by hand, without the thread
    page.sample()
    first, second, third = (page.fleet(n).decode() for n in (1, 2, 3))
    assert "Assets 1–20 of 45 (page 1 of 3" in first and '<a href="?page=2">next</a>' in first
    assert "Assets 41–45 of 45 (page 3 of 3" in third and "next" not in third
    listed = [a for p in (first, second, third) for a, _ in table_rows(p)]
    assert sorted(listed) == sorted(r.asset for r in rows) and len(listed) == 45


def test_the_trend_ring_keeps_its_budget() -> None:
    store = TrendStore(points=8, max_assets=3)
    for step in range(20):
        views = tuple(
            AssetView(f"gb-{i}", 0, None, None, None, (_view("d", float(step)),))
            for i in range(5 if step < 10 else 2)  # three assets leave at step 10
        )
        store.add(FleetSnapshot(taken=float(step), generation=step, assets=views))
    assert store.assets() == ["gb-0", "gb-1"]
    trend = store.trend("gb-0")
    assert trend is not None
    assert trend.times.tolist() == [float(s) for s in range(12, 20)]  # the newest 8
    assert trend.series["d"][0].tolist() == [float(s) for s in range(12, 20)]
    assert store.nbytes() == 2 * (8 * 8 + 8 * (4 + 4 + 1))
    assert store.trend("gb-4") is None


def _view(name: str, score: float, cdd: int = 0) -> DetectorView:
    return DetectorView(name, "monitoring", 1.0, cdd, score, 1.0, 0.5, None)


def test_at_most_asset_pages_cached_pages_are_kept() -> None:
    metrics = ServerMetrics(CollectorRegistry())
    rows, _ = _rows(4, ASSET_PAGES_CACHED + 10)

    class Source:
        def status(self) -> list[AssetStatusData]:
            return rows

        def evidence(self, asset: str) -> list[bytes] | None:
            return None

    page = StatusPage(metrics.registry, version="t")
    page._source = Source()
    page.sample()
    for row in rows:
        page.asset(row.asset)
    assert len(page._assets) == ASSET_PAGES_CACHED
    renders = page.renders
    page.asset(rows[-1].asset)  # the most recent is still kept
    assert page.renders == renders
    page.asset(rows[0].asset)  # the oldest was dropped
    assert page.renders == renders + 1


# -- escaping and size ---------------------------------------------------------------------------

HOSTILE = '<img src=x onerror="alert(1)">&'


def test_every_text_is_escaped() -> None:
    view = AssetView("gb-1", 10, 9, 1.0, True, (_view(HOSTILE, 3.0, cdd=1),))
    snapshot = FleetSnapshot(taken=2.0, generation=1, assets=(view,))
    records = [
        {"type": "summary", "flagged": HOSTILE, "max_records": 32, "capture_every": 256},
        {
            "type": "flag",
            "detector": HOSTILE,
            "revolution": HOSTILE,
            "timestamp": 1.0,
            "score": 3.0,
            "threshold": 1.0,
            "severity": 1.2,
            "evidence_revolution": HOSTILE,
            "evidence": {"kind": "tsa", "tsa": [0.0, 1.0, 0.5], "orders": [0, 2.0, 1.0]},
        },
        {
            "type": "trend",
            "detector": HOSTILE,
            "revolution": [1, 2],
            "score": [1, 2],
            "threshold": [1, 1],
            "cdd": [0, 1],
        },
    ]
    trend = TrendStore()
    trend.add(snapshot)
    pages = [
        fleet_page(snapshot, version=HOSTILE, page=1, per_page=10, refresh=10).decode(),
        asset_page(
            view,
            trend.trend("gb-1"),
            records,
            version="t",
            taken=2.0,
            refresh=10,
            sample_seconds=10,
        ).decode(),
    ]
    for body in pages:
        assert "<img" not in body and 'onerror="' not in body
        assert html.escape(HOSTILE) in body


def test_a_chart_stays_bounded_and_breaks_at_gaps() -> None:
    rng = np.random.default_rng(0)
    y = rng.standard_normal(200_000)
    y[1000] = 50.0  # an impact must survive the reduction
    x, kept = reduce_points(np.arange(y.size, dtype=np.float64), y)
    assert x.size <= MAX_LINE_POINTS and kept.max() == 50.0
    svg = line_chart([Line("l", np.arange(y.size), y, "#000")])
    assert len(svg) < 40_000
    gappy = line_chart([Line("l", [0, 1, 2, 3, 4], [1.0, 2.0, math.nan, 3.0, None], "#000")])
    path = re.findall(r'<path d="([^"]+)"', gappy)[0]
    assert path.count("M") == 2 and path.count("L") == 1


# -- TLS: the page has the port's certificates -----------------------------------------------------


def test_the_page_needs_the_client_certificate_metrics_needs(tmp_path: Path) -> None:
    pki = make_pki(tmp_path / "pki", clients=("prometheus",))
    tls = TlsFiles(pki.server.cert, pki.server.key, pki.ca)
    with fleet_server(
        tmp_path / "state.sqlite", healthy=(), metrics=MetricsConfig("127.0.0.1:0", tls)
    ) as app:
        url = f"https://127.0.0.1:{app.metrics_port}/"
        trusted = ssl.create_default_context(cafile=pki.ca)
        trusted.load_cert_chain(pki.files("prometheus").cert, pki.files("prometheus").key)
        status, body, _ = get(url, trusted)
        assert status == 200 and FAULTY in body
        assert get(url + f"asset/{FAULTY}", trusted)[0] == 200
        for path in ("", f"asset/{FAULTY}", "metrics"):
            with pytest.raises((urllib.error.URLError, ssl.SSLError, ConnectionError)):
                get(url + path, ssl.create_default_context(cafile=pki.ca))  # no certificate


def test_without_a_status_page_the_landing_page_stays() -> None:
    server, _ = start_metrics_http("127.0.0.1:0", ServerMetrics(CollectorRegistry()).registry)
    try:
        status, body, _ = get(server.url)
        assert status == 200 and '<a href="/metrics">' in body
        assert get(server.url + "asset/gb")[0] == 404
    finally:
        server.stop()


def test_the_sampling_thread_stops_with_the_server(tmp_path: Path) -> None:
    app = ServerApp(
        fleet_config(tmp_path / "s.sqlite"),
        registry=CollectorRegistry(),
        host=PluginHost(autoload=False),
        status_sample_seconds=3600.0,
    )
    app.start()
    page = app.status_page
    assert page is not None and page._thread is not None and page._thread.is_alive()
    thread = page._thread
    app.stop()
    assert not thread.is_alive()

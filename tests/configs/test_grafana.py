"""The Grafana provisioning and dashboards: structure, fixed uids, and the metric names used."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from gearwatch.server.pipeline_config import DEFAULT_PIPELINE
from tests.configs.dashboards import (
    BASELINE_DETECTORS,
    BASELINES_PANEL,
    DASHBOARDS_DIR,
    DATASOURCE_UID,
    GRAFANA_DIR,
    SCOPE_VARIABLES,
    iter_panels,
    known_series,
    load_dashboards,
    metric_names,
    panel_queries,
    require_tool,
    substitute,
)

FLEET = "gearwatch-fleet.json"
ASSET = "gearwatch-asset.json"
UIDS = {FLEET: "gearwatch-fleet", ASSET: "gearwatch-asset"}


@pytest.fixture(scope="module")
def dashboards() -> dict[str, dict[str, Any]]:
    return load_dashboards()


def test_both_dashboards_are_shipped(dashboards: dict[str, dict[str, Any]]) -> None:
    assert set(dashboards) == set(UIDS)


@pytest.mark.parametrize("name", sorted(UIDS))
def test_dashboard_has_fixed_uid_and_no_id(
    dashboards: dict[str, dict[str, Any]], name: str
) -> None:
    dashboard = dashboards[name]
    assert dashboard["uid"] == UIDS[name]
    assert len(dashboard["uid"]) <= 40
    assert "id" not in dashboard, f"{name}: a dashboard id is instance-specific; leave it out"
    assert dashboard["title"]
    assert "gearwatch" in dashboard["tags"]
    assert isinstance(dashboard["schemaVersion"], int)


@pytest.mark.parametrize("name", sorted(UIDS))
def test_every_panel_queries_the_fixed_datasource(
    dashboards: dict[str, dict[str, Any]], name: str
) -> None:
    panels = list(iter_panels(dashboards[name]))
    assert panels
    ids = [panel["id"] for panel in panels]
    assert len(ids) == len(set(ids)), f"{name}: panel ids repeat"
    for panel in panels:
        if panel["type"] in ("row", "text"):
            continue
        where = f"{name} / {panel.get('title')!r}"
        assert panel.get("title"), where
        assert panel["datasource"] == {"type": "prometheus", "uid": DATASOURCE_UID}, where
        targets = panel.get("targets", [])
        assert any(t.get("expr") for t in targets), f"{where}: no target with an expr"
        ref_ids = [t["refId"] for t in targets]
        assert len(ref_ids) == len(set(ref_ids)), where
        for target in targets:
            assert target["datasource"]["uid"] == DATASOURCE_UID, where
            assert target.get("expr"), f"{where}: target {target.get('refId')} has no expr"


@pytest.mark.parametrize("name", sorted(UIDS))
def test_every_expr_uses_known_series(dashboards: dict[str, dict[str, Any]], name: str) -> None:
    """A metric renamed on the server (or misspelt here) fails this test."""
    known = known_series()
    for panel in iter_panels(dashboards[name]):
        for target in panel.get("targets", []):
            used = metric_names(target["expr"])
            assert used, f"{name} / {panel['title']!r}: selects no series"
            unknown = used - known
            assert not unknown, f"{name} / {panel['title']!r}: unknown series {sorted(unknown)}"


def test_metric_names_sees_a_renamed_metric() -> None:
    expr = 'sum by (asset) (rate(gearwatch_revs_total{asset="$asset"}[5m])) or on () vector(0)'
    assert metric_names(expr) == {"gearwatch_revs_total"}
    assert metric_names(expr) - known_series() == {"gearwatch_revs_total"}
    quantile = "histogram_quantile(0.99, sum by (le) (rate({}[5m])))"
    bucket = "gearwatch_processing_latency_seconds_bucket"
    assert metric_names(quantile.format(bucket)) == {bucket}
    assert metric_names("time() - gearwatch_last_revolution_timestamp_seconds > 3e2") == {
        "gearwatch_last_revolution_timestamp_seconds"
    }


def test_asset_dashboard_has_the_asset_variable(dashboards: dict[str, dict[str, Any]]) -> None:
    (variable,) = (v for v in dashboards[ASSET]["templating"]["list"] if v["name"] == "asset")
    assert variable["type"] == "query"
    assert variable["datasource"]["uid"] == DATASOURCE_UID
    query = f"label_values(gearwatch_revolutions_total{{{SCOPE}}}, asset)"
    assert variable["definition"] == query
    assert variable["query"]["query"] == query
    assert not variable["multi"] and not variable["includeAll"]


SCOPE = 'site=~"$site", plant=~"$plant", instance=~"$instance"'


@pytest.mark.parametrize("name", sorted(UIDS))
def test_site_plant_and_instance_select_every_panel(
    dashboards: dict[str, dict[str, Any]], name: str
) -> None:
    """Site and plant come from the scrape config's target labels (and so does instance)."""
    variables = {v["name"]: v for v in dashboards[name]["templating"]["list"]}
    for label in SCOPE_VARIABLES:
        variable = variables[label]
        assert variable["type"] == "query" and variable["datasource"]["uid"] == DATASOURCE_UID
        assert variable["multi"] and variable["includeAll"] and variable["allValue"] == ".*"
        assert variable["query"]["query"].startswith('label_values(up{job="gearwatch"')
        assert variable["query"]["query"].endswith(f", {label})")
    names = [v["name"] for v in dashboards[name]["templating"]["list"]]
    assert names[:3] == list(SCOPE_VARIABLES)  # chained: site, then plant, then server
    for panel in iter_panels(dashboards[name]):
        for target in panel.get("targets", []):
            expr = target["expr"]
            selectors = len(re.findall(r"(?<![\w:])[a-zA-Z_:][\w:]*\{", expr))
            assert selectors and expr.count(SCOPE) == selectors, f"{panel['title']!r}: {expr}"


def _panel_exprs(dashboard: dict[str, Any]) -> dict[str, str]:
    return {
        p["title"]: " ".join(t["expr"] for t in p.get("targets", []))
        for p in iter_panels(dashboard)
    }


@pytest.mark.parametrize("name", sorted(UIDS))
def test_sensor_faults_dropped_frames_and_severity_have_panels(
    dashboards: dict[str, dict[str, Any]], name: str
) -> None:
    exprs = _panel_exprs(dashboards[name])
    wanted = {
        "Sensor faults": "gearwatch_sensor_faults_total",
        "Dropped frames": "gearwatch_frames_dropped_total",
        "Severity": "gearwatch_severity_ratio",
    }
    for title, series in wanted.items():
        found = [t for t, e in exprs.items() if t.startswith(title) and series in e]
        assert found, f"{name}: no {title!r} panel on {series}"
    # counters that have not happened yet still draw a 0 line (the revolutions' rate times 0)
    for title in ("Sensor faults", "Dropped frames"):
        assert "0 * sum" in exprs[title], exprs[title]


def test_severity_panels_mark_the_warning_and_the_alarm(
    dashboards: dict[str, dict[str, Any]],
) -> None:
    for name in UIDS:
        (panel,) = (p for p in iter_panels(dashboards[name]) if p["title"].startswith("Severity"))
        steps = panel["fieldConfig"]["defaults"]["thresholds"]["steps"]
        assert [s["value"] for s in steps] == [None, 0.75, 1]


def test_the_fleet_shows_refused_streams_by_reason(
    dashboards: dict[str, dict[str, Any]],
) -> None:
    """Refused streams (issue #15, item 1): the server's counter, per server and reason."""
    (panel,) = (p for p in iter_panels(dashboards[FLEET]) if "Refused streams" in p["title"])
    assert panel["type"] == "timeseries"
    (target,) = panel["targets"]
    assert "gearwatch_streams_refused_total" in target["expr"]
    assert "reason" in target["legendFormat"]


def test_every_asset_panel_selects_the_asset(dashboards: dict[str, dict[str, Any]]) -> None:
    for panel in iter_panels(dashboards[ASSET]):
        for target in panel.get("targets", []):
            assert 'asset="$asset"' in target["expr"], f"{panel['title']!r}: not filtered by $asset"


def test_asset_dashboard_shows_the_papers_quantities(dashboards: dict[str, dict[str, Any]]) -> None:
    """σ_r² and gear_health's score against S_d, the C_dd timeline, and the two baselines."""
    panels = {p["title"]: p for p in iter_panels(dashboards[ASSET])}
    exprs = {title: [t["expr"] for t in p["targets"]] for title, p in panels.items()}
    for title, series, detector in (
        ("σ_r² against S_d (optimal_filter)", "gearwatch_residual_variance", "optimal_filter"),
        ("gear_health score against S_d", "gearwatch_score", "gear_health"),
    ):
        assert title in panels, sorted(panels)
        selector = f'{{asset="$asset", detector="{detector}", {SCOPE}}}'
        assert exprs[title] == [
            f"max without (instance, pod, replica) ({series}{selector})",
            f"max without (instance, pod, replica) (gearwatch_threshold{selector})",
        ], exprs[title]
    timelines = [p for p in panels.values() if p["type"] == "state-timeline"]
    assert any("gearwatch_cdd" in t["expr"] for p in timelines for t in p["targets"])
    # The baselines: one panel, whichever of the two the pipeline runs, named in its
    # title and said to be empty on the default pipeline.
    baselines = panels[BASELINES_PANEL]
    assert all(detector in BASELINES_PANEL for detector in BASELINE_DETECTORS)
    selector = f'{{asset="$asset", detector=~"{"|".join(BASELINE_DETECTORS)}", {SCOPE}}}'
    assert exprs[BASELINES_PANEL] == [
        f"max without (instance, pod, replica) (gearwatch_score{selector})",
        f"max without (instance, pod, replica) (gearwatch_threshold{selector})",
    ], exprs[BASELINES_PANEL]
    assert [t["legendFormat"] for t in baselines["targets"]] == [
        "{{detector}} score",
        "{{detector}} S_d",
    ]
    assert "Empty unless the asset's pipeline lists them" in baselines["description"]
    # No panel is left on one baseline alone (they are not in the default pipeline).
    for title, queries in exprs.items():
        for detector in BASELINE_DETECTORS:
            assert not any(f'detector="{detector}"' in q for q in queries), title


def test_every_default_detector_has_its_score_panel(dashboards: dict[str, dict[str, Any]]) -> None:
    """Each detector a default deployment runs is drawn against its S_d; no baseline is one."""
    against = [
        t["expr"]
        for p in iter_panels(dashboards[ASSET])
        if "against S_d" in p["title"] and p["title"] != BASELINES_PANEL
        for t in p["targets"]
    ]
    default = [spec.name for spec in DEFAULT_PIPELINE.detectors]
    assert default and not set(default) & set(BASELINE_DETECTORS), default
    for detector in default:
        mine = [e for e in against if f'detector="{detector}"' in e]
        assert any("gearwatch_threshold" in e for e in mine), f"{detector}: no S_d panel"
        assert any("gearwatch_threshold" not in e for e in mine), f"{detector}: no score line"


def test_fleet_dashboard_covers_the_fleet_view(dashboards: dict[str, dict[str, Any]]) -> None:
    exprs = " ".join(_panel_exprs(dashboards[FLEET]).values())
    for series in (
        "gearwatch_cdd",
        "gearwatch_learning_progress_ratio",
        "gearwatch_revolutions_total",
        "gearwatch_frames_rejected_total",
    ):
        assert series in exprs, series


def test_panel_queries_substitute_every_variable() -> None:
    queries = list(panel_queries(asset="gearbox-07"))
    assert {q.dashboard for q in queries} == set(UIDS.values())
    for query in queries:
        assert "$" not in query.expr and "[[" not in query.expr, query
    assert any('asset="gearbox-07"' in q.expr for q in queries)
    assert substitute(
        "x[$__rate_interval] ${asset} $asset", {"asset": "a", "__rate_interval": "1m"}
    ) == ("x[1m] a a")


def test_panel_queries_are_valid_promql(tmp_path: Path) -> None:
    """Promtool parses every panel query (as a recording rule): a typo fails here, offline."""
    promtool = require_tool("promtool", "prometheus")
    rules = [
        {"record": f"dashboard_query_{i}", "expr": query.expr}
        for i, query in enumerate(panel_queries())
    ]
    path = tmp_path / "dashboard-queries.rules.yml"
    path.write_text(
        yaml.safe_dump({"groups": [{"name": "dashboards", "rules": rules}]}, allow_unicode=True),
        encoding="utf-8",
    )
    result = subprocess.run(
        [promtool, "check", "rules", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr


# --- provisioning ------------------------------------------------------------


def _provisioning(kind: str) -> dict[str, Any]:
    data = yaml.safe_load((GRAFANA_DIR / "provisioning" / kind / "gearwatch.yml").read_text())
    assert isinstance(data, dict)
    assert data["apiVersion"] == 1
    return data


def test_datasource_provisioning() -> None:
    (source,) = _provisioning("datasources")["datasources"]
    assert source["uid"] == DATASOURCE_UID
    assert source["type"] == "prometheus"
    assert source["url"].startswith("http")


def test_dashboard_provisioning_is_a_file_provider() -> None:
    (provider,) = _provisioning("dashboards")["providers"]
    assert provider["type"] == "file"
    assert provider["options"]["path"].startswith("/")
    assert provider["allowUiUpdates"] is False  # the JSON files are the source of truth
    assert DASHBOARDS_DIR.is_dir()

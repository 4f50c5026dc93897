"""The shipped dashboards and rules, their queries, and the metric names they may use.

Shared by the config tests and by the integration test that runs every panel
query against a real Prometheus::

    from tests.configs.dashboards import panel_queries

    for query in panel_queries(asset="gearbox-01"):
        result = prometheus.query(query.expr)  # must return series
        assert result, f"{query.dashboard} / {query.panel}: no series for {query.expr}"

`require_tool` finds the Debian tools (promtool, amtool, prometheus,
alertmanager) under one rule: skip where they are missing, fail in CI.

Files are found by path from the repository, so a test can point a real
Prometheus at `RULES_FILE` and Grafana at `DASHBOARDS_DIR` as they are.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

__all__ = [
    "ALERTMANAGER_EXAMPLE",
    "BASELINES_PANEL",
    "BASELINE_DETECTORS",
    "DASHBOARDS_DIR",
    "DATASOURCE_UID",
    "EXPORTED_METRICS",
    "GRAFANA_DIR",
    "PROMETHEUS_DIR",
    "PROMETHEUS_EXAMPLE",
    "PROMETHEUS_SERIES",
    "PROMTOOL_TESTS_DIR",
    "REPO",
    "RULES_FILE",
    "SCOPE_VARIABLES",
    "PanelQuery",
    "iter_panels",
    "known_series",
    "load_dashboards",
    "load_rules",
    "metric_names",
    "panel_queries",
    "recorded_names",
    "require_tool",
    "substitute",
]

REPO = Path(__file__).resolve().parents[2]
PROMETHEUS_DIR = REPO / "configs" / "prometheus"
RULES_FILE = PROMETHEUS_DIR / "gearwatch.rules.yml"
PROMETHEUS_EXAMPLE = PROMETHEUS_DIR / "prometheus.example.yml"
ALERTMANAGER_EXAMPLE = PROMETHEUS_DIR / "alertmanager.example.yml"
PROMTOOL_TESTS_DIR = PROMETHEUS_DIR / "tests"
GRAFANA_DIR = REPO / "configs" / "grafana"
DASHBOARDS_DIR = GRAFANA_DIR / "dashboards"

DATASOURCE_UID = "gearwatch-prometheus"
"""The fixed uid of the provisioned data source every panel refers to."""

BASELINE_DETECTORS = ("kurtosis", "cepstrum")
"""The paper's baselines: run only where a pipeline lists them (not the default pipeline)."""

BASELINES_PANEL = "Baseline scores against S_d (kurtosis, cepstrum: when configured)"
"""The asset panel of `BASELINE_DETECTORS`: empty unless the asset's pipeline lists one."""

# The metric contract of the server (the names it exports, nothing else). A
# rename on either side must fail a test, so this list is spelled out here
# rather than read from the server.
_GAUGES = (
    "gearwatch_cdd",
    "gearwatch_score",
    "gearwatch_residual_variance",
    "gearwatch_threshold",
    "gearwatch_learning_progress_ratio",
    "gearwatch_severity_ratio",
    "gearwatch_operating_bin_active",
    "gearwatch_operating_bin_learning_progress_ratio",
    "gearwatch_last_revolution_timestamp_seconds",
    "gearwatch_assets",
    "gearwatch_connected_agents",
    "gearwatch_asset_connected",
    "gearwatch_build_info",
)
_COUNTERS = (
    "gearwatch_revolutions_total",
    "gearwatch_revolutions_flagged_total",
    "gearwatch_frames_rejected_total",
    "gearwatch_detector_errors_total",
    "gearwatch_frames_dropped_total",
    "gearwatch_sensor_faults_total",
    "gearwatch_operating_bin_revolutions_total",
    "gearwatch_streams_refused_total",
)
_HISTOGRAMS = ("gearwatch_processing_latency_seconds",)

EXPORTED_METRICS: frozenset[str] = frozenset(
    (
        *_GAUGES,
        *_COUNTERS,
        *(f"{h}_{suffix}" for h in _HISTOGRAMS for suffix in ("bucket", "sum", "count")),
    )
)
"""Series names the gearwatch server exports."""

PROMETHEUS_SERIES: frozenset[str] = frozenset({"up", "ALERTS", "ALERTS_FOR_STATE"})
"""Series Prometheus itself creates that the rules and dashboards may use."""

# PromQL words that look like identifiers but name no series.
_KEYWORDS = frozenset(
    {
        "and",
        "or",
        "unless",
        "bool",
        "offset",
        "by",
        "without",
        "on",
        "ignoring",
        "group_left",
        "group_right",
        "inf",
        "nan",
    }
)
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
_MATCHERS = re.compile(r"\{[^{}]*\}")
_RANGE = re.compile(r"\[[^\[\]]*\]")
_GROUPING = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^()]*\)")
_IDENTIFIER = re.compile(r"(?<![\w.:$])[A-Za-z_:][\w:]*")


def metric_names(expr: str) -> set[str]:
    """Series names an expression selects (functions, keywords and labels left out).

    >>> sorted(metric_names('sum by (asset) (rate(gearwatch_revolutions_total[5m])) or vector(0)'))
    ['gearwatch_revolutions_total']
    """
    text = _STRING.sub('""', expr)
    text = _MATCHERS.sub("{}", text)
    text = _RANGE.sub("[]", text)
    text = _GROUPING.sub(" ", text)
    names = set()
    for match in _IDENTIFIER.finditer(text):
        rest = text[match.end() :].lstrip()
        if rest.startswith("("):  # a function or an aggregation
            continue
        if match.group(0) in _KEYWORDS:
            continue
        names.add(match.group(0))
    return names


def load_rules(path: Path = RULES_FILE) -> dict[str, Any]:
    """The rules file as data."""
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    assert isinstance(data, dict), f"{path}: expected a mapping"
    return data


def recorded_names(path: Path = RULES_FILE) -> frozenset[str]:
    """Names of the recording rules defined in the rules file."""
    rules = load_rules(path)
    return frozenset(
        rule["record"] for group in rules["groups"] for rule in group["rules"] if "record" in rule
    )


def known_series(path: Path = RULES_FILE) -> frozenset[str]:
    """Every series name a shipped rule or dashboard may select."""
    return EXPORTED_METRICS | PROMETHEUS_SERIES | recorded_names(path)


def load_dashboards(directory: Path = DASHBOARDS_DIR) -> dict[str, dict[str, Any]]:
    """The dashboards JSON by file name (``gearwatch-fleet.json`` → its data)."""
    return {
        path.name: json.loads(path.read_text(encoding="utf-8"))
        for path in sorted(directory.glob("*.json"))
    }


def iter_panels(dashboard: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """Every panel of a dashboard, including those inside collapsed rows."""
    for panel in dashboard.get("panels", []):
        yield panel
        yield from panel.get("panels", [])


# Grafana's built-in variables, as a query against a real Prometheus sees them
# for a one-hour view at a 15 s scrape interval.
_BUILTINS = {"__rate_interval": "1m", "__interval": "15s", "__range": "1h"}

SCOPE_VARIABLES = ("site", "plant", "instance")
"""The selector variables of both dashboards; "All" is the regex ``.*`` (an absent label too)."""


def _literal(value: str) -> Callable[[re.Match[str]], str]:
    return lambda _match: value


def substitute(expr: str, variables: dict[str, str]) -> str:
    """Replace ``$name``, ``${name}`` and ``[[name]]`` by their values, longest name first."""
    for name in sorted(variables, key=len, reverse=True):
        value = variables[name]
        expr = expr.replace(f"${{{name}}}", value).replace(f"[[{name}]]", value)
        # The value as a literal (a function replacement, so backslashes stay as they are).
        expr = re.sub(rf"\${re.escape(name)}(?!\w)", _literal(value), expr)
    return expr


@dataclass(frozen=True)
class PanelQuery:
    """One target of one panel, ready to run against Prometheus."""

    dashboard: str
    """The dashboard's uid."""
    panel: str
    """The panel's title."""
    ref_id: str
    expr: str
    """The PromQL expression with ``$asset`` and Grafana's built-ins substituted."""
    raw_expr: str
    """The expression as written in the dashboard."""


def panel_queries(
    asset: str = "gearbox-01",
    directory: Path = DASHBOARDS_DIR,
    scope: dict[str, str] | None = None,
) -> Iterator[PanelQuery]:
    """Every panel target of every dashboard, with ``$asset`` set to ``asset``.

    The scope variables (`SCOPE_VARIABLES`) are "All" (``.*``) unless ``scope``
    gives some of them a value (a regex, as Grafana substitutes a choice).
    """
    variables = {
        **_BUILTINS,
        **dict.fromkeys(SCOPE_VARIABLES, ".*"),
        **(scope or {}),
        "asset": asset,
    }
    for dashboard in load_dashboards(directory).values():
        for panel in iter_panels(dashboard):
            for target in panel.get("targets", []):
                if "expr" not in target:
                    continue
                yield PanelQuery(
                    dashboard=dashboard["uid"],
                    panel=panel.get("title", ""),
                    ref_id=target.get("refId", ""),
                    expr=substitute(target["expr"], variables),
                    raw_expr=target["expr"],
                )


def require_tool(name: str, package: str) -> str:
    """Path of the executable ``name``; skip the test without it, or fail if ``CI`` is set.

    Parameters
    ----------
    name : str
        The executable, looked up on ``PATH``.
    package : str
        The Debian package that installs it, for the message.
    """
    path = shutil.which(name)
    if path is not None:
        return path
    message = (
        f"{name} not found on PATH: install the Debian package {package!r}"
        f" (apt-get install {package})"
    )
    if os.environ.get("CI"):
        pytest.fail(f"{message}; CI is set, so this fails instead of skipping")
    pytest.skip(message)

"""The dashboards show an asset the same whichever replica serves it (issue #14, item 5).

Behind HAProxy an asset is served by one server replica at a time and moves to
another when its replica dies (docs/scale-out.md). Every panel about an asset
must then draw the same lines as on a single server: one series per asset,
never one per replica, not broken or doubled by the move. The test evaluates
every panel query with promtool on two fleets in one data set: ``single``,
where one server serves both assets throughout, and ``failover``, where
gearbox-01 moves from replica A, killed at 10m, to replica B (its counters
carried on from the shared store, A's series ended by a staleness marker) and
gearbox-02 is on B all along. Each query's results for the two fleets, with
the ``site`` label that tells them apart removed, must have the same label
sets and values within 2 % (a rate over a window that straddles the move is
extrapolated from two series instead of one), before, during and after the
move. A query that keeps ``instance`` fails: its labels differ once the asset
is on B, and it has two series while both replicas' samples are in its window.

The server panels (latency, version, refused streams, the alerts count) are
about the servers themselves and are left out, by title.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

from tests.configs.dashboards import (
    PanelQuery,
    iter_panels,
    load_dashboards,
    load_rules,
    panel_queries,
    require_tool,
)

SERVER_PANELS = {
    "gearwatch-fleet": {
        "Processing latency p99",
        "Server version",
        "Refused streams",
        "Firing gearwatch alerts",
    },
}
"""Panels about the servers, per replica by design (dashboard uid → titles)."""

FLEETS = ("single", "failover")
A, B = "10.0.0.1:9109", "10.0.0.2:9109"
MOVE_STEP = 40
"""gearbox-01 is on A for steps 0..40 (15 s each, so until 10m), on B from step 41."""
STEPS = 120
EVAL_TIMES = ("9m", "10m15s", "10m30s", "11m", "13m", "16m", "25m")
"""Before the move, while both replicas' samples are in the windows, and after."""
TOLERANCE = 0.02

# (metric, extra labels, value at step k for gearbox-01, for gearbox-02)
_COUNTER_RATE = {
    ("gearwatch_revolutions_total", ()): (250, 250),
    ("gearwatch_revolutions_flagged_total", (("detector", "optimal_filter"),)): (150, 0),
    ("gearwatch_revolutions_flagged_total", (("detector", "kurtosis"),)): (10, 5),
    ("gearwatch_frames_rejected_total", (("reason", "wrong_length"),)): (3, 0),
    ("gearwatch_detector_errors_total", (("detector", "cepstrum"),)): (1, 0),
    ("gearwatch_sensor_faults_total", (("kind", "clipping"),)): (2, 0),
    ("gearwatch_frames_dropped_total", (("reason", "buffer_full"),)): (4, 1),
}
_GAUGES = {
    ("gearwatch_cdd", (("detector", "optimal_filter"),)): (1, 0),
    ("gearwatch_cdd", (("detector", "gear_health"),)): (1, 0),
    ("gearwatch_cdd", (("detector", "kurtosis"),)): (0, 0),
    ("gearwatch_score", (("detector", "gear_health"),)): (7.5, 0.9),
    ("gearwatch_score", (("detector", "kurtosis"),)): (3.1, 2.9),
    ("gearwatch_score", (("detector", "cepstrum"),)): (0.4, 0.2),
    ("gearwatch_threshold", (("detector", "optimal_filter"),)): (1.9, 2.0),
    ("gearwatch_threshold", (("detector", "gear_health"),)): (2.4, 2.5),
    ("gearwatch_threshold", (("detector", "kurtosis"),)): (4.0, 4.0),
    ("gearwatch_threshold", (("detector", "cepstrum"),)): (0.5, 0.5),
    ("gearwatch_residual_variance", (("detector", "optimal_filter"),)): (3.25, 1.1),
    ("gearwatch_severity_ratio", (("detector", "optimal_filter"),)): (1, 0.3),
    ("gearwatch_learning_progress_ratio", (("detector", "optimal_filter"),)): (1, 1),
}


def _selector(metric: str, labels: dict[str, str]) -> str:
    return metric + "{" + ",".join(f'{k}="{v}"' for k, v in labels.items()) + "}"


def _values(step_value: Callable[[int], float], first: int, last: int, *, stale: bool) -> str:
    """Steps ``first..last`` of ``step_value(k)`` in promtool's notation, blanks before."""
    parts = ["_"] * first + [f"{step_value(k):g}" for k in range(first, last + 1)]
    if stale:
        parts.append("stale")
    return " ".join(parts)


def _asset_series(
    fleet: str, asset: str, index: int, spans: list[tuple[str, int, int, bool]]
) -> Iterator[dict[str, str]]:
    """Every series of ``asset`` in ``fleet``, served by each (instance, first, last, stale)."""
    for (metric, extra), per_asset in _COUNTER_RATE.items():
        rate = per_asset[index]
        for instance, first, last, stale in spans:
            labels = {"job": "gearwatch", "instance": instance, "site": fleet, "asset": asset}
            labels.update(extra)
            yield {
                "series": _selector(metric, labels),
                "values": _values(lambda k, r=rate: 1000.0 + r * k, first, last, stale=stale),
            }
    for (metric, extra), per_asset in _GAUGES.items():
        value = per_asset[index]
        for instance, first, last, stale in spans:
            labels = {"job": "gearwatch", "instance": instance, "site": fleet, "asset": asset}
            labels.update(extra)
            yield {
                "series": _selector(metric, labels),
                "values": _values(lambda _k, v=value: float(v), first, last, stale=stale),
            }
    for instance, first, last, stale in spans:
        labels = {"job": "gearwatch", "instance": instance, "site": fleet, "asset": asset}
        yield {
            "series": _selector("gearwatch_last_revolution_timestamp_seconds", labels),
            "values": _values(lambda k: 15.0 * k, first, last, stale=stale),
        }


def input_series() -> list[dict[str, str]]:
    """The two fleets: ``single`` on A throughout; ``failover`` with gearbox-01 moving to B."""
    end = STEPS
    series = [
        *_asset_series("single", "gearbox-01", 0, [(A, 0, end, False)]),
        *_asset_series("single", "gearbox-02", 1, [(A, 0, end, False)]),
        *_asset_series(
            "failover", "gearbox-01", 0, [(A, 0, MOVE_STEP, True), (B, MOVE_STEP + 1, end, False)]
        ),
        *_asset_series("failover", "gearbox-02", 1, [(B, 0, end, False)]),
    ]
    return series


def asset_queries() -> list[PanelQuery]:
    """Every panel query about assets, once per fleet, in fleet order."""
    uids = {d["uid"] for d in load_dashboards().values()}
    assert set(SERVER_PANELS) <= uids
    for dashboard in load_dashboards().values():
        titles = {p.get("title") for p in iter_panels(dashboard)}
        missing = SERVER_PANELS.get(dashboard["uid"], set()) - titles
        assert not missing, f"{dashboard['uid']}: no panel {missing} (renamed?)"
    queries = []
    for fleet in FLEETS:
        for query in panel_queries(asset="gearbox-01", scope={"site": fleet}):
            if query.panel not in SERVER_PANELS.get(query.dashboard, set()):
                queries.append(query)
    return queries


def _name(index: int, fleet: str) -> str:
    return f"dashboard_query_{index}_{fleet}"


def comparison_files(directory: Path) -> tuple[Path, list[PanelQuery]]:
    """A rules file (the shipped rules plus each query, recorded per fleet) and its unit test."""
    queries = asset_queries()
    per_fleet = len(queries) // len(FLEETS)
    rules = load_rules()
    group = rules["groups"][0]
    for position, query in enumerate(queries):
        index, fleet = position % per_fleet, FLEETS[position // per_fleet]
        group["rules"].append(
            {
                "record": _name(index, fleet),
                # The fleets differ in their `site` label only: drop it to compare.
                "expr": f'label_replace({query.expr}, "site", "", "site", ".*")',
            }
        )
    rules_file = directory / "dashboards.rules.yml"
    rules_file.write_text(yaml.safe_dump(rules, sort_keys=False), encoding="utf-8")
    checks = []
    for index in range(per_fleet):
        single, failover = _name(index, "single"), _name(index, "failover")
        for at in EVAL_TIMES:
            checks += [
                {"expr": f"{failover} unless {single}", "eval_time": at, "exp_samples": []},
                {"expr": f"{single} unless {failover}", "eval_time": at, "exp_samples": []},
                {
                    "expr": (
                        f"abs({failover} - {single}) > {TOLERANCE} * abs({single}) + 1e-9"
                        f" or abs({failover} - {single}) != abs({failover} - {single})"
                    ),
                    "eval_time": at,
                    "exp_samples": [],
                },
            ]
        # Not vacuous: the query has series for the single server after the move.
        checks.append(
            {
                "expr": f"count({single}) > bool 0",
                "eval_time": EVAL_TIMES[-2],
                "exp_samples": [{"labels": "{}", "value": 1}],
            }
        )
    test = {
        "rule_files": [rules_file.name],
        "evaluation_interval": "15s",
        "tests": [
            {
                "name": "every asset panel: one replica or a failover, the same lines",
                "interval": "15s",
                "input_series": input_series(),
                "promql_expr_test": checks,
            }
        ],
    }
    test_file = directory / "dashboards.test.yml"
    test_file.write_text(yaml.safe_dump(test, sort_keys=False), encoding="utf-8")
    return test_file, queries[:per_fleet]


def test_asset_panels_show_the_same_lines_through_a_failover(tmp_path: Path) -> None:
    promtool = require_tool("promtool", "prometheus")
    test_file, queries = comparison_files(tmp_path)
    assert len(queries) >= 25, len(queries)  # both dashboards' asset panels
    result = subprocess.run(
        [promtool, "test", "rules", test_file.name],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if result.returncode != 0:
        failed = sorted({int(n) for n in _failed_indices(result.stdout + result.stderr)})
        panels = "\n".join(
            f"  {queries[i].dashboard} / {queries[i].panel}: {queries[i].raw_expr}" for i in failed
        )
        pytest.fail(
            f"panels that differ between one server and a failover:\n{panels}\n\n"
            + (result.stdout + result.stderr)[-6000:]
        )


def _failed_indices(output: str) -> Iterator[str]:
    yield from re.findall(r'expr: "[^"]*dashboard_query_(\d+)_', output)

"""docs/deployment.md against what ships: its rule tables, its defaults, its walk-through.

Issue #15, items 3 and 10: the tables list every shipped rule with the
severity and debounce it has; each default the page states is the product's
(read from the product, not restated here); the commissioning walk-through's
commands run, and with them an alert waits well under a minute.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from gearwatch.cli.rule_durations import duration_seconds
from gearwatch.server.config import load_server_config
from gearwatch.server.pipeline_config import PipelineConfig
from tests.configs.dashboards import (
    ALERTMANAGER_EXAMPLE,
    PROMETHEUS_EXAMPLE,
    REPO,
    load_rules,
)
from tests.server.running import gearwatch

DOC = REPO / "docs" / "deployment.md"
_NUMBERS = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8}


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


def _rules() -> list[dict[str, Any]]:
    return [r for g in load_rules()["groups"] for r in g["rules"]]


def _table(doc: str, first_header: str) -> list[list[str]]:
    """The rows of the markdown table whose header starts with ``first_header``."""
    lines = doc.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} |"))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_the_recording_rules_table_lists_every_recording_rule(doc: str) -> None:
    shipped = [r["record"] for r in _rules() if "record" in r]
    listed = [row[0].strip("`") for row in _table(doc, "Recorded series")]
    assert listed == shipped
    count = re.search(r"The rules file holds (\w+) recording rules", doc)
    assert count and _NUMBERS[count.group(1)] == len(shipped)


def _minutes(duration: str) -> str:
    minutes = duration_seconds(duration) / 60
    return f"{minutes:g} minute" + ("" if minutes == 1 else "s")


def test_the_alerts_table_lists_every_alert_with_its_severity_and_debounce(doc: str) -> None:
    shipped = {r["alert"]: r for r in _rules() if "alert" in r}
    rows = _table(doc, "Alert")
    assert [row[0] for row in rows] == list(shipped)
    count = re.search(r"and (\w+) alerts:", doc)
    assert count and _NUMBERS[count.group(1)] == len(shipped)
    for name, severity, fires_when in rows:
        rule = shipped[name]
        assert severity == rule["labels"]["severity"], name
        assert f"for {_minutes(rule['for'])}" in fires_when, (name, rule["for"], fires_when)
        for window in re.findall(r"\[(\d+[smh])\]", rule["expr"]):
            said = (_minutes(window), _minutes(window).replace(" ", "-").rstrip("s"))
            assert any(w in fires_when for w in said), (name, window, fires_when)
    assert len(shipped) + len([r for r in _rules() if "record" in r]) == 15


def test_every_alert_has_a_runbook_section(doc: str) -> None:
    headings = set(re.findall(r"^### (\w+)$", doc, flags=re.M))
    assert {r["alert"] for r in _rules() if "alert" in r} <= headings


# --- the defaults the page states -------------------------------------------------


def test_server_defaults(doc: str) -> None:
    config = load_server_config(None, {})
    assert config.grpc.listen == "127.0.0.1:50051" and "gRPC :50051" in doc
    assert config.metrics.listen == "127.0.0.1:9109" and "/metrics :9109" in doc
    assert config.grpc.max_message_bytes == 16 * 2**20
    assert "`grpc.max_message_bytes` (16 MiB by default" in doc


def test_learning_defaults(doc: str) -> None:
    assert PipelineConfig(detectors=()).learn_revolutions == 50
    assert "The default is 50\nrevolutions (`learn_revolutions`" in doc
    stuck = next(r for r in _rules() if r.get("alert") == "GearwatchAssetStuckLearning")
    (window,) = re.findall(r"changes\([^\[]*\[(\w+)\]", stuck["expr"])
    total = (duration_seconds(window) + duration_seconds(stuck["for"])) / 60
    assert f"*Learning has not progressed for {total:g} minutes." in doc


def test_command_defaults(doc: str) -> None:
    relearn = " ".join(gearwatch("relearn", "--help").stdout.split())
    assert "default 127.0.0.1:50051" in relearn
    assert "the running server at 127.0.0.1:50051" in doc
    demo = " ".join(gearwatch("demo", "--help").stdout.split())
    assert "default 127.0.0.1:50051" in demo and "default 127.0.0.1:9109" in demo
    assert "gRPC on 127.0.0.1:50051 and metrics on\n127.0.0.1:9109 by default" in doc


def test_example_config_defaults(doc: str) -> None:
    prometheus = yaml.safe_load(PROMETHEUS_EXAMPLE.read_text(encoding="utf-8"))
    assert prometheus["global"]["scrape_interval"] == "15s"
    assert "the 15 s intervals back" in doc
    (job,) = prometheus["scrape_configs"]
    assert job["job_name"] == "gearwatch" and "Keep `job_name: gearwatch`" in doc
    alertmanager = yaml.safe_load(ALERTMANAGER_EXAMPLE.read_text(encoding="utf-8"))
    (page,) = [r for r in alertmanager["route"]["routes"] if 'severity="page"' in r["matchers"]]
    assert (page["group_wait"], page["repeat_interval"]) == ("10s", "4h")
    assert "group_wait: 10s\n      repeat_interval: 4h" in doc
    assert "10 s group wait" in doc


# --- the commissioning walk-through ----------------------------------------------------


def _walkthrough(doc: str) -> str:
    section = doc.split("## Quick demo: the fault alert end to end", 1)[1]
    return section.split("```sh\n", 1)[1].split("```", 1)[0]


def test_the_walkthrough_commissions_with_compressed_rules_and_one_second_intervals(
    doc: str, tmp_path: Path
) -> None:
    script = _walkthrough(doc)
    assert "gearwatch rules --time-scale 0.01 --out gearwatch.rules.yml" in script
    # the documented sed, run on the shipped example, up to the pipe into /etc
    sed = re.search(r"^sed .*?configs/prometheus/prometheus\.example\.yml", script, re.M | re.S)
    assert sed, script
    result = subprocess.run(
        ["bash", "-c", sed.group(0)], cwd=REPO, capture_output=True, text=True, check=True
    )
    commissioning = yaml.safe_load(result.stdout)
    shipped = yaml.safe_load(PROMETHEUS_EXAMPLE.read_text(encoding="utf-8"))
    assert commissioning["global"]["scrape_interval"] == "1s"
    assert commissioning["global"]["evaluation_interval"] == "1s"
    for key in ("scrape_interval", "evaluation_interval"):
        commissioning["global"][key] = shipped["global"][key]
    assert commissioning == shipped  # nothing else changed
    out = tmp_path / "gearwatch.rules.yml"
    rules = gearwatch("rules", "--time-scale", "0.01", "--out", str(out))
    assert rules.returncode == 0, rules.stderr
    shortest = re.search(r"the shortest window is now (\w+)", rules.stderr)
    assert shortest and duration_seconds(shortest.group(1)) >= 1.0  # 1 s scrapes fill it
    fault = next(
        r for g in yaml.safe_load(out.read_text())["groups"] for r in g["rules"]
        if r.get("alert") == "GearToothFault"
    )  # fmt: skip
    flagged = next(r for r in _rules() if r.get("record", "").endswith("ratio_rate10m"))
    (window,) = set(re.findall(r"\[(\w+)\]", flagged["expr"]))
    wait = duration_seconds(window) * 0.01 + duration_seconds(fault["for"])
    assert wait < 60 and "and *firing* 3 seconds later" in doc

"""The Prometheus rules: promtool checks and unit tests, and proof the unit tests guard them.

promtool comes from the Debian package ``prometheus``; without it these tests
skip, except in CI (``CI`` set) where they fail.
"""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.configs.dashboards import (
    ALERTMANAGER_EXAMPLE,
    PROMETHEUS_DIR,
    PROMETHEUS_EXAMPLE,
    PROMTOOL_TESTS_DIR,
    REPO,
    RULES_FILE,
    known_series,
    load_rules,
    metric_names,
    recorded_names,
    require_tool,
)

SEVERITIES = {"page", "warning"}
SERVER_WIDE = {"GearwatchServerDown", "GearwatchStreamsRefused"}
"""Alerts about a whole server (a refused stream has no asset label: its ids are untrusted)."""
DEPLOYMENT_DOC = REPO / "docs" / "deployment.md"


@pytest.fixture(scope="module")
def promtool() -> str:
    return require_tool("promtool", "prometheus")


def run(*argv: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(a) for a in argv], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )


def promtool_tests(directory: Path = PROMTOOL_TESTS_DIR) -> list[Path]:
    files = sorted(directory.glob("*.yml"))
    assert files, f"no promtool unit tests in {directory}"
    return files


def alerts(rules: dict[str, Any]) -> list[dict[str, Any]]:
    return [rule for group in rules["groups"] for rule in group["rules"] if "alert" in rule]


def alert(rules: dict[str, Any], name: str) -> dict[str, Any]:
    (found,) = (rule for rule in alerts(rules) if rule["alert"] == name)
    return found


# --- promtool ---------------------------------------------------------------


def test_promtool_check_rules(promtool: str) -> None:
    result = run(promtool, "check", "rules", RULES_FILE)
    assert result.returncode == 0, result.stdout + result.stderr


def test_promtool_check_config(promtool: str) -> None:
    # Also checks the rule files the example config loads, by their relative path.
    result = run(promtool, "check", "config", PROMETHEUS_EXAMPLE)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "1 rule files found" in result.stdout, result.stdout


def test_promtool_test_rules(promtool: str) -> None:
    result = run(promtool, "test", "rules", *promtool_tests())
    assert result.returncode == 0, result.stdout + result.stderr


def test_alertmanager_example_config() -> None:
    amtool = require_tool("amtool", "prometheus-alertmanager")
    result = run(amtool, "check-config", ALERTMANAGER_EXAMPLE)
    assert result.returncode == 0, result.stdout + result.stderr


# --- the unit tests guard the debounce and the asset label --------------------


PAGING = '{detector=~"optimal_filter|gear_health"}'
"""The matcher of the detectors that page (the detector instance names)."""


def _without_for(rule: dict[str, Any]) -> None:
    del rule["for"]


def _aggregate_asset_away(rule: dict[str, Any]) -> None:
    rule["expr"] = f"sum without (asset) ({rule['expr']})"


def _blank_asset_label(rule: dict[str, Any]) -> None:
    rule["expr"] = f'label_replace({rule["expr"]}, "asset", "", "asset", ".*")'


def _gauge_only(rule: dict[str, Any]) -> None:
    # Drop the counter condition: a stale C_dd = 1 of a stopped agent would page.
    rule["expr"] = f"max_over_time(gearwatch_cdd{PAGING}[2m]) == 1"


def _instant_gauge(rule: dict[str, Any]) -> None:
    # The instant gauge instead of its 2-minute window: one healthy-looking
    # revolution at a scrape restarts `for:`, and a real fault may never page.
    rule["expr"] = rule["expr"].replace(
        f"max_over_time(gearwatch_cdd{PAGING}[2m])",
        f"gearwatch_cdd{PAGING}",
    )


def _counters_only(rule: dict[str, Any]) -> None:
    # Drop the gauge condition: a repaired asset would go on paging for minutes.
    rule["expr"] = f"asset_detector:gearwatch_revolutions_flagged:ratio_rate10m{PAGING} >= 0.5"


def _silent_without_age_guard(rule: dict[str, Any]) -> None:
    # Drop the `offset` clause: a new asset would alert before its agent starts.
    rule["expr"] = "increase(gearwatch_revolutions_total[5m]) == 0"


def _any_detector(rule: dict[str, Any]) -> None:
    # Page on the baselines too.
    rule["expr"] = rule["expr"].replace(PAGING, "")


def _optimal_filter_only(rule: dict[str, Any]) -> None:
    # Page on the paper's detector alone: a gear_health fault would page nobody.
    rule["expr"] = rule["expr"].replace(PAGING, '{detector="optimal_filter"}')


def _gear_health_only(rule: dict[str, Any]) -> None:
    # Page on gear_health alone: the paper's detector, the default, would page nobody.
    rule["expr"] = rule["expr"].replace(PAGING, '{detector="gear_health"}')


def _gauge_of_every_exporter(rule: dict[str, Any]) -> None:
    # Drop the guard on the replicas that receive the asset: a replica that lost
    # it keeps its C_dd = 1 frozen and holds the page of an asset since repaired.
    guard = "and ignoring (detector)\n  (increase(gearwatch_revolutions_total[2m]) > 0)\n"
    assert guard in rule["expr"], rule["expr"]
    rule["expr"] = rule["expr"].replace(guard, "")


def _silent_per_instance(rule: dict[str, Any]) -> None:
    # The rule before replicas: each replica's own counter, so a replica that
    # still exports an asset another one serves reports it silent.
    rule["expr"] = (
        "sum without (channel) (increase(gearwatch_revolutions_total[5m])) == 0\n"
        "and\n"
        "sum without (channel) (gearwatch_revolutions_total offset 5m)"
    )


FAULT_CASE = "a sustained fault pages after the debounce, with the asset label"
FAILOVER_CASE = "a faulty asset moving from a killed replica to another keeps its page firing"
FROZEN_CASE = "a replica still exporting an asset it lost holds neither the page"
SILENT_EVERYWHERE_CASE = "an asset silent on every replica fires one silent alert"
BOTH_CASE = "gear_health pages alone and is named; both detectors give two alerts"
SILENT_CASE = "a silent agent fires after the configured time"

# mutation -> (alert, how it is weakened, the unit test case that must catch it)
MUTATIONS: dict[str, tuple[str, Callable[[dict[str, Any]], None], str]] = {
    "GearToothFault without for": ("GearToothFault", _without_for, FAULT_CASE),
    "GearToothFault sum without (asset)": ("GearToothFault", _aggregate_asset_away, FAULT_CASE),
    "GearToothFault asset label blanked": ("GearToothFault", _blank_asset_label, FAULT_CASE),
    "GearToothFault gauge only": (
        "GearToothFault",
        _gauge_only,
        "a flagged last revolution before the agent stopped does not page",
    ),
    "GearToothFault counters only": (
        "GearToothFault",
        _counters_only,
        "a recovered asset resolves",
    ),
    "GearToothFault on the instant gauge": (
        "GearToothFault",
        _instant_gauge,
        "a fault flagging most but not all revolutions pages although the gauge flickers",
    ),
    "GearToothFault on every detector": ("GearToothFault", _any_detector, "baselines stay quiet"),
    "GearToothFault on optimal_filter only": ("GearToothFault", _optimal_filter_only, BOTH_CASE),
    "GearToothFault on gear_health only": ("GearToothFault", _gear_health_only, FAULT_CASE),
    "GearwatchAgentSilent without for": ("GearwatchAgentSilent", _without_for, SILENT_CASE),
    "GearwatchAgentSilent sum without (asset)": (
        "GearwatchAgentSilent",
        _aggregate_asset_away,
        SILENT_CASE,
    ),
    "GearwatchAgentSilent without the offset guard": (
        "GearwatchAgentSilent",
        _silent_without_age_guard,
        "an asset that has sent nothing since the server started fires too",
    ),
    "GearwatchFramesRejected without for": (
        "GearwatchFramesRejected",
        _without_for,
        "frames rejected continuously fire",
    ),
    "GearwatchAssetStuckLearning without for": (
        "GearwatchAssetStuckLearning",
        _without_for,
        "an asset whose learning does not progress fires",
    ),
    "GearwatchDetectorErrors without for": (
        "GearwatchDetectorErrors",
        _without_for,
        "a detector raising continuously fires",
    ),
    "GearwatchServerDown without for": (
        "GearwatchServerDown",
        _without_for,
        "a server that cannot be scraped for 2 minutes fires",
    ),
    "GearwatchSensorFault without for": (
        "GearwatchSensorFault",
        _without_for,
        "a sensor fault that persists fires",
    ),
    "GearwatchStreamsRefused without for": (
        "GearwatchStreamsRefused",
        _without_for,
        "an agent refused continuously fires",
    ),
    "GearToothFault on the gauge of every exporter": (
        "GearToothFault",
        _gauge_of_every_exporter,
        FROZEN_CASE,
    ),
    "GearwatchAgentSilent per instance": (
        "GearwatchAgentSilent",
        _silent_per_instance,
        SILENT_EVERYWHERE_CASE,
    ),
}

# mutation of the whole file -> (how the text is changed, the alert, the case that catches it)
FILE_MUTATIONS: dict[str, tuple[Callable[[str], str], str, str]] = {
    # Every aggregation keeps `instance` again: the rules as they were before
    # replicas, under which a failover resolves the page and re-fires it later.
    "per instance everywhere": (
        lambda text: text.replace("without (instance, pod, replica", "without (pod, replica"),
        "GearToothFault",
        FAILOVER_CASE,
    ),
}


def _files_with_case(directory: Path, case: str) -> list[Path]:
    """The unit-test files that hold ``case`` (all of them if none names it).

    promtool runs every case of the files it is given; the one expected to
    catch a mutation is enough, and each file more costs every mutation a
    few seconds of CI.
    """
    files = promtool_tests(directory)
    holding = [f for f in files if case in f.read_text(encoding="utf-8")]
    return holding or files


def _assert_caught(promtool: str, tmp_path: Path, text: str, name: str, case: str) -> None:
    """``text`` as the rules file must load, and fail the unit test ``case`` on alert ``name``."""
    shutil.copytree(PROMETHEUS_DIR, tmp_path, dirs_exist_ok=True)
    mutated_file = tmp_path / RULES_FILE.name
    mutated_file.write_text(text, encoding="utf-8")
    checked = run(promtool, "check", "rules", mutated_file)
    assert checked.returncode == 0, f"the mutation broke the file itself:\n{checked.stdout}"
    tested = run(promtool, "test", "rules", *_files_with_case(tmp_path / "tests", case))
    output = tested.stdout + tested.stderr
    assert tested.returncode != 0, f"promtool unit tests still pass:\n{output}"
    assert f"alertname: {name}" in output, output
    failed_cases = re.findall(r"^\s*name: (.*),$", output, flags=re.MULTILINE)
    assert any(case in failed for failed in failed_cases), (case, failed_cases)


@pytest.mark.parametrize("mutation", sorted(MUTATIONS))
def test_unit_tests_fail_on_a_weakened_rule(promtool: str, tmp_path: Path, mutation: str) -> None:
    """A copy of the rules with one alert weakened must still load but fail its unit tests."""
    name, mutate, case = MUTATIONS[mutation]
    rules = load_rules(RULES_FILE)
    weakened = copy.deepcopy(rules)
    mutate(alert(weakened, name))
    assert weakened != rules
    text = yaml.safe_dump(weakened, allow_unicode=True, sort_keys=False)
    _assert_caught(promtool, tmp_path, text, name, case)


@pytest.mark.parametrize("mutation", sorted(FILE_MUTATIONS))
def test_unit_tests_fail_on_rules_that_follow_the_replica(
    promtool: str, tmp_path: Path, mutation: str
) -> None:
    """Rules that keep `instance` again (issue #14 item 5) must fail the failover tests."""
    change, name, case = FILE_MUTATIONS[mutation]
    shipped = RULES_FILE.read_text(encoding="utf-8")
    text = change(shipped)
    assert text != shipped
    _assert_caught(promtool, tmp_path, text, name, case)


# --- the rules file itself ---------------------------------------------------


def test_alerts_are_camel_case_with_severity_and_annotations() -> None:
    names = [rule["alert"] for rule in alerts(load_rules())]
    assert len(names) == len(set(names)), names
    for rule in alerts(load_rules()):
        name = rule["alert"]
        assert re.fullmatch(r"(?:[A-Z][a-z0-9]+)+", name), f"{name}: not CamelCase"
        assert rule.get("labels", {}).get("severity") in SEVERITIES, name
        annotations = rule.get("annotations", {})
        for key in ("summary", "description", "runbook"):
            assert annotations.get(key), f"{name}: no {key} annotation"
        assert "$labels.asset" in annotations["summary"] or name in SERVER_WIDE, name


REPLICA_LABELS = ("instance", "pod", "replica")
"""The labels that name a server replica (docs/scale-out.md)."""


def _groupings(expr: str) -> list[tuple[str, set[str]]]:
    """Every ``without``/``by``/``on``/``ignoring`` clause of an expression, with its labels."""
    return [
        (word, {label.strip() for label in labels.split(",") if label.strip()})
        for word, labels in re.findall(r"\b(without|by|on|ignoring)\s*\(([^()]*)\)", expr)
    ]


def _assert_replica_free(what: str, expr: str) -> None:
    """Each aggregation drops every replica label, and no grouping or matching keeps one."""
    for word, labels in _groupings(expr):
        if word == "without":
            assert set(REPLICA_LABELS) <= labels, f"{what}: without ({', '.join(labels)})"
        elif word != "ignoring":
            assert not set(REPLICA_LABELS) & labels, f"{what}: {word} ({', '.join(labels)})"


def test_asset_alerts_do_not_name_the_replica() -> None:
    """An asset's alert keeps its identity when another replica takes the asset over.

    Its expression aggregates the replica labels away (the promtool tests'
    expected labels, which are exact, hold no ``instance``), and no annotation
    names or queries one replica. The alerts about one server keep theirs.
    """
    for rule in alerts(load_rules()):
        name = rule["alert"]
        texts = " ".join(rule["annotations"].values())
        if name in SERVER_WIDE:
            assert "$labels.instance" in texts, name
            continue
        assert "instance" not in texts, f"{name}: an annotation names the replica"
        _assert_replica_free(name, rule["expr"])
        raw = metric_names(rule["expr"]) - recorded_names()
        assert not raw or "without (" in rule["expr"], f"{name}: {raw} per replica"
    for path in promtool_tests():
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        for case in data["tests"]:
            for check in case.get("alert_rule_test", []):
                if check["alertname"] in SERVER_WIDE:
                    continue
                for exp in check.get("exp_alerts") or []:
                    assert not set(REPLICA_LABELS) & set(exp["exp_labels"]), (path, case["name"])


def test_alertmanager_inhibitions_match_on_labels_the_alerts_carry() -> None:
    """An inhibition's ``equal`` labels exist on its alerts: no ``instance`` on asset alerts.

    Alertmanager treats a label absent from both alerts as equal but one absent
    from one only as different, so ``equal: [instance]`` between a server alert
    and an asset alert (which has none since issue #14 item 5) never inhibits.
    """
    example = yaml.safe_load(ALERTMANAGER_EXAMPLE.read_text(encoding="utf-8"))
    names = {rule["alert"] for rule in alerts(load_rules())}
    assert example["inhibit_rules"]
    for inhibit in example["inhibit_rules"]:
        sides = [
            set(re.findall(r"\w+", m.split("=", 1)[1])) & names
            for key in ("source_matchers", "target_matchers")
            for m in inhibit[key]
            if m.startswith("alertname")
        ]
        assert all(sides), inhibit
        alerts_named = set().union(*sides)
        if alerts_named - SERVER_WIDE:
            assert not set(REPLICA_LABELS) & set(inhibit["equal"]), inhibit


def test_recording_rules_aggregate_the_replica_labels_away() -> None:
    for group in load_rules()["groups"]:
        for rule in group["rules"]:
            if "record" in rule:
                assert "without (" in rule["expr"], rule["record"]
                _assert_replica_free(rule["record"], rule["expr"])


def test_only_the_gear_fault_pages() -> None:
    paging = {
        rule["alert"] for rule in alerts(load_rules()) if rule["labels"]["severity"] == "page"
    }
    assert paging == {"GearToothFault"}


def test_the_expected_alerts_exist_and_are_debounced() -> None:
    rules = load_rules()
    expected = {
        "GearToothFault",
        "GearwatchAgentSilent",
        "GearwatchFramesRejected",
        "GearwatchAssetStuckLearning",
        "GearwatchDetectorErrors",
        "GearwatchServerDown",
        "GearwatchSensorFault",
        "GearwatchStreamsRefused",
    }
    assert expected <= {rule["alert"] for rule in alerts(rules)}
    for rule in alerts(rules):
        assert rule.get("for"), f"{rule['alert']}: no for:"
    fault = alert(rules, "GearToothFault")
    assert fault["expr"].count(PAGING) == 2, fault["expr"]
    assert "gearwatch_cdd" in fault["expr"]
    assert "gearwatch_revolutions_flagged" in fault["expr"]


def _github_anchors(markdown: str) -> set[str]:
    anchors = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*#*\s*$", markdown, flags=re.MULTILINE):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        anchors.add(slug)
    return anchors


def test_runbook_annotations_point_at_sections_of_the_deployment_doc() -> None:
    anchors = _github_anchors(DEPLOYMENT_DOC.read_text(encoding="utf-8"))
    for rule in alerts(load_rules()):
        runbook = rule["annotations"]["runbook"]
        path, _, anchor = runbook.partition("#")
        assert path == "docs/deployment.md", runbook
        assert anchor in anchors, f"{rule['alert']}: no section #{anchor} in {DEPLOYMENT_DOC}"


def test_every_alert_has_promtool_unit_tests() -> None:
    tested: set[str] = set()
    for path in promtool_tests():
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
        assert data["rule_files"] == ["../gearwatch.rules.yml"], path
        for case in data["tests"]:
            for check in case.get("alert_rule_test", []):
                tested.add(check["alertname"])
                if check.get("exp_alerts"):
                    # Firing checks name the asset (except the server-wide alert).
                    for exp in check["exp_alerts"]:
                        if check["alertname"] not in SERVER_WIDE:
                            assert "asset" in exp["exp_labels"], (path, case["name"])
    missing = {rule["alert"] for rule in alerts(load_rules())} - tested
    assert not missing, f"alerts without a promtool unit test: {sorted(missing)}"


def test_rules_use_only_exported_or_recorded_series() -> None:
    known = known_series()
    for group in load_rules()["groups"]:
        for rule in group["rules"]:
            used = metric_names(rule["expr"])
            assert used, f"{rule}: selects no series"
            unknown = used - known
            assert not unknown, f"{rule.get('alert') or rule.get('record')}: unknown {unknown}"


def test_recording_rules_follow_the_naming_convention() -> None:
    for group in load_rules()["groups"]:
        for rule in group["rules"]:
            if "record" in rule:
                level, metric, operations = rule["record"].split(":")
                assert level and operations, rule["record"]
                assert metric.startswith("gearwatch_"), rule["record"]


def test_alerts_see_recording_rules_of_the_same_evaluation() -> None:
    """A recorded series an alert uses is defined before it, in its group.

    Groups are evaluated independently (in promtool in no fixed order): an alert
    in another group would read the recording of the previous evaluation, and
    the unit tests' exact values would depend on the order.
    """
    for group in load_rules()["groups"]:
        recorded: set[str] = set()
        for rule in group["rules"]:
            if "record" in rule:
                recorded.add(rule["record"])
                continue
            used = {name for name in metric_names(rule["expr"]) if ":" in name}
            assert used <= recorded, f"{rule['alert']}: {used - recorded} not recorded before it"

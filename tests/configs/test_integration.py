"""The shipped rules and dashboards against a real Prometheus and Alertmanager.

Everything runs as it does in a deployment, on 127.0.0.1: ``gearwatch-server``
fed by two ``gearwatch-agent`` processes streaming simulated gearboxes in real
time (``faulty`` develops a tooth spall on day 2, ``healthy`` never does; 50
revolutions per second, one simulated day per second). ``faulty`` runs the
default pipeline (`DEFAULT_PIPELINE`, the two paging detectors), as every
asset of a default deployment does; the server's configuration file gives
``healthy`` a pipeline that lists the paper's baselines as well
(`HEALTHY_DETECTORS`), so the asset dashboard's baselines panel, empty on the
default pipeline, is checked against real series too. Debian's
``prometheus`` scraping the server every second with the rules, and
``prometheus-alertmanager`` routing with the example's routes to a webhook
receiver inside the test.

**The rules are time-compressed.** The shipped windows and ``for:`` durations
are minutes (GearToothFault pages about 10 minutes after a fault). The test
loads the copy ``gearwatch rules --time-scale`` derives mechanically from
``configs/prometheus/gearwatch.rules.yml`` (the commissioning step of
docs/deployment.md, at 1/60 here):
every duration literal in a ``for:`` field and in a PromQL range selector or
``offset`` is divided by 60 (``5m`` → ``5s``, ``10m`` → ``10s``), and nothing
else changes (alert and recording names, label matchers, expressions,
labels, annotations: their text still says "5 minutes"), which
`test_time_compressed_rules_differ_only_in_their_durations` asserts; promtool
checks the copy before Prometheus loads it. The Prometheus and Alertmanager
configurations are likewise the shipped examples with the addresses replaced
and their intervals (scrape, evaluation, group wait and interval) set to one
second.

The servers are started once for the module, for the tests marked
``integration``; they run in file order and the last one stops the healthy
agent. The alerts received are printed
(outside pytest's capture, so the test log shows them).

Debian's ``prometheus`` and ``prometheus-alertmanager`` are required: without
them the tests skip, except in CI (``CI`` set) where they fail.
"""

from __future__ import annotations

import contextlib
import json
import re
import subprocess
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import pytest
import yaml

from gearwatch.cli.rule_durations import (
    durations,
    map_durations,
    map_rule_durations,
    scale_duration,
    scale_rules,
)
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE
from tests.configs.dashboards import (
    ALERTMANAGER_EXAMPLE,
    BASELINE_DETECTORS,
    BASELINES_PANEL,
    PROMETHEUS_EXAMPLE,
    RULES_FILE,
    PanelQuery,
    load_rules,
    panel_queries,
    require_tool,
)
from tests.configs.realservers import (
    GearwatchServer,
    ManagedProcess,
    Notification,
    ProcessGroup,
    PrometheusApi,
    WebhookReceiver,
    console_script,
    free_port,
    start_alertmanager,
    start_gearwatch_server,
    start_prometheus,
    wait_for,
)
from tests.server.running import gearwatch

FAULTY = "faulty"
HEALTHY = "healthy"
REVOLUTIONS_PER_SECOND = 50
REVOLUTIONS_PER_DAY = 50  # one simulated day per second; the default learning is 50 revolutions
SPALL_ONSET_DAY = 2.0  # after learning (day 0 to 1) on the healthy gear

TIME_FACTOR = 60
"""Shipped durations are divided by this: minutes become seconds."""

# The receivers of the Alertmanager example, by severity.
PAGE_RECEIVER = "on-call"
WARNING_RECEIVER = "maintenance"

HEALTHY_DETECTORS = (*(spec.name for spec in DEFAULT_PIPELINE.detectors), *BASELINE_DETECTORS)
"""The pipeline the server's configuration gives ``healthy``: the default one and the baselines."""

CONDITION_TIMEOUT = 60.0

_MATCHERS = re.compile(r"\{[^{}]*\}")


# --- the time-compressed rules ---------------------------------------------------


def compress(duration: str) -> str:
    """``duration`` divided by `TIME_FACTOR`, as `gearwatch rules` writes it."""
    return scale_duration(duration, 1 / TIME_FACTOR)


def time_compressed(rules: dict[str, Any]) -> dict[str, Any]:
    """The rules with every duration divided by `TIME_FACTOR`."""
    return scale_rules(rules, 1 / TIME_FACTOR)


def write_compressed_rules(path: Path) -> Path:
    """Write the time-compressed copy of the shipped rules with the product's command."""
    scale = repr(1 / TIME_FACTOR)
    result = gearwatch(
        "rules", "--time-scale", scale, "--rules", str(RULES_FILE), "--out", str(path)
    )
    assert result.returncode == 0, result.stderr
    return path


def promtool_check_rules(promtool: str, path: Path) -> None:
    """``promtool check rules PATH`` must pass."""
    result = subprocess.run(
        [promtool, "check", "rules", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, f"{path}:\n{result.stdout}{result.stderr}"


def test_time_compressed_rules_differ_only_in_their_durations(tmp_path: Path) -> None:
    """The copy `gearwatch rules` writes is the shipped file with only its durations scaled."""
    shipped = load_rules()
    compressed = load_rules(write_compressed_rules(tmp_path / RULES_FILE.name))
    assert compressed == time_compressed(shipped)

    def placeholder(duration: str) -> str:
        return "<duration>"

    # Same structure, names, labels, annotations, matchers and operators.
    assert map_rule_durations(compressed, placeholder) == map_rule_durations(shipped, placeholder)
    # Every duration scaled, none lost or added.
    assert durations(compressed) == [compress(d) for d in durations(shipped)]
    assert compressed != shipped, "no duration found to compress"

    def names(rules: dict[str, Any]) -> list[str]:
        return [r.get("alert") or r["record"] for g in rules["groups"] for r in g["rules"]]

    def matchers(rules: dict[str, Any]) -> list[list[str]]:
        return [_MATCHERS.findall(r["expr"]) for g in rules["groups"] for r in g["rules"]]

    assert names(compressed) == names(shipped)
    assert matchers(compressed) == matchers(shipped)
    gear_fault = next(r for g in compressed["groups"] for r in g["rules"] if r.get("alert"))
    assert gear_fault["alert"] == "GearToothFault"
    assert gear_fault["for"] == "5s"
    assert "[2s]" in gear_fault["expr"]


def test_promtool_accepts_the_time_compressed_rules(tmp_path: Path) -> None:
    promtool = require_tool("promtool", "prometheus")
    promtool_check_rules(promtool, write_compressed_rules(tmp_path / RULES_FILE.name))


def test_compress_scales_every_unit() -> None:
    assert [compress(d) for d in ("5m", "10m", "1h", "1h30m", "30s", "1m30s", "1ms")] == [
        "5s",
        "10s",
        "60s",
        "90s",
        "500ms",
        "1500ms",
        "1ms",
    ]
    expr = 'rate(x{le="5m"}[5m]) and y offset 10m and max_over_time(z[1h:30s])'
    assert map_durations(expr, compress) == (
        'rate(x{le="5m"}[5s]) and y offset 10s and max_over_time(z[60s:500ms])'
    )


# --- the configurations of the real servers -------------------------------------


def prometheus_config(
    rules_file: Path, metrics_target: str, alertmanager_target: str
) -> tuple[dict[str, Any], dict[str, str]]:
    """The example Prometheus configuration pointed at the test's servers, at 1 s.

    Returns the configuration and the target labels (site, plant) it gives the
    gearwatch server.
    """
    config = yaml.safe_load(PROMETHEUS_EXAMPLE.read_text(encoding="utf-8"))
    config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    config["rule_files"] = [str(rules_file)]
    (alertmanagers,) = config["alerting"]["alertmanagers"]
    alertmanagers["static_configs"] = [{"targets": [alertmanager_target]}]
    (job,) = (j for j in config["scrape_configs"] if j["job_name"] == "gearwatch")
    (static,) = job["static_configs"]
    static["targets"] = [metrics_target]
    config["scrape_configs"] = [job]
    return config, dict(static.get("labels", {}))


def alertmanager_config(webhook_netloc: str) -> dict[str, Any]:
    """The example Alertmanager configuration, its webhooks sent to the test's receiver.

    Each receiver keeps its URL path, so the path a notification arrives on
    says which receiver the example's routes chose. Group wait and interval
    are one second (the example's are tens of seconds and minutes).
    """
    config: dict[str, Any] = yaml.safe_load(ALERTMANAGER_EXAMPLE.read_text(encoding="utf-8"))

    def routes(route: dict[str, Any]) -> Iterator[dict[str, Any]]:
        yield route
        for child in route.get("routes", []):
            yield from routes(child)

    for i, route in enumerate(routes(config["route"])):
        for key in ("group_wait", "group_interval"):
            if i == 0 or key in route:
                route[key] = "1s"
    for receiver in config["receivers"]:
        hooks = receiver.get("webhook_configs")
        assert hooks, f"{ALERTMANAGER_EXAMPLE}: receiver {receiver['name']} has no webhook"
        for hook in hooks:
            hook["url"] = (
                urllib.parse.urlsplit(hook["url"])._replace(netloc=webhook_netloc).geturl()
            )
    return config


def receiver_path(config: dict[str, Any], name: str) -> str:
    """The URL path of receiver ``name``'s (first) webhook."""
    (receiver,) = (r for r in config["receivers"] if r["name"] == name)
    path: str = urllib.parse.urlsplit(receiver["webhook_configs"][0]["url"]).path
    return path


def agent_config(server: str, asset: str, *, spall_onset_day: float | None, seed: int) -> str:
    """An agent configuration streaming a simulated gearbox in real time."""
    config = {
        "server": server,
        "asset": asset,
        "agent_id": f"integration-{asset}",
        "source": {
            "type": "simulator",
            "rate": REVOLUTIONS_PER_SECOND,
            "revolutions_per_day": REVOLUTIONS_PER_DAY,
            "spall_onset_day": spall_onset_day,
            "seed": seed,
        },
        "framing": {"samples_per_rev": 1200, "rpm": 1000},
        "batch": {"revolutions": 10, "max_latency_seconds": 0.25},
        "connect_timeout_seconds": 20,
    }
    return yaml.safe_dump(config, sort_keys=False)


def server_config() -> dict[str, Any]:
    """The server's configuration: ``healthy`` lists the baselines, other assets the default.

    Addresses and the state file come from `start_gearwatch_server`'s flags.
    """
    return {"assets": {HEALTHY: {"detectors": list(HEALTHY_DETECTORS)}}}


def detectors_of(asset: str) -> tuple[str, ...]:
    """The detector instances `server_config` runs for ``asset``."""
    pipelines = server_config()["assets"]
    if asset in pipelines:
        return tuple(pipelines[asset]["detectors"])
    return tuple(spec.name for spec in DEFAULT_PIPELINE.detectors)


def write_yaml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(data, allow_unicode=True, sort_keys=False), encoding="utf-8")
    return path


# --- the running stack ------------------------------------------------------------


@dataclass
class Stack:
    """The servers of the module, and how to explain a failure."""

    prometheus: PrometheusApi
    alertmanager_url: str
    alertmanager_config: dict[str, Any]
    webhook: WebhookReceiver
    server: GearwatchServer
    agents: dict[str, ManagedProcess]
    procs: ProcessGroup
    target_labels: dict[str, str]

    def alerts(self, name: str, state: str | None = None, **labels: str) -> list[dict[str, Any]]:
        """Prometheus' active alerts named ``name`` with ``labels`` (and ``state``, if given)."""
        return [
            a
            for a in self.prometheus.alerts()
            if a["labels"].get("alertname") == name
            and (state is None or a["state"] == state)
            and all(a["labels"].get(k) == v for k, v in labels.items())
        ]

    def received(self, name: str, **labels: str) -> list[tuple[Notification, dict[str, Any]]]:
        """Firing alerts named ``name`` with ``labels`` that reached the webhook."""
        return [
            (n, a)
            for n in self.webhook.notifications()
            for a in n.alerts()
            if a["status"] == "firing"
            and a["labels"].get("alertname") == name
            and all(a["labels"].get(k) == v for k, v in labels.items())
        ]

    def value(self, expr: str) -> float | None:
        """The value of a one-series query (None if no series)."""
        result = self.prometheus.query(expr)
        assert len(result) <= 1, f"{expr}: {len(result)} series"
        return float(result[0]["value"][1]) if result else None

    def diagnose(self) -> str:
        """Prometheus' alerts, targets and last scrape, the notifications, the process logs."""

        def targets() -> Any:
            keys = ("scrapeUrl", "health", "lastScrape", "lastScrapeDuration", "lastError")
            return [{k: t.get(k) for k in keys} for t in self.prometheus.targets()]

        def last_scrape() -> Any:
            series = self.prometheus.query('{job="gearwatch", __name__=~"gearwatch_.*|up"}')
            lines = []
            for s in series:
                labels = dict(s["metric"])
                name = labels.pop("__name__", "")
                if name.endswith("_bucket"):
                    continue
                for key in ("job", "instance", *self.target_labels):
                    labels.pop(key, None)
                pairs = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
                lines.append(f"{name}{{{pairs}}} {s['value'][1]}")
            return sorted(lines)

        sections = []
        for title, fetch in (
            ("Prometheus /api/v1/alerts", self.prometheus.alerts),
            ("Prometheus /api/v1/targets", targets),
            ("the last scrape of the gearwatch server, as Prometheus holds it", last_scrape),
            (
                "notifications received by the webhook",
                lambda: [(n.path, n.payload) for n in self.webhook.notifications()],
            ),
        ):
            try:
                body = json.dumps(fetch(), indent=1, ensure_ascii=False)
            except (OSError, ValueError) as exc:
                body = f"unavailable: {exc!r}"
            sections.append(f"=== {title}:\n{body}")
        sections.append(f"=== processes:\n{self.procs.report()}")
        return "\n".join(sections)

    def fail(self, message: str) -> NoReturn:
        pytest.fail(f"{message}\n{self.diagnose()}", pytrace=False)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    prometheus_binary = require_tool("prometheus", "prometheus")
    alertmanager_binary = require_tool("prometheus-alertmanager", "prometheus-alertmanager")
    promtool = require_tool("promtool", "prometheus")
    root = tmp_path_factory.mktemp("integration")
    rules_file = write_compressed_rules(root / RULES_FILE.name)
    promtool_check_rules(promtool, rules_file)

    with contextlib.ExitStack() as cleanup:
        webhook = cleanup.enter_context(WebhookReceiver())
        procs = cleanup.enter_context(ProcessGroup(root / "logs"))

        am_config = alertmanager_config(webhook.netloc)
        am_port = free_port()
        alertmanager_url = start_alertmanager(
            procs,
            alertmanager_binary,
            config=write_yaml(root / "alertmanager.yml", am_config),
            storage=root / "alertmanager",
            port=am_port,
        )

        server = start_gearwatch_server(
            procs,
            state=root / "state.sqlite",
            config=write_yaml(root / "server.yaml", server_config()),
        )
        agent = console_script("gearwatch-agent")
        agents = {}
        for asset, spall, seed in ((FAULTY, SPALL_ONSET_DAY, 1), (HEALTHY, None, 2)):
            config_file = root / f"agent-{asset}.yaml"
            config_file.write_text(
                agent_config(server.grpc_target, asset, spall_onset_day=spall, seed=seed),
                encoding="utf-8",
            )
            agents[asset] = procs.start(f"agent-{asset}", [agent, "--config", config_file])

        prom_config, target_labels = prometheus_config(
            rules_file, server.metrics_target, f"127.0.0.1:{am_port}"
        )
        prometheus = start_prometheus(
            procs,
            prometheus_binary,
            config=write_yaml(root / "prometheus.yml", prom_config),
            storage=root / "prometheus",
            port=free_port(),
        )
        stack = Stack(
            prometheus=prometheus,
            alertmanager_url=alertmanager_url,
            alertmanager_config=am_config,
            webhook=webhook,
            server=server,
            agents=agents,
            procs=procs,
            target_labels=target_labels,
        )

        def both_monitoring() -> bool:
            for asset, process in agents.items():
                if not process.running():
                    stack.fail(f"the {asset} agent exited early")
            progress = stack.prometheus.query(
                f'gearwatch_learning_progress_ratio{{asset=~"{FAULTY}|{HEALTHY}"}}'
            )
            detectors = sorted((s["metric"]["asset"], s["metric"]["detector"]) for s in progress)
            wanted = sorted((a, d) for a in (FAULTY, HEALTHY) for d in detectors_of(a))
            return detectors == wanted and all(float(s["value"][1]) == 1 for s in progress)

        wait_for(
            both_monitoring,
            what="both assets past learning in Prometheus (every detector of their pipelines)",
            timeout=CONDITION_TIMEOUT,
            diagnose=stack.diagnose,
        )
        yield stack


# --- the tests against the running stack ----------------------------------------------


def test_the_stack_runs_the_baselines_on_the_healthy_asset_only() -> None:
    """The premise of the panel tests: one asset on the default pipeline, one with baselines."""
    assert set(detectors_of(FAULTY)).isdisjoint(BASELINE_DETECTORS), detectors_of(FAULTY)
    assert set(BASELINE_DETECTORS) < set(detectors_of(HEALTHY)), detectors_of(HEALTHY)
    assert set(detectors_of(FAULTY)) < set(detectors_of(HEALTHY))


def _wait_for_series(stack: Stack, queries: list[PanelQuery], what: str) -> None:
    """Wait until every one of ``queries`` returns series; fail naming the empty ones."""
    assert queries, what
    empty: list[PanelQuery] = []

    def all_answered() -> bool:
        empty[:] = [q for q in queries if not stack.prometheus.query(q.expr)]
        return not empty

    wait_for(
        all_answered,
        what=what,
        timeout=CONDITION_TIMEOUT,
        diagnose=lambda: (
            "panels without series:\n"
            + "\n".join(f"  {q.dashboard} / {q.panel} / {q.ref_id}: {q.expr}" for q in empty)
            + "\n"
            + stack.diagnose()
        ),
    )


@pytest.mark.integration
def test_every_dashboard_panel_query_returns_series(stack: Stack) -> None:
    """On the default pipeline every panel has series but the baselines', which has none.

    The asset with the baselines in its pipeline has series in every panel,
    the baselines' too: a score and an S_d line for each of the two.
    """
    queries = list(panel_queries(asset=FAULTY))
    assert len(queries) > 10, queries
    baselines = [q for q in queries if q.panel == BASELINES_PANEL]
    assert [q.ref_id for q in baselines] == ["A", "B"], baselines
    _wait_for_series(
        stack,
        [q for q in queries if q.panel != BASELINES_PANEL],
        f"every dashboard panel query for {FAULTY} (default pipeline) to return series",
    )
    for query in baselines:  # described as empty unless the pipeline lists them
        assert not stack.prometheus.query(query.expr), query

    with_baselines = list(panel_queries(asset=HEALTHY))
    _wait_for_series(
        stack,
        with_baselines,
        f"every dashboard panel query for {HEALTHY} (pipeline with the baselines) to return series",
    )
    for query in (q for q in with_baselines if q.panel == BASELINES_PANEL):
        series = stack.prometheus.query(query.expr)
        drawn = sorted(s["metric"].get("detector", "") for s in series)
        assert drawn == sorted(BASELINE_DETECTORS), (query.ref_id, series)
        assert all(float(s["value"][1]) > 0 for s in series), series  # on the log axis


def _show(capsys: pytest.CaptureFixture[str], title: str, item: dict[str, Any]) -> None:
    with capsys.disabled():
        print(f"\n{title}\n{json.dumps(item, indent=2, ensure_ascii=False)}", flush=True)


@pytest.mark.integration
def test_gear_fault_alert_fires_for_the_faulty_asset_only_and_reaches_the_webhook(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    def firing_for_the_faulty_asset_only() -> list[dict[str, Any]]:
        if stack.alerts("GearToothFault", asset=HEALTHY):
            stack.fail(f"GearToothFault is active for the {HEALTHY} asset")
        # gear_health may page for the spall too (its own alert, named so);
        # this test follows the paper's detector's
        return stack.alerts(
            "GearToothFault", asset=FAULTY, detector="optimal_filter", state="firing"
        )

    (alert,) = wait_for(
        firing_for_the_faulty_asset_only,
        what=f"GearToothFault firing for {FAULTY} in Prometheus",
        timeout=CONDITION_TIMEOUT,
        diagnose=stack.diagnose,
    )
    assert alert["labels"]["severity"] == "page"
    assert alert["labels"]["detector"] == "optimal_filter"
    flagged = f'max_over_time(gearwatch_cdd{{asset="{FAULTY}", detector="optimal_filter"}}[10s])'
    assert stack.value(flagged) == 1

    ((notification, received),) = wait_for(
        lambda: stack.received("GearToothFault", asset=FAULTY, detector="optimal_filter")[:1],
        what=f"GearToothFault for {FAULTY} at the webhook",
        timeout=CONDITION_TIMEOUT,
        diagnose=stack.diagnose,
    )
    _show(
        capsys,
        f"GearToothFault received by the webhook at {notification.path}"
        f" (receiver {notification.payload.get('receiver')}):",
        received,
    )
    assert notification.payload["receiver"] == PAGE_RECEIVER
    assert notification.path == receiver_path(stack.alertmanager_config, PAGE_RECEIVER)
    labels = received["labels"]
    assert labels["alertname"] == "GearToothFault"
    assert labels["asset"] == FAULTY
    assert labels["severity"] == "page"
    assert labels["detector"] == "optimal_filter"
    for key, value in stack.target_labels.items():  # site and plant, from the scrape config
        assert labels.get(key) == value, (key, labels)
    annotations = received["annotations"]
    assert FAULTY in annotations["summary"], annotations
    # the score (σ_r²) and S_d are queried by the description's template: both found.
    assert "n/a" not in annotations["description"], annotations
    assert annotations["runbook"] == "docs/deployment.md#geartoothfault"

    # The healthy asset: monitoring, quiet, never pending or firing, never notified.
    assert (
        stack.value(
            f'gearwatch_learning_progress_ratio{{asset="{HEALTHY}", detector="optimal_filter"}}'
        )
        == 1
    )
    fraction = stack.value(
        "asset_detector:gearwatch_revolutions_flagged:ratio_rate10m"
        f'{{asset="{HEALTHY}", detector="optimal_filter"}}'
    )
    assert fraction is not None and fraction < 0.5, fraction
    history = stack.prometheus.query(
        f'count_over_time(ALERTS{{alertname="GearToothFault", asset="{HEALTHY}"}}[1h])'
    )
    if history:
        stack.fail(f"GearToothFault was active for {HEALTHY} at some point: {history}")
    assert not [
        a
        for n in stack.webhook.notifications()
        for a in n.alerts()
        if a["labels"].get("alertname") == "GearToothFault" and a["labels"].get("asset") != FAULTY
    ]


@pytest.mark.integration
def test_silent_agent_alert_fires_when_an_agent_stops(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    if stack.alerts("GearwatchAgentSilent"):
        stack.fail("GearwatchAgentSilent is active while both agents stream")
    agent = stack.agents[HEALTHY]
    status = agent.stop(grace=15)
    assert status == 0, f"the {HEALTHY} agent exited with {status} on SIGTERM:\n{agent.tail()}"

    def silent_for_the_stopped_asset_only() -> list[dict[str, Any]]:
        if stack.alerts("GearwatchAgentSilent", asset=FAULTY):
            stack.fail(f"GearwatchAgentSilent is active for {FAULTY}, whose agent streams")
        return stack.alerts("GearwatchAgentSilent", asset=HEALTHY, state="firing")

    (alert,) = wait_for(
        silent_for_the_stopped_asset_only,
        what=f"GearwatchAgentSilent firing for {HEALTHY} in Prometheus",
        timeout=CONDITION_TIMEOUT,
        diagnose=stack.diagnose,
    )
    assert alert["labels"]["severity"] == "warning"

    ((notification, received),) = wait_for(
        lambda: stack.received("GearwatchAgentSilent", asset=HEALTHY)[:1],
        what=f"GearwatchAgentSilent for {HEALTHY} at the webhook",
        timeout=CONDITION_TIMEOUT,
        diagnose=stack.diagnose,
    )
    _show(
        capsys,
        f"GearwatchAgentSilent received by the webhook at {notification.path}"
        f" (receiver {notification.payload.get('receiver')}):",
        received,
    )
    assert notification.payload["receiver"] == WARNING_RECEIVER
    assert notification.path == receiver_path(stack.alertmanager_config, WARNING_RECEIVER)
    assert received["labels"]["asset"] == HEALTHY
    assert received["labels"]["severity"] == "warning"
    assert HEALTHY in received["annotations"]["summary"]
    assert not stack.received("GearwatchAgentSilent", asset=FAULTY)

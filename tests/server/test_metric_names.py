"""The README's metric table is what the server exposes, and importing the server changes no global.

The exposed side is the server's own registry (`ServerMetrics` on
`default_registry`) with one asset and one detector whose every value is set,
so every family has a sample to read its labels from.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from prometheus_client import generate_latest

from gearwatch.agent.source_plugins.hookspec import SourceSpec
from gearwatch.plugins.hookspec import GearwatchSpec
from gearwatch.plugins.kurtosis import KurtosisDetector
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import DetectorSlot
from gearwatch.server.sensor_faults import SensorFault

README = Path(__file__).resolve().parents[2] / "README.md"

Documented = dict[str, tuple[str, frozenset[str]]]
"""Metric name -> (type, label names)."""


def _readme_table() -> Documented:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Metrics\n") :]
    section = section[: section.index("\n## ")]
    table: Documented = {}
    for name, kind, labels in re.findall(r"^\| `([a-z_]+)` \| (\w+) \|([^|]*)\|", section, re.M):
        assert name not in table, f"{name} is in the README's table twice"
        table[name] = (kind, frozenset(filter(None, (s.strip() for s in labels.split(",")))))
    assert table, "no metric table found in the README's Metrics section"
    return table


def _exposed() -> tuple[Documented, set[str]]:
    """The server's families: gearwatch ones by name, type and labels; the others by name."""
    metrics = ServerMetrics(version="0.0.0")
    board = metrics.board
    slot = DetectorSlot("optimal_filter", "optimal_filter", KurtosisDetector(), 50)
    board.ensure_asset(
        "gearbox-01",
        [slot.name],
        revolutions=10,
        last_timestamp=1.7e9,
        bins={slot.name: ["speed_rpm=[600,1200)"]},  # the operating-bin families' samples
    )
    latest = {
        "cdd": 1.0,
        "score": 2.0,
        "threshold": 1.5,
        "residual_variance": 0.3,
        "severity": 1.2,
    }
    board.restore("gearbox-01", {slot.name: latest}, [slot])
    # A named channel of the same asset: its per-channel families carry `channel`.
    board.ensure_asset(
        "gearbox-01#nde",
        [slot.name],
        revolutions=10,
        last_timestamp=1.7e9,
        bins={slot.name: ["speed_rpm=[600,1200)"]},
    )
    board.restore("gearbox-01#nde", {slot.name: latest}, [slot])
    board.reject("gearbox-01", "bad_shape")
    board.drop("gearbox-01", "buffer_full")
    board.sensor_faults("gearbox-01", {next(iter(SensorFault)).value: 1})
    board.agents(1)
    metrics.observe_latency(0.01)
    ours: Documented = {}
    others: set[str] = set()
    for family in metrics.registry.collect():
        if not family.name.startswith("gearwatch_"):
            others.add(family.name)
            continue
        name = f"{family.name}_total" if family.type == "counter" else family.name
        labels = {label for s in family.samples for label in s.labels} - {"le"}
        assert family.samples, f"{name} has no sample: the test's board misses a value"
        ours[name] = (family.type, frozenset(labels))
    return ours, others


def test_readme_metric_table_is_what_the_server_exposes() -> None:
    documented, (exposed, others) = _readme_table(), _exposed()
    undocumented = sorted(set(exposed) - set(documented))
    stale = sorted(set(documented) - set(exposed))
    assert not undocumented and not stale, (
        f"README.md ## Metrics: add {undocumented or 'nothing'}, remove {stale or 'nothing'}"
    )
    wrong = {
        name: {"README": documented[name], "server": exposed[name]}
        for name in exposed
        if documented[name] != exposed[name]
    }
    assert not wrong, f"README.md ## Metrics: type or labels differ: {wrong}"
    assert others and all(n.startswith(("process_", "python_")) for n in others), others


def test_every_metric_the_readme_mentions_exists_with_its_labels() -> None:
    """Names in prose (``gearwatch_x_total{asset,reason}``) as well as in the table."""
    exposed, _ = _exposed()
    hooks = {
        name
        for spec in (GearwatchSpec, SourceSpec)
        for name in vars(spec)
        if name.startswith("gearwatch_")
    }
    text = README.read_text(encoding="utf-8")
    for name, labels in re.findall(r"`(gearwatch_[a-z_]+)(?:\{([a-z_,]*)\})?`", text):
        if name in hooks:
            continue
        assert name in exposed, f"README.md mentions {name}, which the server does not expose"
        if labels:
            assert frozenset(labels.split(",")) == exposed[name][1], (name, labels)


def test_no_created_series_are_exposed() -> None:
    metrics = ServerMetrics(version="0.0.0")
    metrics.observe_latency(0.01)
    assert b"_created" not in generate_latest(metrics.registry)


def test_importing_the_server_leaves_prometheus_client_settings_alone() -> None:
    """No import-time side effects: ``_created`` series stay on for everyone else's metrics.

    In a fresh process, so what the test process imported before does not matter.
    """
    code = """
import importlib, pkgutil
import prometheus_client.metrics as client
before = client._use_created
import gearwatch.server
for module in pkgutil.walk_packages(gearwatch.server.__path__, "gearwatch.server."):
    importlib.import_module(module.name)
importlib.import_module("gearwatch.cli.main")
print(before, client._use_created)
"""
    env = {k: v for k, v in os.environ.items() if k != "PROMETHEUS_DISABLE_CREATED_SERIES"}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["True", "True"]

"""A retired asset's series (`ResultsBoard.retire`): its flat life revolutions, nothing else.

A replica on a shared store retires an asset whose stream ended or whose
ownership it lost. Both exposition paths (the board's rendered text that
``/metrics`` serves, and the collector a registry scrape runs) must then
show only ``gearwatch_revolutions_total`` at its last value, per channel,
and nothing of an asset that was only reserved; serving it again brings
every series back.
"""

from __future__ import annotations

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from gearwatch.server.metrics import ServerMetrics


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if "asset" in s.labels
    }


def _both(metrics: ServerMetrics) -> list[dict[tuple[str, tuple[tuple[str, str], ...]], float]]:
    """The asset samples of the board's text and of a registry scrape (they must agree)."""
    return [
        _samples(metrics.collector.text()),
        _samples(generate_latest(metrics.registry).decode()),
    ]


@pytest.mark.parametrize("revolutions", [0, 1, 977, 2**40])
def test_a_retired_asset_keeps_only_its_flat_life_revolutions(revolutions: int) -> None:
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    board = metrics.board
    board.ensure_asset("gb", ["optimal_filter"], revolutions=revolutions, last_timestamp=1.7e9)
    board.ensure_asset("gb#ch2", ["optimal_filter"], revolutions=revolutions + 5)
    board.connected("gb", True)
    assert all(("gearwatch_cdd", (("asset", "gb"), ("detector", "optimal_filter"))) in s
               for s in _both(metrics))  # fmt: skip
    board.connected("gb", False)
    board.retire("gb")
    board.retire("gb#ch2")
    expected = {
        ("gearwatch_revolutions_total", (("asset", "gb"),)): revolutions,
        ("gearwatch_revolutions_total", (("asset", "gb"), ("channel", "ch2"))): revolutions + 5,
    }
    assert _both(metrics) == [expected, expected]
    assert board.server_values().assets == 0  # not served here any more

    board.ensure_asset("gb", ["optimal_filter"], revolutions=revolutions + 8, last_timestamp=2e9)
    for samples in _both(metrics):
        assert samples[("gearwatch_revolutions_total", (("asset", "gb"),))] == revolutions + 8
        assert samples[("gearwatch_last_revolution_timestamp_seconds", (("asset", "gb"),))] == 2e9


def test_a_reserved_asset_retired_leaves_nothing() -> None:
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    metrics.board.reserve("new")
    metrics.board.ensure_asset("new", ["kurtosis"])  # loaded at the Hello, never committed
    metrics.board.retire("new")
    metrics.board.retire("never-seen")
    assert _both(metrics) == [{}, {}]

"""The evidence store's memory: nothing allocated ahead of need, and budgets for the whole fleet.

A restored fleet that has just started monitoring must not hold each asset's
trends at their full size (512 samples per detector), and the flagged records
and trends of every asset together must stay within the fleet-wide budgets
(`gearwatch.server.evidence.FLEET_BYTES`, ``FLEET_TREND_BYTES``), whatever
the number of assets, while each trend still spans everything it has seen.
"""

from __future__ import annotations

import gc
import tracemalloc
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from gearwatch.plugins.detector import DetectorResults, Phase
from gearwatch.server.evidence import (
    FIRST_TREND_POINTS,
    MIN_TREND_POINTS,
    EvidenceStore,
    decode_records,
)
from gearwatch.server.pipeline import DetectorSlot, Scored

DETECTORS = ("optimal_filter", "kurtosis", "cepstrum", "gear_health")
"""The default pipeline's detector names: four trends per asset."""


class _Flagging:
    """A detector stand-in whose evidence is ``size`` floats."""

    phase = Phase.MONITORING

    def __init__(self, size: int) -> None:
        self.size = size

    def evidence(self) -> dict[str, Any]:
        return {"kind": "test", "values": np.linspace(0.0, 1.0, self.size)}


def _pipeline(revolutions: int, size: int = 100) -> Any:
    slots = [DetectorSlot(name, name, _Flagging(size), 1) for name in DETECTORS]  # type: ignore[arg-type]
    return SimpleNamespace(slots=slots, revolutions=revolutions)


def _results(rows: int, rng: np.random.Generator, *, flagged: bool) -> DetectorResults:
    score = rng.uniform(0.5, 3.0, rows)
    return DetectorResults(
        phase=Phase.MONITORING,
        score=score,
        threshold=1.5,
        cdd=np.full(rows, 1 if flagged else 0, dtype=np.int8),
        extras={f"x{k}": score * k for k in range(8)},
        severity=score / 1.5,
    )


def _block(
    store: EvidenceStore,
    asset: str,
    first: int,
    rows: int,
    rng: np.random.Generator,
    *,
    flagged: bool = False,
    size: int = 100,
) -> None:
    scored = [Scored(name, first, _results(rows, rng, flagged=flagged)) for name in DETECTORS]
    store.observe(asset, _pipeline(first + rows, size), scored)


def _trends(store: EvidenceStore, asset: str) -> list[dict[str, Any]]:
    return [r for r in decode_records(store.records(asset)) if r["type"] == "trend"]


@pytest.mark.parametrize("seed", range(3))
def test_a_fleet_that_just_started_monitoring_holds_its_trends_small(seed: int) -> None:
    """One 16-revolution block per asset: under 4 kB of evidence per asset (was ≈ 70 kB)."""
    rng = np.random.default_rng(seed)
    assets = int(rng.integers(150, 300))
    first = int(rng.integers(0, 10_000))
    store = EvidenceStore()
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(assets):
            _block(store, f"gb-{i}", first, 16, rng)
        gc.collect()
        per_asset = (tracemalloc.get_traced_memory()[0] - before) / assets
    finally:
        tracemalloc.stop()
    assert per_asset < 4_000, per_asset
    memory = store.memory()
    assert memory["trends"] == assets * len(DETECTORS)
    point = 8 + 4 * (4 + 8)
    assert memory["trend_bytes"] == assets * len(DETECTORS) * FIRST_TREND_POINTS * point
    (trend, *_) = _trends(store, "gb-0")
    assert trend["revolution"] == [first] and trend["every"] == 16


@pytest.mark.parametrize("seed", range(4))
def test_the_trends_of_a_fleet_stay_within_the_fleet_budget_and_span_everything(
    seed: int,
) -> None:
    rng = np.random.default_rng(100 + seed)
    assets = int(rng.integers(20, 60))
    point = 8 + 4 * (4 + 8)
    budget = int(rng.integers(20, 60)) * 1024
    store = EvidenceStore(trend_every=1, fleet_trend_bytes=budget)
    trends = assets * len(DETECTORS)
    share = max(min(budget // (trends * point), 512), MIN_TREND_POINTS)
    blocks, rows = int(rng.integers(30, 60)), int(rng.integers(8, 40))
    for b in range(blocks):
        for i in range(assets):
            _block(store, f"gb-{i}", b * rows, rows, rng)
    end = blocks * rows
    # every trend was sized when the fleet had all its trends, so each is within its share
    assert store.memory()["trend_bytes"] <= trends * share * point
    assert store.memory()["trend_bytes"] <= max(budget, trends * MIN_TREND_POINTS * point)
    for i in range(0, assets, 7):
        for trend in _trends(store, f"gb-{i}"):
            assert len(trend["revolution"]) <= share
            assert trend["revolution"][0] == 0
            assert trend["revolution"][-1] > end - 1 - trend["every"]
            assert np.all(np.diff(trend["revolution"]) == trend["every"])
            assert trend["every"] & (trend["every"] - 1) == 0  # doubled at each halving


def test_trends_grown_while_the_fleet_was_small_come_down_to_their_share() -> None:
    rng = np.random.default_rng(7)
    point = 8 + 4 * (4 + 8)
    budget = 4 * 128 * point  # one asset's four trends at 128 samples each
    store = EvidenceStore(trend_every=1, fleet_trend_bytes=budget)
    for b in range(20):  # 320 revolutions: the first asset's trends grow to 128 samples
        _block(store, "early", b * 16, 16, rng)
    assert store.memory()["trend_bytes"] == budget
    for i in range(7):  # eight assets now: a share is 32 samples
        _block(store, f"late-{i}", 0, 16, rng)
    for b in range(20, 40):
        _block(store, "early", b * 16, 16, rng)
    for trend in _trends(store, "early"):
        assert len(trend["revolution"]) <= 32
        assert trend["revolution"][0] == 0 and trend["revolution"][-1] >= 639 - trend["every"]
    memory = store.memory()
    assert memory["trend_bytes"] <= 8 * 4 * 32 * point


@pytest.mark.parametrize("seed", range(4))
def test_the_flagged_records_of_a_fleet_stay_within_the_fleet_budget(seed: int) -> None:
    """Over the fleet budget the asset holding most loses its oldest: a quiet one keeps its own."""
    rng = np.random.default_rng(200 + seed)
    fleet = int(rng.integers(60, 120)) * 1024
    store = EvidenceStore(capture_every=1, fleet_bytes=fleet)
    _block(store, "quiet", 0, 1, rng, flagged=True, size=200)  # four records, one per detector
    quiet = decode_records(store.records("quiet"))[0]["bytes"]
    loud = [f"loud-{i}" for i in range(int(rng.integers(2, 5)))]
    for b in range(int(rng.integers(40, 80))):
        for name in loud:
            _block(store, name, b, 1, rng, flagged=True, size=int(rng.integers(100, 400)))
            assert store.memory()["records_bytes"] <= fleet
    summaries = {name: decode_records(store.records(name))[0] for name in ["quiet", *loud]}
    assert summaries["quiet"]["records"] == 4 and summaries["quiet"]["bytes"] == quiet
    assert sum(s["bytes"] for s in summaries.values()) == store.memory()["records_bytes"]
    assert all(s["evicted"] > 0 for name, s in summaries.items() if name != "quiet")
    assert all(s["fleet_bytes"] == fleet for s in summaries.values())
    for name in loud:  # each loud asset keeps its most recent records
        flags = [r for r in decode_records(store.records(name)) if r["type"] == "flag"]
        revolutions = [f["revolution"] for f in flags]
        assert revolutions == sorted(revolutions) and revolutions[-1] == b


def test_fleet_budgets_are_validated() -> None:
    with pytest.raises(ValueError, match="fleet_bytes"):
        EvidenceStore(fleet_bytes=0)
    with pytest.raises(ValueError, match="fleet_trend_bytes"):
        EvidenceStore(fleet_trend_bytes=-1)
    store = EvidenceStore(max_bytes=1 << 30, fleet_bytes=1 << 20)
    assert store.max_bytes == 1 << 20 and store.max_record_bytes <= 1 << 20

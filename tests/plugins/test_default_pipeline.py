"""The default pipeline: which detectors, and how little of their state a batch changes.

Issue #12 budgets ≤ 2 kB written per asset and batch. The store rewrites a
value only when it changed (`gearwatch.server.record_codec`), so what counts
is what changes from one batch to the next; here that is measured on the
detectors' own states, through JSON, as the server saves them.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins import Detector
from gearwatch.server.pipeline_config import COMPARE_PIPELINE, DEFAULT_PIPELINE
from gearwatch.server.plugin_host import PluginHost

LEARN = 50
BATCH = 16
SAMPLES = 1200


def test_the_default_pipeline_is_the_optimal_filter_and_gear_health_with_defaults() -> None:
    assert [(d.name, d.plugin, dict(d.params)) for d in DEFAULT_PIPELINE.detectors] == [
        ("optimal_filter", "optimal_filter", {}),
        ("gear_health", "gear_health", {}),
    ]
    assert all(d.threshold is None and d.operating_bins is None for d in DEFAULT_PIPELINE.detectors)
    # the paper's baselines stay where they are compared
    assert {"kurtosis", "cepstrum"} <= {d.plugin for d in COMPARE_PIPELINE.detectors}


def _leaves(value: Any, path: str = "") -> Iterator[tuple[str, str]]:
    """Each leaf of a JSON value: (path, its JSON text)."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, f"{path}/{key}")
    elif isinstance(value, list) and any(isinstance(v, dict | list) for v in value):
        for i, item in enumerate(value):
            yield from _leaves(item, f"{path}/{i}")
    else:
        yield path, json.dumps(value)


def _changed(before: dict[str, Any], after: dict[str, Any]) -> dict[str, int]:
    """The leaves of ``after`` that differ from ``before``, with their JSON size."""
    old = dict(_leaves(before))
    return {p: len(text) for p, text in _leaves(after) if old.get(p) != text}


def _monitoring(seed: int) -> tuple[list[Detector], np.ndarray]:
    host = PluginHost(autoload=False)
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
    data = sim.revolutions(LEARN + 8 * BATCH, 1.0).astype(np.float32).astype(np.float64)
    detectors = [host.create(d.plugin, dict(d.params)) for d in DEFAULT_PIPELINE.detectors]
    for detector in detectors:
        detector.learn(data[:LEARN])
        detector.finish_learning()
    return detectors, data[LEARN:]


@pytest.mark.parametrize("seed", range(3))
def test_a_batch_ending_at_a_computation_point_changes_a_few_hundred_bytes(seed: int) -> None:
    # gear_health computes every 16 revolutions counted from the first: 64, 80, ... so a batch
    # of 16 after the first 14 monitored ones ends at a point, where its partial sum is empty
    detectors, rows = _monitoring(seed)
    for detector in detectors:
        detector.score(rows[:14])
    for start in range(14, 14 + 4 * BATCH, BATCH):
        for detector in detectors:
            before = json.loads(json.dumps(detector.save_state()))
            detector.score(rows[start : start + BATCH])
            changed = _changed(before, json.loads(json.dumps(detector.save_state())))
            # the filter memory, the counters, the values carried: never a signal
            assert sum(changed.values()) < 400, changed


@pytest.mark.parametrize("seed", range(3))
def test_mid_window_only_gear_healths_partial_sum_is_a_signal(seed: int) -> None:
    # a restart must continue exactly, so the sum of the window in progress is kept: one
    # float64 vector (a sum of float32 revolutions is not float32), 12.8 kB packed
    rng = np.random.default_rng(seed)
    detectors, rows = _monitoring(seed)
    offset = int(rng.integers(1, 14))
    for detector in detectors:
        detector.score(rows[:offset])
    for start in range(offset, offset + 3 * BATCH, BATCH):
        before = [json.loads(json.dumps(d.save_state())) for d in detectors]
        for detector in detectors:
            detector.score(rows[start : start + BATCH])
        after = [json.loads(json.dumps(d.save_state())) for d in detectors]
        assert sum(_changed(before[0], after[0]).values()) < 200
        changed = _changed(before[1], after[1])
        big = {p: n for p, n in changed.items() if n > 400}
        assert list(big) == ["/model/stream/block/averager/sum/data"]
        assert big["/model/stream/block/averager/sum/data"] < 8 * SAMPLES * 4 / 3 + 8
        assert sum(changed.values()) - sum(big.values()) < 400

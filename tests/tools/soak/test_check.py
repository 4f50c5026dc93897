"""The soak checks see a lost, a repeated or a swapped revolution, and accept re-blocking."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import capture, identify_pipeline
from gearwatch.server.store import AssetRecord
from gearwatch.tools.soak.check import check_asset, state_differences

PIPELINE = PipelineConfig(DEFAULT_PIPELINE.detectors, learn_revolutions=20)
COUNT = 60


@pytest.fixture(scope="module")
def pool() -> np.ndarray:
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=3)
    return sim.revolutions(23, 1.0).astype(np.float32)


def served(
    order: list[int], pool: np.ndarray, blocks: list[int], config: PipelineConfig = PIPELINE
) -> AssetRecord:
    """What a server stores after applying revolutions ``order`` in blocks of the given sizes."""
    host = PluginHost(autoload=False)
    pipeline = AssetPipeline("gb", config, host)
    rows = pool[np.asarray(order) % pool.shape[0]].astype(np.float64)
    start = 0
    for size in blocks:
        if start < len(rows):
            pipeline.process(rows[start : start + size])
            start += size
    if start < len(rows):
        pipeline.process(rows[start:])
    identities = identify_pipeline(pipeline, host.registrations())
    state = capture(pipeline, identities, latest={}, samples_per_rev=None, last_timestamp=None)
    return AssetRecord("gb", len(order) - 1, state, len(order), 0.0)


def test_the_same_revolutions_in_other_blocks_match(pool: np.ndarray) -> None:
    record = served(list(range(COUNT)), pool, [1, 7, 3, 16, 16, 2, 5])
    check = check_asset(record, COUNT, asset="gb", pool=pool, pipeline=PIPELINE)
    assert check.ok and check.differences == ()


@pytest.mark.parametrize(
    "order",
    [
        [i for i in range(COUNT + 1) if i != 40],  # one lost, one more at the end
        [*range(41), *range(40, COUNT - 1)],  # one applied twice
        [*range(COUNT - 2), COUNT - 1, COUNT - 2],  # the last two swapped
    ],
    ids=["lost", "duplicated", "swapped at the end"],
)
def test_a_wrong_sequence_of_revolutions_is_caught(pool: np.ndarray, order: list[int]) -> None:
    record = served(order, pool, [16] * 10)
    check = check_asset(record, COUNT, asset="gb", pool=pool, pipeline=PIPELINE)
    assert not check.ok
    assert check.differences  # the counts agree; the detector state does not
    assert any("filter_state" in d or "history" in d for d in check.differences)


def test_a_state_of_other_parameters_is_caught(pool: np.ndarray) -> None:
    other = PipelineConfig(
        tuple(
            replace(d, params={"fm": 1.5}) if d.plugin == "optimal_filter" else d
            for d in PIPELINE.detectors
        ),
        learn_revolutions=PIPELINE.learn_revolutions,
    )
    record = served(list(range(COUNT)), pool, [16] * 4, config=other)
    check = check_asset(record, COUNT, asset="gb", pool=pool, pipeline=PIPELINE)
    assert not check.ok
    assert ".detectors.optimal_filter: fingerprint of other parameters" in (check.differences or ())


def test_counts_alone_catch_a_short_or_long_run(pool: np.ndarray) -> None:
    short = check_asset(served(list(range(COUNT - 2)), pool, [16] * 5), COUNT, asset="gb")
    assert (short.lost, short.duplicated, short.ok) == (2, 0, False)
    long = check_asset(served(list(range(COUNT + 1)), pool, [16] * 5), COUNT, asset="gb")
    assert (long.lost, long.duplicated, long.ok) == (0, 1, False)


def test_differences_name_the_path() -> None:
    stored = {"a": {"b": [1.0, 2.0]}, "c": "x"}
    assert state_differences(stored, {"a": {"b": [1.0, 2.0 + 1e-12]}, "c": "x"}) == []
    assert state_differences(stored, {"a": {"b": [1.0, 2.5]}, "c": "y"}) == [
        ".a.b[1]: 2.0 != 2.5",
        ".c: 'x' != 'y'",
    ]

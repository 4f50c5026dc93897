"""#13.2: the longest revolution derived from the per-asset budget keeps the asset within it.

The derivation is checked against what it claims: the real pipeline, fed
revolutions of the derived length through its whole learning, keeps no more
memory and writes no larger record than the budget allows, and at half as
long again it would not fit (the cap is the budget's, not a round number).
"""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.server.budget import AssetBudget, kept_bytes, measure_footprint
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.record_codec import encode_record
from gearwatch.server.state import capture, identify_pipeline

HOST = PluginHost(autoload=False)
LIGHT = PipelineConfig(
    detectors=(
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("cepstrum", "cepstrum"),
    ),
    learn_revolutions=30,
)


def _peak(config: PipelineConfig, length: int, seed: int) -> tuple[int, int]:
    """Peak kept bytes and record bytes over the learning at ``length``."""
    pipeline = AssetPipeline("gb", config, HOST)
    identities = identify_pipeline(pipeline, HOST.registrations())
    rng = np.random.default_rng(seed)
    kept = stored = 0
    for done in range(0, config.learn_revolutions, 8):
        rows = min(8, config.learn_revolutions - done)
        block = rng.standard_normal((rows, length)).astype(np.float32).astype(np.float64)
        pipeline.process(block)
        record = encode_record(
            capture(pipeline, identities, latest={}, samples_per_rev=length, last_timestamp=0.0)
        )
        kept = max(kept, kept_bytes(pipeline))
        stored = max(stored, len(record.text) + sum(len(b) for b, _ in record.parts.values()))
    return kept, stored


@pytest.mark.parametrize(
    ("config", "budget"),
    [
        (LIGHT, AssetBudget(memory_bytes=2 << 20, state_bytes=2 << 20)),
        (LIGHT, AssetBudget(memory_bytes=1 << 20, state_bytes=4 << 20)),
        (DEFAULT_PIPELINE, AssetBudget(memory_bytes=4 << 20, state_bytes=2 << 20)),
    ],
)
def test_the_derived_length_fits_the_budget_and_half_again_does_not(
    config: PipelineConfig, budget: AssetBudget
) -> None:
    cap = measure_footprint(config, HOST).max_samples_per_rev(budget)
    for seed in range(2):
        kept, stored = _peak(config, cap, seed)
        assert kept <= budget.memory_bytes and stored <= budget.state_bytes, (cap, kept, stored)
    kept, stored = _peak(config, cap * 3 // 2, 0)
    assert kept > budget.memory_bytes or stored > budget.state_bytes


def test_a_long_learning_is_extrapolated_not_underestimated() -> None:
    long = PipelineConfig(detectors=LIGHT.detectors, learn_revolutions=400)
    short = measure_footprint(LIGHT, HOST)
    longer = measure_footprint(long, HOST)
    assert longer.state_per_sample > 5 * short.state_per_sample  # 400 against 30 revolutions
    budget = AssetBudget(memory_bytes=8 << 20, state_bytes=8 << 20)
    cap = longer.max_samples_per_rev(budget)
    kept, stored = _peak(long, cap, 0)
    assert kept <= budget.memory_bytes and stored <= budget.state_bytes

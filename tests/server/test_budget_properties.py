"""Property-based tests: the longest revolution is the longest the per-asset budget holds (#13.2).

For any measured footprint (fixed cost and cost per sample of memory and of
the stored record, from zero to far beyond the budget) and any budget:

* `Footprint.max_samples_per_rev` is within the wire's range (8 to 1,048,576);
* the peak at that length fits both budgets, unless even the shortest
  revolution the wire allows does not (then it is that shortest one);
* one sample more would not fit, unless it is the wire's longest;
* an explicit ``max_samples_per_rev`` is taken as it is (capped by the wire).

And the guard that applies it: a new asset's first frames of at most that
length pass `LengthGuard.check`, longer ones are refused whole
(`OverBudgetError`, every frame ``wrong_length``), and an asset with a
length refuses every other length (`LengthConflictError`).
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gearwatch.common.wire import MAX_SAMPLES_PER_REV, MIN_SAMPLES_PER_REV
from gearwatch.server.budget import AssetBudget, Footprint
from gearwatch.server.frames import RejectReason, ValidFrame
from gearwatch.server.grpc_errors import LengthConflictError, OverBudgetError
from gearwatch.server.length_guard import LengthGuard
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost

PROPERTIES = settings(
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

costs = st.one_of(
    st.just(0.0), st.floats(0, 1e4), st.floats(0, 1e9), st.sampled_from([1e-9, 0.5, 560.0])
)
fixed = st.one_of(st.just(0.0), st.floats(0, 2.0**41))
budgets = st.builds(
    AssetBudget,
    memory_bytes=st.integers(1 << 20, 2**40),
    state_bytes=st.integers(1 << 20, 2**40),
)


@PROPERTIES
@example(  # a fixed cost over the budget, no slope: once given the wire's longest
    footprint=Footprint(0.0, 0.0, 1048577.0, 0.0), budget=AssetBudget(1 << 20, 1 << 20)
)
@example(  # a slope so small its quotient overflowed (OverflowError)
    footprint=Footprint(0.0, 0.0, 0.0, 2.2250738585072014e-308),
    budget=AssetBudget(1 << 20, 1 << 20),
)
@given(
    footprint=st.builds(Footprint, fixed, costs, fixed, costs),
    budget=budgets,
)
def test_the_derived_length_is_the_longest_within_the_budget(
    footprint: Footprint, budget: AssetBudget
) -> None:
    n = footprint.max_samples_per_rev(budget)
    assert MIN_SAMPLES_PER_REV <= n <= MAX_SAMPLES_PER_REV

    def fits(length: int) -> bool:
        return (
            footprint.memory_bytes(length) <= budget.memory_bytes
            and footprint.state_bytes(length) <= budget.state_bytes
        )

    if n > MIN_SAMPLES_PER_REV:
        assert fits(n), (n, footprint.memory_bytes(n), footprint.state_bytes(n))
    else:
        assert fits(n) or not fits(MIN_SAMPLES_PER_REV)
    if n < MAX_SAMPLES_PER_REV and n > MIN_SAMPLES_PER_REV:
        assert not fits(n + 1)


@PROPERTIES
@given(
    footprint=st.builds(Footprint, fixed, costs, fixed, costs),
    explicit=st.integers(MIN_SAMPLES_PER_REV, MAX_SAMPLES_PER_REV),
)
def test_an_explicit_length_is_taken_as_it_is(footprint: Footprint, explicit: int) -> None:
    assert footprint.max_samples_per_rev(AssetBudget(max_samples_per_rev=explicit)) == explicit


HOST = PluginHost(autoload=False)
PIPELINE = PipelineConfig(detectors=(DetectorSpec("kurtosis", "kurtosis"),), learn_revolutions=20)


def _frames(count: int, length: int) -> list[ValidFrame]:
    row = np.zeros(length)
    return [ValidFrame("gb", i, 1.7e9 + i, None, row) for i in range(count)]


@PROPERTIES
@given(
    cap=st.integers(MIN_SAMPLES_PER_REV, 4096),
    length=st.integers(MIN_SAMPLES_PER_REV, 8192),
    established=st.one_of(st.none(), st.integers(MIN_SAMPLES_PER_REV, 8192)),
    count=st.integers(1, 4),
)
def test_the_guard_lets_through_exactly_the_lengths_allowed(
    cap: int, length: int, established: int | None, count: int
) -> None:
    guard = LengthGuard(AssetBudget(max_samples_per_rev=cap), HOST)
    frames = _frames(count, length)
    try:
        guard.check("gb", established, PIPELINE, frames)
    except LengthConflictError as exc:
        assert established is not None and length != established
        assert [(r.sequence, r.reason) for r in exc.rejections] == [
            (i, RejectReason.WRONG_LENGTH) for i in range(count)
        ]
        assert f"differs from the asset's {established}" in str(exc)
        return
    except OverBudgetError as exc:
        assert established is None and length > cap
        assert [(r.sequence, r.reason) for r in exc.rejections] == [
            (i, RejectReason.WRONG_LENGTH) for i in range(count)
        ]
        assert f"above {cap}" in str(exc)
        return
    assert length == established if established is not None else length <= cap

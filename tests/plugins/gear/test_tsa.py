from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from scipy import stats

from gearwatch.plugins.gear import SynchronousAverager
from gearwatch.plugins.gear.tsa import BlockAverager, computation_points, unpack_array


def direct_tsa(rows: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Mean over the last ``window`` rows up to each row, built independently of the ring."""
    padded = np.vstack([np.full((window - 1, rows.shape[1]), np.nan), rows])
    windows = sliding_window_view(padded, window, axis=0)  # (n, p, window)
    mean: NDArray[np.float64] = np.nanmean(windows, axis=2)
    return mean


def split(rows: NDArray[np.float64], sizes: list[int]) -> list[NDArray[np.float64]]:
    edges = np.cumsum(sizes)
    return [part for part in np.split(rows, edges[edges < len(rows)]) if len(part)]


@pytest.mark.parametrize("seed", range(10))
def test_streaming_equals_the_direct_mean_over_the_last_window(seed: int) -> None:
    rng = np.random.default_rng(seed)
    window, p = int(rng.integers(1, 9)), int(rng.integers(1, 20))
    rows = rng.normal(size=(int(rng.integers(1, 60)), p)) * 10.0 ** rng.uniform(-3, 3)
    averager = SynchronousAverager(window=window, samples_per_rev=p)
    parts = split(rows, list(rng.integers(1, 2 * window + 2, size=len(rows))))
    out = np.vstack([averager.update(part) for part in parts])
    np.testing.assert_allclose(
        out, direct_tsa(rows, window), rtol=1e-12, atol=1e-12 * abs(rows).max()
    )


@pytest.mark.parametrize("sizes", [[1], [5], [16], [3, 7, 1, 16, 2]])
@pytest.mark.parametrize("window", [1, 4, 16, 17])
def test_results_do_not_depend_on_how_the_stream_is_cut(sizes: list[int], window: int) -> None:
    rows = np.random.default_rng(window).normal(size=(80, 12))
    whole = SynchronousAverager(window=window, samples_per_rev=12).update(rows)
    averager = SynchronousAverager(window=window, samples_per_rev=12)
    cuts = split(rows, sizes * 80)
    np.testing.assert_array_equal(np.vstack([averager.update(c) for c in cuts]), whole)


@settings(max_examples=50, deadline=None)
@given(
    window=st.integers(1, 10),
    sizes=st.lists(st.integers(1, 25), min_size=1, max_size=12),
    seed=st.integers(0, 2**32 - 1),
)
def test_any_cut_gives_bitwise_the_same_averages(window: int, sizes: list[int], seed: int) -> None:
    rows = np.random.default_rng(seed).normal(size=(sum(sizes), 5))
    whole = SynchronousAverager(window=window, samples_per_rev=5).update(rows)
    averager = SynchronousAverager(window=window, samples_per_rev=5)
    np.testing.assert_array_equal(
        np.vstack([averager.update(c) for c in split(rows, sizes)]), whole
    )


@pytest.mark.parametrize("seed", range(10))
def test_restoring_from_json_state_continues_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    window, cut = int(rng.integers(1, 12)), int(rng.integers(0, 40))
    rows = rng.normal(size=(60, 9))
    through = SynchronousAverager(window=window, samples_per_rev=9)
    expected = through.update(rows)
    first = SynchronousAverager(window=window, samples_per_rev=9)
    if cut:
        first.update(rows[:cut])
    restored = SynchronousAverager.from_state(json.loads(json.dumps(first.state_dict())))
    assert (restored.count, restored.seen, restored.ready) == (first.count, first.seen, first.ready)
    np.testing.assert_array_equal(restored.update(rows[cut:]), expected[cut:])
    assert restored.state_dict() == through.state_dict()


def test_state_holds_window_times_p_floats_packed_exactly() -> None:
    averager = SynchronousAverager(window=16, samples_per_rev=1200)
    rng = np.random.default_rng(0)
    averager.update(rng.standard_normal((3, 1200)).astype(np.float32))  # as from the wire
    state = averager.state_dict()
    assert state["ring"]["shape"] == [16, 1200] and state["ring"]["dtype"] == "<f4"
    assert state["sum"]["dtype"] == "<f8"  # a running sum of float32 is not float32
    json.dumps(state)
    again = SynchronousAverager.from_state(state)
    assert again.state_dict() == state


def test_a_state_of_plain_lists_still_restores() -> None:
    averager = SynchronousAverager(window=2, samples_per_rev=4)
    averager.update(np.arange(8.0).reshape(2, 4))
    state = averager.state_dict()
    legacy = {**state, "ring": unpack_array(state["ring"]).tolist(), "sum": [4.0, 6.0, 8.0, 10.0]}
    assert SynchronousAverager.from_state(legacy).state_dict() == state


def test_count_and_ready_follow_the_revolutions_seen() -> None:
    averager = SynchronousAverager(window=3, samples_per_rev=2)
    assert (averager.count, averager.ready) == (0, False)
    averager.update(np.ones((2, 2)))
    assert (averager.count, averager.ready) == (2, False)
    averager.update(np.ones((5, 2)))
    assert (averager.count, averager.seen, averager.ready) == (3, 7, True)


def test_reset_is_a_fresh_averager() -> None:
    rows = np.random.default_rng(0).normal(size=(20, 4))
    averager = SynchronousAverager(window=6, samples_per_rev=4)
    averager.update(rows[::-1] * 1e6)
    averager.reset()
    assert (averager.count, averager.seen) == (0, 0)
    np.testing.assert_array_equal(
        averager.update(rows), SynchronousAverager(window=6, samples_per_rev=4).update(rows)
    )


def test_the_sum_is_recomputed_so_a_transient_is_not_absorbed_for_good() -> None:
    # A plain running sum loses the small revolutions added while 1e16 is in it:
    # (1e16 + 1) − 1e16 == 0. The exact recomputation every `window` updates
    # restores it.
    window = 4
    rows = np.ones((3 * window, 1))
    rows[0] = 1e16
    out = SynchronousAverager(window=window, samples_per_rev=1).update(rows)
    assert out[2 * window - 1, 0] == 1.0
    np.testing.assert_array_equal(out[2 * window - 1 :], 1.0)


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("window", [1, 4, 16, 64])
def test_noise_variance_of_the_average_falls_as_one_over_n(seed: int, window: int) -> None:
    # With the periodic part known, the error of one full-window TSA row is p
    # independent N(0, σ²/N) samples, so Σe²/(σ²/N) is χ² with p degrees of freedom.
    rng = np.random.default_rng(seed)
    p, sigma = 1200, 0.7
    theta = 2 * np.pi * np.arange(p) / p
    periodic = np.cos(20 * theta) + 0.3 * np.sin(3 * theta)
    rows = periodic + sigma * rng.normal(size=(window + 5, p))
    tsa = SynchronousAverager(window=window, samples_per_rev=p).update(rows)[-1]
    statistic = np.sum((tsa - periodic) ** 2) / (sigma**2 / window)
    alpha = 1e-6
    assert stats.chi2.ppf(alpha / 2, p) < statistic < stats.chi2.ppf(1 - alpha / 2, p)


@pytest.mark.parametrize("window", [0, -1, 2.5, True])
def test_a_bad_window_is_refused(window: object) -> None:
    with pytest.raises(ValueError, match="window must be an integer >= 1"):
        SynchronousAverager(window=window, samples_per_rev=8)  # type: ignore[arg-type]


def test_a_bad_samples_per_rev_is_refused() -> None:
    with pytest.raises(ValueError, match="samples_per_rev must be an integer >= 1"):
        SynchronousAverager(window=2, samples_per_rev=0)


@pytest.mark.parametrize("shape", [(3, 7), (8,), (2, 8, 1)])
def test_a_block_of_the_wrong_shape_is_refused(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"block must have shape \(n_revs, 8\)"):
        SynchronousAverager(window=2, samples_per_rev=8).update(np.zeros(shape))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_block_is_refused_and_leaves_the_state_alone(bad: float) -> None:
    averager = SynchronousAverager(window=2, samples_per_rev=3)
    averager.update(np.ones((1, 3)))
    before = averager.state_dict()
    block = np.ones((3, 3))
    block[1, 2] = bad
    with pytest.raises(ValueError, match="block row 1 holds NaN or infinity"):
        averager.update(block)
    assert averager.state_dict() == before


def test_a_state_of_the_wrong_shape_or_missing_a_key_is_refused() -> None:
    state = SynchronousAverager(window=2, samples_per_rev=3).state_dict()
    with pytest.raises(ValueError, match="lacks key 'sum'"):
        SynchronousAverager.from_state({k: v for k, v in state.items() if k != "sum"})
    with pytest.raises(ValueError, match="expected"):
        SynchronousAverager.from_state({**state, "ring": [[0.0] * 3]})
    with pytest.raises(ValueError, match="'seen'"):
        SynchronousAverager.from_state({**state, "seen": -1})


# -- the last revolutions, and the block averager -------------------------------------------


@pytest.mark.parametrize(("window", "seen"), [(1, 1), (4, 2), (4, 4), (4, 11), (5, 23)])
def test_last_gives_the_latest_revolutions_oldest_first(window: int, seen: int) -> None:
    rows = np.random.default_rng(seen).normal(size=(seen, 3))
    averager = SynchronousAverager(window=window, samples_per_rev=3)
    averager.update(rows)
    for r in range(averager.count + 1):
        np.testing.assert_array_equal(averager.last(r), rows[seen - r :])
    with pytest.raises(ValueError, match="revolutions must be in"):
        averager.last(averager.count + 1)


def sliding_at_points(
    rows: NDArray[np.float64], window: int, step: int
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The sliding averager's TSA at the computation points: what the block averager replaces."""
    computed = computation_points(1, len(rows), window=window, step=step)
    tsa = SynchronousAverager(window=window, samples_per_rev=rows.shape[1]).update(rows)
    return tsa[computed], computed


@pytest.mark.parametrize(("window", "step"), [(1, 1), (1, 3), (4, 4), (4, 8), (16, 16), (5, 15)])
def test_blocks_are_the_sliding_tsa_bit_for_bit_when_the_step_is_a_multiple(
    window: int, step: int
) -> None:
    rows = np.random.default_rng(step).normal(size=(101, 7)).astype(np.float32).astype(float)
    expected, where = sliding_at_points(rows, window, step)
    tsa, computed = BlockAverager(window=window, step=step, samples_per_rev=7).update(rows)
    np.testing.assert_array_equal(computed, where)
    np.testing.assert_array_equal(tsa, expected)


@pytest.mark.parametrize(("window", "step"), [(4, 5), (4, 7), (16, 17), (3, 100)])
def test_blocks_are_the_sliding_tsa_to_rounding_at_any_step(window: int, step: int) -> None:
    rows = np.random.default_rng(step).normal(3.0, size=(230, 7))
    expected, where = sliding_at_points(rows, window, step)
    tsa, computed = BlockAverager(window=window, step=step, samples_per_rev=7).update(rows)
    np.testing.assert_array_equal(computed, where)
    np.testing.assert_allclose(tsa, expected, rtol=1e-13)
    np.testing.assert_allclose(tsa, direct_tsa(rows, window)[where], rtol=1e-13)


@settings(max_examples=40, deadline=None)
@given(
    window=st.integers(1, 6),
    extra=st.integers(0, 5),
    sizes=st.lists(st.integers(0, 9), min_size=1, max_size=12),
)
def test_blocks_do_not_depend_on_how_the_stream_is_cut(
    window: int, extra: int, sizes: list[int]
) -> None:
    rows = np.random.default_rng(len(sizes)).normal(size=(sum(sizes), 4))
    step = window + extra
    whole, where = BlockAverager(window=window, step=step, samples_per_rev=4).update(rows)
    averager = BlockAverager(window=window, step=step, samples_per_rev=4)
    parts = [averager.update(c) for c in split(rows, sizes)] or [(np.empty((0, 4)), [])]
    np.testing.assert_array_equal(np.vstack([t for t, _ in parts]), whole)
    np.testing.assert_array_equal(np.concatenate([c for _, c in parts]), where)


@pytest.mark.parametrize(("window", "step"), [(4, 4), (4, 6), (1, 2), (16, 16)])
@pytest.mark.parametrize("seen", [0, 1, 3, 4, 5, 9, 16, 30, 33])
def test_following_a_sliding_averager_is_a_block_averager_from_the_start(
    window: int, step: int, seen: int
) -> None:
    rows = np.random.default_rng(seen).normal(size=(seen + 40, 5))
    sliding = SynchronousAverager(window=window, samples_per_rev=5)
    sliding.update(rows[:seen])
    handed = BlockAverager.following(sliding, step=step)
    through = BlockAverager(window=window, step=step, samples_per_rev=5)
    through.update(rows[:seen])
    assert handed.state_dict() == through.state_dict() and handed.seen == seen
    np.testing.assert_array_equal(handed.update(rows[seen:])[0], through.update(rows[seen:])[0])


@pytest.mark.parametrize("cut", range(0, 26))
def test_a_block_state_round_trips_through_json_at_every_revolution(cut: int) -> None:
    rows = np.random.default_rng(cut).normal(size=(40, 6))
    through = BlockAverager(window=4, step=6, samples_per_rev=6)
    expected, _ = through.update(rows)
    first = BlockAverager(window=4, step=6, samples_per_rev=6)
    before, _ = first.update(rows[:cut])
    state = json.loads(json.dumps(first.state_dict()))
    assert (state["sum"] is None) == (first.count == 0)
    restored = BlockAverager.from_state(state)
    assert restored.state_dict() == first.state_dict() and restored.count == first.count
    after, _ = restored.update(rows[cut:])
    np.testing.assert_array_equal(np.vstack([before, after]), expected)
    assert restored.state_dict() == through.state_dict()


def test_the_partial_sum_counts_only_the_revolutions_the_next_window_holds() -> None:
    averager = BlockAverager(window=3, step=5, samples_per_rev=1)
    counts = []
    for _ in range(14):
        averager.update(np.ones((1, 1)))
        counts.append(averager.count)
    # points at 3, 8, 13: windows 1-3, 6-8, 11-13
    assert counts == [1, 2, 0, 0, 0, 1, 2, 0, 0, 0, 1, 2, 0, 0]


def test_a_block_state_holds_no_array_between_windows() -> None:
    averager = BlockAverager(window=16, step=16, samples_per_rev=1200)
    averager.update(np.ones((32, 1200)))
    assert averager.state_dict()["sum"] is None
    averager.update(np.ones((5, 1200)))
    assert averager.state_dict()["sum"]["shape"] == [1200]


def test_a_step_below_the_window_is_refused() -> None:
    with pytest.raises(ValueError, match="windows would overlap"):
        BlockAverager(window=4, step=3, samples_per_rev=2)


def test_a_bad_block_is_refused_by_the_block_averager_and_leaves_it_alone() -> None:
    averager = BlockAverager(window=2, step=2, samples_per_rev=3)
    averager.update(np.ones((1, 3)))
    before = averager.state_dict()
    with pytest.raises(ValueError, match="NaN or infinity"):
        averager.update(np.array([[1.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        averager.update(np.ones((1, 4)))
    assert averager.state_dict() == before


def test_a_bad_block_state_is_refused() -> None:
    averager = BlockAverager(window=2, step=3, samples_per_rev=3)
    averager.update(np.ones((4, 3)))
    state = averager.state_dict()
    with pytest.raises(ValueError, match="lacks key"):
        BlockAverager.from_state({k: v for k, v in state.items() if k != "step"})
    with pytest.raises(ValueError, match="missing with 1 revolutions pending"):
        BlockAverager.from_state({**state, "sum": None})
    with pytest.raises(ValueError, match="present with 0"):
        BlockAverager.from_state({**state, "seen": 5})
    with pytest.raises(ValueError, match="shape"):
        BlockAverager.from_state({**state, "sum": [1.0, 2.0]})
    with pytest.raises(ValueError, match="'seen'"):
        BlockAverager.from_state({**state, "seen": -1})


def _one_at_a_time(window: int, step: int, rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """The reference block averager: each wanted revolution added alone onto the sum."""
    total = np.zeros(rows.shape[1])
    out = []
    for count, row in enumerate(rows, start=1):
        if (window - count) % step < window:
            np.add(total, row, out=total)
        if count >= window and (count - window) % step == 0:
            out.append(total * (1.0 / window))
            total = np.zeros(rows.shape[1])
    return np.array(out).reshape(-1, rows.shape[1])


@pytest.mark.parametrize("seed", range(12))
def test_blocks_add_their_revolutions_one_at_a_time_bit_for_bit(seed: int) -> None:
    # the runs of a block are summed in one call: still in the order of the reference, with
    # the wide magnitudes where any other order rounds differently, and all-(-0.0) samples
    rng = np.random.default_rng(seed)
    window = int(rng.integers(1, 9))
    step = window + int(rng.integers(0, 5))
    p = int(rng.integers(1, 40))
    rows = rng.standard_normal((90, p)) * 10.0 ** rng.integers(-12, 12, (90, 1))
    rows[:, 0] = -0.0
    expected = _one_at_a_time(window, step, rows)
    averager, got, start = BlockAverager(window=window, step=step, samples_per_rev=p), [], 0
    while start < len(rows):
        size = int(rng.integers(1, 2 * step + 2))
        got.append(averager.update(rows[start : start + size])[0])
        start += size
    tsa = np.concatenate(got)
    assert tsa.shape == expected.shape
    np.testing.assert_array_equal(tsa.view(np.int64), expected.view(np.int64))

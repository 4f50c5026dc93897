"""The stream hands over from the sliding TSA to blocks: same values, same decisions, less state."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import StateError
from gearwatch.plugins.gear import SynchronousAverager
from gearwatch.plugins.gear.tsa import computation_points, pack_array
from gearwatch.plugins.gear_detectors import INDICATORS, GearHealthDetector, IndicatorStream
from gearwatch.plugins.gear_detectors.indicators import Fm4Detector

Values = dict[str, NDArray[np.float64]]


class SlidingStream(IndicatorStream):
    """The reference: the stream as it was before blocks, sliding at every step."""

    def _average_blocks(
        self, block: NDArray[np.float64], step: int
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        return self._slide(block, step)


def _stream(kind: type[IndicatorStream] = IndicatorStream, **overrides: Any) -> IndicatorStream:
    params: dict[str, Any] = {"window": 4, "hop": 4, "teeth": None, **overrides}
    return kind(["fm4", "tsa_rms", "tsa_kurtosis"], **params)


def _run(
    stream: IndicatorStream, rows: NDArray[np.float64], learn: int, size: int = 5
) -> tuple[Values, NDArray[np.bool_]]:
    """Learn on ``rows[:learn]`` (hop 1), then monitor the rest, ``size`` rows per update."""
    parts = [stream.update(rows[i : min(i + size, learn)], hop=1) for i in range(0, learn, size)]
    parts += [stream.update(rows[i : i + size]) for i in range(learn, len(rows), size)]
    return _joined(parts)


def _joined(parts: list[tuple[Values, NDArray[np.bool_]]]) -> tuple[Values, NDArray[np.bool_]]:
    names = parts[0][0]
    values = {n: np.concatenate([v[n] for v, _ in parts]) for n in names}
    return values, np.concatenate([c for _, c in parts])


def _rows(count: int, p: int = 64, seed: int = 0) -> NDArray[np.float64]:
    rows = np.random.default_rng(seed).standard_normal((count, p)).astype(np.float32)
    return rows.astype(np.float64)  # as from the wire


def _same(a: Values, b: Values, *, rtol: float = 0.0) -> None:
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=rtol, atol=0.0, err_msg=name)


# -- values --------------------------------------------------------------------------------


@pytest.mark.parametrize(("window", "hop"), [(4, 4), (4, 8), (1, 1), (16, 16)])
def test_blocks_give_the_sliding_values_bit_for_bit_at_a_multiple_of_the_window(
    window: int, hop: int
) -> None:
    rows = _rows(120)
    got, computed = _run(_stream(window=window, hop=hop), rows, learn=30)
    expected, where = _run(_stream(SlidingStream, window=window, hop=hop), rows, learn=30)
    np.testing.assert_array_equal(computed, where)
    _same(got, expected)


@pytest.mark.parametrize(("window", "hop"), [(4, 5), (4, 11), (16, 23)])
def test_blocks_give_the_sliding_values_to_rounding_at_any_hop(window: int, hop: int) -> None:
    rows = _rows(150) + 2.0
    got, computed = _run(_stream(window=window, hop=hop), rows, learn=37)
    expected, where = _run(_stream(SlidingStream, window=window, hop=hop), rows, learn=37)
    np.testing.assert_array_equal(computed, where)
    _same(got, expected, rtol=1e-12)


def test_every_indicator_in_blocks_is_that_of_the_mean_of_its_window() -> None:
    theta = 2 * np.pi * np.arange(1200) / 1200
    rows = np.cos(20 * theta) + 0.3 * np.cos(21 * theta) + 0.2 * _rows(100, p=1200, seed=3)
    stream = IndicatorStream(INDICATORS, window=16, hop=20, teeth=20)
    values, computed = _run(stream, rows, learn=25, size=16)
    points = np.flatnonzero(computed[25:]) + 25
    means = np.stack([rows[c - 15 : c + 1].mean(axis=0) for c in points])  # brute force
    reference = stream.compute(means)
    for i, name in enumerate(INDICATORS):
        np.testing.assert_allclose(values[name][points], reference[:, i], rtol=1e-12)


def test_a_stream_in_blocks_from_the_start_is_the_sliding_one() -> None:
    rows = _rows(50)
    whole, computed = _stream(hop=6).update(rows)
    expected, where = _stream(SlidingStream, hop=6).update(rows)
    np.testing.assert_array_equal(computed, where)
    _same(whole, expected)


@pytest.mark.parametrize("size", [1, 3, 7, 40])
def test_how_the_stream_is_cut_changes_nothing_across_the_hand_over(size: int) -> None:
    rows = _rows(90)
    whole = _run(_stream(hop=6), rows, learn=23, size=90)
    cut = _run(_stream(hop=6), rows, learn=23, size=size)
    np.testing.assert_array_equal(cut[1], whole[1])
    _same(cut[0], whole[0])


# -- the hand-over -------------------------------------------------------------------------


def test_the_stream_hands_over_at_the_first_step_at_or_above_the_window() -> None:
    stream = _stream(hop=4)
    stream.update(_rows(9), hop=1)
    assert not stream.in_blocks and stream.state_dict()["averager"] is not None
    stream.update(_rows(1))
    state = stream.state_dict()
    assert stream.in_blocks and state["averager"] is None and stream.seen == 10


def test_a_stream_in_blocks_does_not_slide_again() -> None:
    stream = _stream(hop=4)
    stream.update(_rows(9), hop=1)
    stream.update(_rows(3))
    before = stream.state_dict()
    for step in (1, 5):
        with pytest.raises(ValueError, match="keeps no ring"):
            stream.update(_rows(2), hop=step)
    assert stream.state_dict() == before


def test_a_refused_block_at_the_hand_over_leaves_the_stream_sliding() -> None:
    stream = _stream(hop=4)
    stream.update(_rows(9), hop=1)
    before = stream.state_dict()
    bad = _rows(2)
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        stream.update(bad)
    assert not stream.in_blocks and stream.state_dict() == before


def test_a_smaller_hop_than_the_window_keeps_sliding() -> None:
    stream = _stream(hop=3)
    stream.update(_rows(20))
    assert not stream.in_blocks


# -- state ---------------------------------------------------------------------------------


def _interrupted(cut: int, rows: NDArray[np.float64], learn: int) -> Iterator[Any]:
    """Run the schedule, saving and restoring the stream (through JSON) after ``cut`` rows."""
    stream = _stream(hop=6)
    yield _run(stream, rows[:cut], learn=min(cut, learn)) if cut else None
    restored = _stream(hop=6)
    restored.restore(json.loads(json.dumps(stream.state_dict())))
    assert restored.state_dict() == stream.state_dict()
    assert restored.evidence() is None or _evidence_equal(restored, stream)
    rest = rows[cut:]
    yield _run(restored, rest, learn=max(learn - cut, 0)) if len(rest) else None
    yield restored


def _evidence_equal(a: IndicatorStream, b: IndicatorStream) -> bool:
    ea, eb = a.evidence(), b.evidence()
    assert ea is not None and eb is not None
    np.testing.assert_array_equal(ea["tsa"], eb["tsa"])
    return bool(ea["revolutions_averaged"] == eb["revolutions_averaged"])


@pytest.mark.parametrize("cut", range(0, 61, 1))
def test_a_restored_stream_continues_exactly_from_any_revolution(cut: int) -> None:
    # learning ends at 23: cuts before it are mid-learning, 23 is at the hand-over
    # (the state still slides), later ones are in blocks, mid-window or between windows
    rows = _rows(60)
    through = _stream(hop=6)
    values, computed = _run(through, rows, learn=23)
    before, after, restored = _interrupted(cut, rows, learn=23)
    parts = [p for p in (before, after) if p is not None]
    got, where = _joined(parts)
    np.testing.assert_array_equal(where, computed)
    _same(got, values)
    assert restored.state_dict() == through.state_dict()


def test_a_state_from_before_blocks_restores_and_hands_over_at_the_next_update() -> None:
    rows = _rows(60)
    through = _stream(hop=4)
    expected, _ = _run(through, rows, learn=30)
    old = _stream(hop=4)
    _run(old, rows[:30], learn=30)
    legacy = {k: v for k, v in old.state_dict().items() if k != "block"}
    assert set(legacy) == {"averager", "last"}  # what the stream saved before blocks
    restored = _stream(hop=4)
    restored.restore(json.loads(json.dumps(legacy)))
    got, _ = _run(restored, rows[30:], learn=0)
    assert restored.in_blocks
    _same({n: v[30:] for n, v in expected.items()}, got)
    assert restored.state_dict() == through.state_dict()


def test_a_state_in_blocks_holds_at_most_a_partial_sum() -> None:
    # 1,200 samples: at a point the state holds no array at all (it held the evidence TSA,
    # 12.8 kB, before); mid-window the partial sum alone, as float64 (a sum of float32
    # revolutions is not float32)
    stream = IndicatorStream(["fm4"], window=16, hop=16, teeth=None)
    stream.update(_rows(40, p=1200), hop=1)
    stream.update(_rows(24, p=1200))  # 64: a point, the partial sum is empty
    text = json.dumps(stream.state_dict())
    assert len(text) < 400 and stream.state_dict()["block"] == {
        "averager": {"window": 16, "step": 16, "samples_per_rev": 1200, "seen": 64, "sum": None}
    }
    stream.update(_rows(5, p=1200))  # mid-window
    assert stream.state_dict()["block"]["averager"]["sum"]["dtype"] == "<f8"
    assert len(json.dumps(stream.state_dict())) < 13_400


def _legacy(stream: IndicatorStream) -> dict[str, Any]:
    """``stream``'s state as saved before the evidence TSA was left out of it (through JSON)."""
    state = json.loads(json.dumps(stream.state_dict()))
    evidence = stream.evidence()
    assert state["block"] is not None and evidence is not None
    state["block"]["tsa"] = pack_array(np.asarray(evidence["tsa"]))
    state["block"]["tsa_revolutions"] = evidence["revolutions_averaged"]
    return state


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: s["block"].update(tsa_revolutions=0), "tsa_revolutions"),
        (lambda s: s["block"].pop("tsa_revolutions"), "tsa_revolutions"),
        (lambda s: s["block"].update(tsa=[1.0, 2.0]), "evidence TSA"),
        (lambda s: s["block"]["averager"].update(window=3), "window 3, configured 4"),
        (lambda s: s["block"].pop("averager"), "incomplete"),
        (lambda s: s["block"]["averager"].update(step=2), "incomplete"),
    ],
)
def test_a_bad_state_in_blocks_is_refused(
    change: Callable[[dict[str, Any]], object], message: str
) -> None:
    stream = _stream(hop=4)
    stream.update(_rows(10))
    state = _legacy(stream)
    change(state)
    with pytest.raises(StateError, match=message):
        _stream(hop=4).restore(state)


# -- evidence ------------------------------------------------------------------------------


def test_the_evidence_in_blocks_is_the_tsa_of_the_last_point() -> None:
    rows = _rows(50)
    stream = _stream(hop=6)
    _run(stream, rows, learn=20)
    last = int(np.flatnonzero(computation_points(1, 50, window=4, step=6))[-1])  # 0-based
    sliding = SynchronousAverager(window=4, samples_per_rev=64).update(rows[: last + 1])[-1]
    evidence = stream.evidence()
    assert evidence is not None and evidence["revolutions_averaged"] == 4
    np.testing.assert_array_equal(evidence["tsa"], sliding)
    assert evidence["indicators"] == stream.last_values()


def test_until_its_first_point_the_evidence_is_the_tsa_it_was_handed_over_with() -> None:
    rows = _rows(12)
    stream = _stream(hop=8)
    stream.update(rows[:2], hop=1)
    stream.update(rows[2:5])  # the first point is revolution 4: the window was not full before
    evidence = stream.evidence()
    assert evidence is not None and evidence["revolutions_averaged"] == 4
    np.testing.assert_array_equal(evidence["tsa"], rows[:4].mean(axis=0))
    young = _stream(hop=8)
    young.update(rows[:2], hop=1)
    young.update(rows[2:3])
    evidence = young.evidence()
    assert evidence is not None and evidence["revolutions_averaged"] == 2
    assert _stream(hop=8).evidence() is None


@pytest.mark.parametrize("seed", range(4))
def test_a_restored_stream_in_blocks_has_evidence_again_from_its_next_point(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = _rows(60, seed=seed)
    cut = int(rng.integers(25, 50))  # in blocks (learning ends at 20), anywhere in a window
    stream = _stream(hop=6)
    _run(stream, rows[:cut], learn=20)
    restored = _stream(hop=6)
    restored.restore(json.loads(json.dumps(stream.state_dict())))
    assert stream.evidence() is not None and restored.evidence() is None
    points = np.flatnonzero(computation_points(cut + 1, 60 - cut, window=4, step=6))
    upto = cut + int(points[0])  # rows before the next point: still none
    for s in (stream, restored):
        s.update(rows[cut:upto])
    assert restored.evidence() is None
    for s in (stream, restored):
        s.update(rows[upto:])
    assert _evidence_equal(restored, stream)


def test_a_state_saved_with_the_evidence_tsa_restores_it() -> None:
    stream = _stream(hop=6)
    _run(stream, _rows(37), learn=20)
    restored = _stream(hop=6)
    restored.restore(_legacy(stream))
    assert _evidence_equal(restored, stream)
    assert restored.state_dict() == stream.state_dict()  # and saves it no more


# -- detectors: the same decisions ---------------------------------------------------------


def _simulated(count: int, day: float, seed: int) -> NDArray[np.float64]:
    return GearboxSimulator(GearboxModel(), seed=seed).revolutions(count, day)


@pytest.mark.parametrize(
    "make",
    [lambda: GearHealthDetector(teeth=20), lambda: Fm4Detector(teeth=20)],
    ids=["gear_health", "fm4"],
)
def test_detectors_decide_as_with_the_sliding_tsa(
    make: Callable[[], Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    learn, fault = _simulated(120, 1.0, seed=0), _simulated(200, 12.0, seed=3)

    def results() -> tuple[NDArray[np.float64], NDArray[np.int8]]:
        detector = make()
        detector.learn(learn)
        detector.finish_learning()
        out = [detector.score(fault[i : i + 16]) for i in range(0, len(fault), 16)]
        return np.concatenate([r.score for r in out]), np.concatenate([r.cdd for r in out])

    score, cdd = results()
    with monkeypatch.context() as patch:
        patch.setattr(IndicatorStream, "_average_blocks", SlidingStream._average_blocks)
        sliding_score, sliding_cdd = results()
    np.testing.assert_array_equal(cdd, sliding_cdd)
    np.testing.assert_allclose(score, sliding_score, rtol=1e-12)
    assert cdd.any()  # the fault is found, so the decisions compared are not all "healthy"

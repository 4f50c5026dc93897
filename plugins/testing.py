"""The conformance kit: checks that any detector, ours or a third party's, must pass.

Run it in a plugin's own CI::

    from gearwatch.plugins.testing import check_detector

    def test_my_detector_conforms():
        check_detector(lambda: MyDetector(window=8))

or, to see each check as its own test::

    import pytest
    from gearwatch.plugins.testing import CHECKS

    @pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
    def test_conformance(check):
        check(lambda: MyDetector(window=8))

Each check builds fresh detectors from the factory, feeds them synthetic
gear-like revolutions (mesh harmonics plus noise, deterministic), and raises
`AssertionError` with a message saying what the pipeline relies on and was
not honoured.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np

from gearwatch.plugins.detector import Detector, DetectorResults, Phase, StateError

__all__ = ["CHECKS", "check_detector", "synthetic_revolutions"]

Factory = Callable[[], Detector]

SAMPLES_PER_REV = 256
LEARN = 40


def synthetic_revolutions(
    count: int, *, samples_per_rev: int = SAMPLES_PER_REV, seed: int = 0, impact: float = 0.0
) -> np.ndarray:
    """Healthy-looking revolutions: two mesh harmonics, noise, optional impacts.

    ``impact`` adds a once-per-revolution decaying burst, a crude tooth fault.
    """
    rng = np.random.default_rng(seed)
    theta = np.arange(count * samples_per_rev) / samples_per_rev
    signal = np.cos(2 * np.pi * 16 * theta) + 0.4 * np.cos(2 * np.pi * 32 * theta + 0.3)
    block = signal.reshape(count, samples_per_rev) + 0.2 * rng.standard_normal(
        (count, samples_per_rev)
    )
    if impact:
        k = np.arange(24)
        block[:, 10:34] += impact * np.exp(-k / 5.0) * np.sin(2 * np.pi * k / 4.0)
    return block


def _learned(factory: Factory) -> tuple[Detector, DetectorResults]:
    detector = factory()
    detector.learn(synthetic_revolutions(LEARN // 2, seed=1))
    detector.learn(synthetic_revolutions(LEARN - LEARN // 2, seed=2))
    return detector, detector.finish_learning()


def _check_results(results: DetectorResults, count: int, phase: Phase, what: str) -> None:
    assert len(results) == count, f"{what}: {len(results)} results for {count} revolutions"
    assert results.phase is phase, f"{what}: phase {results.phase}, expected {phase}"
    assert results.cdd.shape == (count,), f"{what}: cdd has shape {results.cdd.shape}"
    assert set(np.unique(results.cdd)) <= {0, 1}, f"{what}: cdd holds values other than 0/1"
    for name, values in results.extras.items():
        assert values.shape == (count,), f"{what}: extra {name!r} has shape {values.shape}"


def check_phases(factory: Factory) -> None:
    """Learning first, then monitoring; scoring before learning ends is refused."""
    detector = factory()
    assert detector.phase is Phase.LEARNING, "a new detector must be LEARNING"
    try:
        detector.score(synthetic_revolutions(2))
    except RuntimeError:
        pass
    else:
        raise AssertionError("score() before finish_learning() must raise RuntimeError")
    detector, learned = _learned(factory)
    assert detector.phase is Phase.MONITORING, "after finish_learning() the phase is MONITORING"
    _check_results(learned, LEARN, Phase.LEARNING, "finish_learning()")
    assert math.isfinite(learned.threshold), "finish_learning() must give a finite threshold"
    assert not learned.cdd.any(), "learning revolutions must not be flagged"


def check_scores(factory: Factory) -> None:
    """Monitoring scores are finite, decide C_dd = (score >= threshold), one per revolution."""
    detector, _ = _learned(factory)
    for count in (1, 7):
        results = detector.score(synthetic_revolutions(count, seed=10 + count))
        _check_results(results, count, Phase.MONITORING, "score()")
        assert np.isfinite(results.score).all(), "monitoring scores must be finite"
        expected = (results.score >= results.threshold).astype(np.int8)
        assert np.array_equal(results.cdd, expected), "cdd must be score >= threshold"


def check_detects_impacts(factory: Factory) -> None:
    """Strong once-per-revolution impacts raise the score above the healthy one."""
    detector, _ = _learned(factory)
    healthy = detector.score(synthetic_revolutions(10, seed=20)).score.mean()
    faulty = detector.score(synthetic_revolutions(10, seed=21, impact=6.0)).score.mean()
    assert faulty > healthy, f"impacts did not raise the score ({faulty:.4g} <= {healthy:.4g})"


def check_block_independence(factory: Factory) -> None:
    """Scoring a block at once or row by row gives the same results."""
    whole, _ = _learned(factory)
    rows, _ = _learned(factory)
    block = synthetic_revolutions(6, seed=30)
    at_once = whole.score(block).score
    one_by_one = np.concatenate([rows.score(block[i : i + 1]).score for i in range(6)])
    np.testing.assert_allclose(
        one_by_one, at_once, rtol=1e-9, atol=1e-12, err_msg="block size changed the scores"
    )


def check_input_untouched_and_validated(factory: Factory) -> None:
    """Blocks are not modified; a block of another row length raises ValueError."""
    detector = factory()
    block = synthetic_revolutions(LEARN)
    copy = block.copy()
    detector.learn(block)
    assert np.array_equal(block, copy), "learn() modified its input"
    detector.finish_learning()
    probe = synthetic_revolutions(3, seed=40)
    probe_copy = probe.copy()
    detector.score(probe)
    assert np.array_equal(probe, probe_copy), "score() modified its input"
    try:
        detector.score(synthetic_revolutions(2, samples_per_rev=SAMPLES_PER_REV + 1))
    except ValueError:
        return
    raise AssertionError("a revolution of another length must raise ValueError")


def check_state_round_trip(factory: Factory) -> None:
    """A saved state is strict JSON (no NaN) with a version; a restore continues identically.

    Checked both mid-learning and while monitoring: a restart never re-learns
    and never changes a result.
    """
    original = factory()
    original.learn(synthetic_revolutions(LEARN // 2, seed=1))
    state = json.loads(json.dumps(original.save_state(), allow_nan=False))
    assert isinstance(state.get("version"), int), "state needs an integer 'version'"
    restored = factory()
    restored.restore_state(state)
    rest = synthetic_revolutions(LEARN - LEARN // 2, seed=2)
    original.learn(rest)
    restored.learn(rest)
    a, b = original.finish_learning(), restored.finish_learning()
    np.testing.assert_allclose(b.score, a.score, err_msg="learning did not survive a restore")
    original.score(synthetic_revolutions(5, seed=3))
    state = json.loads(json.dumps(original.save_state(), allow_nan=False))
    restored = factory()
    restored.restore_state(state)
    assert restored.phase is Phase.MONITORING, "a restored monitoring detector must monitor"
    probe = synthetic_revolutions(4, seed=4)
    np.testing.assert_allclose(
        restored.score(probe).score,
        original.score(probe).score,
        err_msg="a restored detector scores differently",
    )


def check_bad_state_refused(factory: Factory) -> None:
    """A state of another version or kind raises StateError, not something obscure."""
    detector, _ = _learned(factory)
    state = detector.save_state()
    for bad in ({**state, "version": -1}, {}, {"version": state.get("version")}):
        try:
            factory().restore_state(bad)
        except StateError:
            continue
        raise AssertionError(f"restore_state({sorted(bad)!r}) must raise StateError")


CHECKS: tuple[Callable[[Factory], None], ...] = (
    check_phases,
    check_scores,
    check_detects_impacts,
    check_block_independence,
    check_input_untouched_and_validated,
    check_state_round_trip,
    check_bad_state_refused,
)


def check_detector(factory: Factory) -> None:
    """Run every conformance check against detectors built by ``factory``."""
    assert isinstance(factory(), Detector), "the factory must return a Detector"
    for check in CHECKS:
        check(factory)

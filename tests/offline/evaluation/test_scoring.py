"""The evaluation's definitions on hand-made sequences: sustained alarm, RMS doubling, rates.

And how each threshold policy's decisions are recomputed at another setting.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gearwatch.offline.evaluation.runner import Trace
from gearwatch.offline.evaluation.scoring import (
    FalseAlarms,
    auc,
    decisions,
    decisions_at_pfa,
    derived_fm,
    false_alarms,
    first_sustained_alarm,
    flagged_fractions,
    record_flagged,
    refit,
    rms_doubling,
)

NAN = float("nan")


def _f(*values: float) -> np.ndarray:
    return np.array(values, dtype=np.float64)


def _flags(*values: int) -> np.ndarray:
    return np.array(values, dtype=np.int8)


# -- flagged fraction ----------------------------------------------------------------------


def test_flagged_fraction_is_nan_for_a_record_without_monitored_revolutions() -> None:
    fractions = flagged_fractions([_flags(), _flags(1, 0), _flags(0, 0, 0, 1)])
    assert np.isnan(fractions[0])
    assert fractions[1:].tolist() == [0.5, 0.25]


# -- first sustained alarm -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("fractions", "expected"),
    [
        (_f(0.5, 0.5, 0.5), 0),  # exactly half counts
        (_f(0.49, 0.5, 0.5, 0.5), 1),  # just under half does not
        (_f(1.0, 1.0, 0.0, 1.0, 1.0, 1.0), 3),  # two in a row are not an alarm
        (_f(0.0, 1.0, 1.0), None),  # a run cut off by the end is not confirmed
        (_f(1.0, 0.0, 1.0, 0.0, 1.0, 0.0), None),  # every other record: never three in a row
        (_f(NAN, NAN, 0.6, 0.7, 0.8), 2),  # learning records (NaN) precede monitoring
        (_f(0.6, NAN, 0.7, NAN, 0.8), 0),  # a record without evidence neither breaks nor counts
        (_f(), None),
    ],
)
def test_first_sustained_alarm(fractions: np.ndarray, expected: int | None) -> None:
    assert first_sustained_alarm(fractions) == expected


def test_sustained_alarm_run_and_level_are_parameters() -> None:
    fractions = _f(0.3, 0.9, 0.3, 0.3)
    assert first_sustained_alarm(fractions, run=1) == 1
    assert first_sustained_alarm(fractions, run=2, level=0.3) == 0
    assert first_sustained_alarm(fractions, run=4, level=0.3) == 0


@pytest.mark.parametrize(("run", "level"), [(0, 0.5), (3, 0.0), (3, 1.5)])
def test_sustained_alarm_rejects_bad_parameters(run: int, level: float) -> None:
    with pytest.raises(ValueError):
        first_sustained_alarm(_f(1.0), run=run, level=level)


def test_sustained_alarm_agrees_with_a_brute_force_definition() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        fractions = rng.choice(_f(NAN, 0.0, 0.5, 1.0), size=rng.integers(0, 12))
        defined = [i for i, f in enumerate(fractions) if np.isfinite(f)]
        expected = next(
            (
                defined[k]
                for k in range(len(defined) - 2)
                if all(fractions[defined[k + j]] >= 0.5 for j in range(3))
            ),
            None,
        )
        assert first_sustained_alarm(fractions) == expected


# -- RMS doubling --------------------------------------------------------------------------


def test_rms_doubling_is_against_the_median_of_the_learning_records() -> None:
    # learning records 1.0, 1.0, 4.0 (a run-in spike): median 1.0, not mean 2.0
    rms = _f(1.0, 1.0, 4.0, 1.5, 1.99, 2.0, 3.0)
    assert rms_doubling(rms, learning_records=3) == 5  # exactly twice counts


def test_a_loud_learning_record_is_not_the_doubling() -> None:
    assert rms_doubling(_f(1.0, 3.0, 1.0, 1.1), learning_records=3) is None


def test_rms_doubling_factor_is_a_parameter() -> None:
    assert rms_doubling(_f(1.0, 1.0, 1.6), learning_records=2, factor=1.5) == 2


@pytest.mark.parametrize("learning", [0, 4])
def test_rms_doubling_needs_learning_records_inside_the_data(learning: int) -> None:
    with pytest.raises(ValueError):
        rms_doubling(_f(1.0, 1.0, 1.0), learning_records=learning)


# -- false alarms --------------------------------------------------------------------------


def test_false_alarm_arithmetic_per_revolution_and_per_day() -> None:
    quiet = np.zeros(50, np.int8)
    half = np.concatenate([np.ones(25, np.int8), np.zeros(25, np.int8)])
    almost = np.concatenate([np.ones(24, np.int8), np.zeros(26, np.int8)])
    counts = false_alarms([quiet, half, almost, _flags(1, 1, 1)])
    assert counts == FalseAlarms(flagged=52, revolutions=153, day_alarms=1, days=3)
    assert counts.per_revolution == pytest.approx(52 / 153)
    assert counts.flagged_per_day == pytest.approx(50 * 52 / 153)


def test_days_are_cut_across_record_boundaries() -> None:
    # records of 2 revolutions (FEMTO): 25 records make one 50-revolution day
    records = [_flags(1, 1)] * 13 + [_flags(0, 0)] * 12 + [_flags(1, 0)] * 25
    counts = false_alarms(records)
    assert (counts.days, counts.day_alarms, counts.flagged) == (2, 2, 51)


def test_a_day_length_other_than_fifty() -> None:
    counts = false_alarms([_flags(1, 0, 0, 0, 1, 1, 0)], revolutions_per_day=3)
    assert (counts.days, counts.day_alarms) == (2, 1)


def test_an_empty_stretch_has_no_rate() -> None:
    counts = false_alarms([])
    assert counts == FalseAlarms(0, 0, 0, 0)
    assert counts.per_revolution is None
    assert counts.flagged_per_day is None


def test_pooled_stretches_add_their_counts() -> None:
    a = false_alarms([np.ones(50, np.int8)])
    b = false_alarms([np.zeros(100, np.int8)])
    pooled = a + b
    assert pooled == FalseAlarms(flagged=50, revolutions=150, day_alarms=1, days=3)
    assert pooled.per_revolution == pytest.approx(1 / 3)


def test_false_alarms_rejects_a_bad_day_length() -> None:
    with pytest.raises(ValueError):
        false_alarms([_flags(1)], revolutions_per_day=0)


# -- AUC ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("negative", "positive", "expected"),
    [
        (_f(1, 2, 3), _f(4, 5), 1.0),
        (_f(4, 5), _f(1, 2, 3), 0.0),
        (_f(1, 1), _f(1, 1, 1), 0.5),
        (_f(1, 2), _f(2, 3), 0.875),
        (_f(1, NAN, 2), _f(2, 3, np.inf), 0.875),
    ],
)
def test_auc(negative: np.ndarray, positive: np.ndarray, expected: float) -> None:
    assert auc(negative, positive) == pytest.approx(expected)


def test_auc_agrees_with_counting_pairs() -> None:
    rng = np.random.default_rng(0)
    neg, pos = rng.integers(0, 6, 40).astype(float), rng.integers(1, 7, 30).astype(float)
    pairs = list(itertools.product(neg, pos))
    expected = sum(1.0 if p > n else 0.5 if p == n else 0.0 for n, p in pairs) / len(pairs)
    assert auc(neg, pos) == pytest.approx(expected)


def test_auc_needs_both_classes() -> None:
    with pytest.raises(ValueError):
        auc(_f(), _f(1.0))


# -- per record, and the policies ------------------------------------------------------------


def test_a_record_is_flagged_from_half_its_revolutions() -> None:
    assert record_flagged(_f(0.49, 0.5, 1.0, NAN)).tolist()[:3] == [0.0, 1.0, 1.0]
    assert np.isnan(record_flagged(_f(NAN))[0])


def _trace(policy: dict[str, object]) -> Trace:
    learning = np.array([1.0, 2.0, 3.0, NAN])  # NaN: a pending revolution, ignored
    scores = (_f(), _f(4.4, 4.5, 9.0))
    return Trace("d", learning, 4.5, scores, (_flags(), _flags(0, 1, 1)), policy)


def test_decisions_at_another_fm_follow_max_times_fm() -> None:
    trace = _trace({"policy": "max_mean", "fm": None})
    assert [d.tolist() for d in decisions(trace, None)] == [[], [0, 1, 1]]
    assert [d.tolist() for d in decisions(trace, 2.0)] == [[], [0, 0, 1]]  # S_d = 3 · 2
    assert [d.tolist() for d in decisions(trace, 1.0, [1])] == [[1, 1, 1]]
    assert derived_fm(trace) == pytest.approx(1.5)


def test_a_detector_under_the_false_alarm_policy_is_never_given_an_fm() -> None:
    trace = _trace({"policy": "false_alarm", "pfa": 1e-3, "distribution": "empirical"})
    assert [d.tolist() for d in decisions(trace, None)] == [[], [0, 1, 1]]  # its own
    for call in (lambda: decisions(trace, 1.21), lambda: derived_fm(trace)):
        with pytest.raises(ValueError, match="no f_m"):
            call()
    # empirical at pfa 0.25 with 3 scores: the k = ⌈4 · 0.75⌉ = 3rd smallest, 3.0
    assert refit(trace, pfa=0.25).threshold_ == 3.0
    assert [d.tolist() for d in decisions_at_pfa(trace, 0.25)] == [[], [1, 1, 1]]
    with pytest.raises(ValueError, match="no pfa"):
        decisions_at_pfa(_trace({"policy": "max_mean", "fm": None}), 0.25)

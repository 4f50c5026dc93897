"""Per-detector rates, the scorecard's rules and the gain response, on hand-made case results."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.framing import Framing
from gearwatch.offline.evaluation.datasets import (
    SIM_DRIFT_GROUPS,
    SIM_SPALL_GROUP,
    SIM_TWIN_GROUP,
    Case,
    Condition,
    Record,
)
from gearwatch.offline.evaluation.metrics import (
    Count,
    Scorecard,
    detector_summaries,
    flagged_before_doubling,
    gain_response,
    level_tracking,
    scorecard,
)
from gearwatch.offline.evaluation.runner import MAX_MEAN, CaseResult, Trace

H, F, L = Condition.HEALTHY, Condition.FAULTY, Condition.LIFE


def _trace(name: str, cdd: Sequence[Sequence[int]], scores: Sequence[Sequence[float]]) -> Trace:
    return Trace(
        detector=name,
        learning_scores=np.ones(5),
        threshold=2.0,
        scores=tuple(np.asarray(s, dtype=np.float64) for s in scores),
        cdd=tuple(np.asarray(c, dtype=np.int8) for c in cdd),
        policy=MAX_MEAN,
    )


def _result(
    conditions: Sequence[Condition],
    traces: dict[str, tuple[Sequence[Sequence[int]], Sequence[Sequence[float]]]],
    *,
    rms: Sequence[float] | None = None,
    learning_records: int = 1,
    group: str = "",
    name: str = "case",
) -> CaseResult:
    framing = Framing(samples_per_rev=8)
    records = tuple(
        Record(f"day {k + 1:02d}", Path(f"r{k}.npy"), framing, c) for k, c in enumerate(conditions)
    )
    return CaseResult(
        case=Case(name, records, 4, (), group=group),
        rms=np.asarray(rms if rms is not None else [1.0] * len(conditions), dtype=np.float64),
        revolutions=np.full(len(conditions), 4, dtype=np.int64),
        learning_records=learning_records,
        traces={n: _trace(n, c, s) for n, (c, s) in traces.items()},
        seconds=0.0,
    )


def _flags(*records: str) -> list[list[int]]:
    """Records as strings of 0/1 (``""`` or ``x``: a learning record, none monitored)."""
    return [[int(c) for c in r.replace("x", "")] for r in records]


def _scores(flags: list[list[int]]) -> list[list[float]]:
    return [[1.0 + 2.0 * f for f in record] for record in flags]


def test_rates_per_revolution_and_per_record_and_auc() -> None:
    flags = _flags("", "0010", "1110", "0000")
    result = _result([H, H, F, F], {"d": (flags, _scores(flags))})
    (s,) = detector_summaries([result]).values()
    assert (s.faulty_revolutions, s.healthy_revolutions) == (Count(3, 8), Count(1, 4))
    assert (s.faulty_records, s.healthy_records) == (Count(1, 2), Count(0, 1))
    # faulty scores: three 3.0 and five 1.0; healthy: one 3.0 and three 1.0
    expected = (3 * (3 + 0.5) + 5 * (3 * 0.5)) / 32  # ties count half
    assert s.aucs().tolist() == [pytest.approx(expected)]
    (outcome,) = s.cases
    assert (outcome.alarm, outcome.reference, outcome.delay) == (None, 2, None)


def test_cases_pool_counts_and_keep_one_auc_each() -> None:
    flags = _flags("", "0000", "1111", "1111", "1111")
    one = _result([H, H, F, F, F], {"d": (flags, _scores(flags))})
    two = _result([H, H, F, F, F], {"d": (flags, _scores(flags))}, name="other")
    s = detector_summaries([one, two])["d"]
    assert s.faulty_revolutions == Count(24, 24)
    assert s.aucs().tolist() == [1.0, 1.0]
    assert [c.delay for c in s.cases] == [0, 0]


def test_a_run_to_failure_is_faulty_from_its_rms_doubling() -> None:
    flags = _flags("", "0000", "1000", "1111", "1111")
    result = _result([L] * 5, {"d": (flags, _scores(flags))}, rms=[1.0, 1.1, 1.5, 2.2, 3.0])
    s = detector_summaries([result])["d"]
    assert s.healthy_revolutions == Count(1, 8)  # records 1 and 2, before the doubling
    assert s.faulty_records == Count(2, 2)
    assert s.cases[0].reference == 3
    assert flagged_before_doubling(result, "d") == pytest.approx(1 / 8)


def test_a_score_that_is_the_power_tracks_the_level() -> None:
    rms = np.array([1.0, 1.0, 1.3, 2.0, 4.0])
    scores = [[r * r] * 4 for r in rms]
    result = _result([L] * 5, {"d": ([[0] * 4] * 5, scores)}, rms=list(rms))
    slope, rho = level_tracking(result, "d")
    assert slope == pytest.approx(1.0) and rho == pytest.approx(1.0)
    flat = _result([L] * 5, {"d": ([[0] * 4] * 5, [[-1.0] * 4] * 5)}, rms=list(rms))
    assert np.isnan(level_tracking(flat, "d")[1])  # no logarithm of a negative score


def test_gain_response_is_the_ratio_of_the_last_records() -> None:
    steady = _result([H, H], {"d": ([[0], [0]], [[1.0], [2.0]])})
    moved = _result([H, H], {"d": ([[0], [0]], [[1.0], [2.08]])})
    assert gain_response([steady], [moved], "d") == pytest.approx(1.04)


# -- the scorecard -------------------------------------------------------------------------


def _spall(detector: str, reference: str) -> dict[str, tuple[list[list[int]], list[list[float]]]]:
    """A spall run (onset at record 3) where two detectors flag as the strings say."""
    out = {}
    for name, days in (("d", detector), ("rms", reference), ("kurtosis", reference)):
        flags = _flags(*days.split())
        out[name] = (flags, _scores(flags))
    return out


def _simulated(detector: str, reference: str, twin: str = "") -> list[CaseResult]:
    conditions = [H, H, H, F, F, F, F]
    runs = [_result(conditions, _spall(detector, reference), group=SIM_SPALL_GROUP)]
    healthy = twin or "x 0000 0000 0000 0000 0000 0000"
    for group in (SIM_TWIN_GROUP, *SIM_DRIFT_GROUPS):
        runs.append(_result([H] * 7, _spall(healthy, healthy), group=group))
    return runs


def _card(runs: list[CaseResult], name: str = "d") -> Scorecard:
    (card,) = [c for c in scorecard({"simulated": runs}) if c.detector == name]
    return card


def test_an_alarm_on_the_onset_day_before_the_references_meets_the_aim() -> None:
    card = _card(_simulated("x 0000 0000 1111 1111 1111 1111", "x 0000 0000 0000 1111 1111 1111"))
    assert card.early_simulated.met is True
    assert card.healthy.met is True and card.drift.met is True


def test_an_alarm_after_the_references_misses_it() -> None:
    card = _card(_simulated("x 0000 0000 0000 0000 1111 1111", "x 0000 0000 1111 1111 1111 1111"))
    assert card.early_simulated.met is False
    assert card.early_simulated.text == "0/1 seeds"


def test_a_sustained_alarm_before_the_onset_is_not_an_early_detection() -> None:
    card = _card(_simulated("x 0000 1111 1111 1111 1111 1111", "x 0000 0000 0000 1111 1111 1111"))
    assert card.early_simulated.met is False


def test_one_percent_of_healthy_revolutions_misses_the_healthy_aim() -> None:
    # 1 flagged of 24 on every twin: ≥ 1 %, though no day alarms
    twin = "x 1000 0000 0000 0000 0000 0000"
    card = _card(_simulated("x 0000 0000 1111 1111 1111 1111", "x 0 0 0 0 0 0", twin))
    assert card.healthy.met is False
    assert card.drift.met is True  # one flagged revolution is no sustained alarm
    assert not card.met


def test_a_sustained_alarm_on_a_drifting_twin_misses_the_drift_aim() -> None:
    twin = "x 0000 1111 1111 1111 0000 0000"
    card = _card(_simulated("x 0000 0000 1111 1111 1111 1111", "x 0 0 0 0 0 0", twin))
    assert card.drift.met is False
    assert card.drift.text == "2/2 runs alarm"


def test_on_femto_an_alarm_flagging_most_of_the_life_is_not_a_detection() -> None:
    rms = [1.0, 1.0, 1.0, 1.0, 1.0, 2.5, 3.0, 3.0]
    days = {
        "d": "x 1111 1111 1111 1111 1111 1111 1111",  # alarms first, but flags everything
        "e": "x 0000 0000 0000 1111 1111 1111 1111",  # alarms before the doubling, quietly
        "rms": "x 0000 0000 0000 0000 1111 1111 1111",
        "kurtosis": "x 0000 0000 0000 0000 0000 1111 1111",
    }
    traces = {n: (_flags(*d.split()), _scores(_flags(*d.split()))) for n, d in days.items()}
    life = _result([L] * 8, traces, rms=rms)
    cards = {c.detector: c for c in scorecard({"femto": [life]})}
    assert cards["d"].early_femto.met is False
    assert cards["e"].early_femto.met is True
    assert cards["d"].early_simulated.met is None  # not run
    assert cards["e"].met  # the only measurable aim is met

"""Per-detector figures over a data set, and the scorecard against the issue's aims.

`detector_summaries` gives, for every detector of a set of cases, the rates
that answer "does it find the fault, and at what cost": detection and false
alarms per revolution and per record, the AUC of each case, and each case's
first sustained alarm against its reference (the first faulty record, or the
RMS-doubling record of a run to failure). Counts are pooled over the cases
(revolutions with revolutions, records with records); AUCs stay per case,
since scores learned on different recordings are on different scales.

`scorecard` holds every detector to the aims the evaluation was asked to
judge (issue #10, item 8), each a fixed rule written down before the numbers
were seen; `level_tracking` says whether a score is, in effect, the signal's
power.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gearwatch.offline.evaluation.datasets import DETECTORS, SIM_DRIFT_GROUPS, SIM_SPALL_GROUP
from gearwatch.offline.evaluation.runner import CaseResult
from gearwatch.offline.evaluation.scoring import (
    ALARM_FRACTION,
    auc,
    flagged_fractions,
    record_flagged,
)
from gearwatch.offline.evaluation.summaries import (
    FalseAlarmRow,
    false_alarm_rows,
    faulty_records,
    first_alarm,
    healthy_records,
    healthy_stretches,
    labelled,
    life_summary,
    separability,
)

__all__ = [
    "AIM_HEALTHY_RATE",
    "QUIET",
    "REFERENCES",
    "STRONG",
    "Aim",
    "CaseOutcome",
    "Count",
    "DetectorSummary",
    "Scorecard",
    "detector_order",
    "detector_summaries",
    "flagged_before_doubling",
    "gain_response",
    "level_tracking",
    "scorecard",
]

AIM_HEALTHY_RATE = 0.01
"""The aim for healthy running: under 1 % of healthy revolutions flagged."""
REFERENCES = ("rms", "kurtosis")
"""The detectors a good one must alarm no later than (the issue's "RMS or kurtosis")."""
QUIET = 0.9
"""An alarm at an RMS below this share of the early level is raised on a quieter bearing:
a change from the learning period, not a growing fault (a wearing bearing gets louder)."""


@dataclass(frozen=True)
class Count:
    """``hits`` of ``total`` (revolutions or records)."""

    hits: int
    total: int

    @property
    def rate(self) -> float | None:
        """Hits / total, None when there is nothing to count."""
        return self.hits / self.total if self.total else None

    def __add__(self, other: Count) -> Count:
        """Pool two counts."""
        return Count(self.hits + other.hits, self.total + other.total)


@dataclass(frozen=True)
class CaseOutcome:
    """One case under one detector: its first sustained alarm, reference and AUC."""

    case: str
    alarm: int | None
    """Record index of the first sustained alarm."""
    reference: int | None
    """Record index it is measured against: the first faulty record (the RMS doubling on
    a run to failure); None if the case has none."""
    auc: float | None
    """P(a faulty revolution scores above a healthy one); None without both classes."""

    @property
    def delay(self) -> int | None:
        """Records from the reference to the alarm (negative: before it); None if either lacks."""
        if self.alarm is None or self.reference is None:
            return None
        return self.alarm - self.reference


@dataclass(frozen=True)
class DetectorSummary:
    """One detector over a set of cases (see the module docstring)."""

    detector: str
    policy: str
    faulty_revolutions: Count
    healthy_revolutions: Count
    faulty_records: Count
    healthy_records: Count
    cases: tuple[CaseOutcome, ...]

    def aucs(self) -> NDArray[np.float64]:
        """The AUC of every case that has one."""
        return np.array([c.auc for c in self.cases if c.auc is not None], dtype=np.float64)


def detector_order(names: Iterable[str]) -> list[str]:
    """``names`` in report order: `DETECTORS` first, any other after them, alphabetically."""
    names = set(names)
    known = [n for n in DETECTORS if n in names]
    return known + sorted(names - set(known))


def _monitored(result: CaseResult, name: str, records: Sequence[int]) -> list[int]:
    return [i for i in records if result.traces[name].cdd[i].size]


def _joined(parts: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    return np.concatenate(parts) if parts else np.zeros(0)


def _revolutions(cdd: Sequence[NDArray[np.int8]], records: Sequence[int]) -> Count:
    return Count(sum(int(cdd[i].sum()) for i in records), sum(int(cdd[i].size) for i in records))


def _records(fractions: NDArray[np.float64], records: Sequence[int]) -> Count:
    flagged = record_flagged(fractions[list(records)]) if records else np.zeros(0)
    return Count(int(np.nansum(flagged)), int(np.count_nonzero(np.isfinite(flagged))))


def _case_auc(result: CaseResult, name: str, healthy: list[int], faulty: list[int]) -> float | None:
    scores = result.traces[name].scores
    negative = _joined([scores[i] for i in healthy])
    positive = _joined([scores[i] for i in faulty])
    if not (np.isfinite(negative).any() and np.isfinite(positive).any()):
        return None
    return auc(negative, positive)


def _one(result: CaseResult, name: str) -> tuple[Count, Count, Count, Count, CaseOutcome]:
    """A case's four counts and outcome under detector ``name``."""
    trace = result.traces[name]
    fractions = flagged_fractions(trace.cdd)
    healthy = _monitored(result, name, healthy_records(result))
    faulty = _monitored(result, name, faulty_records(result))
    every_faulty = faulty_records(result)
    outcome = CaseOutcome(
        case=result.case.name,
        alarm=first_alarm(result, name),
        reference=every_faulty[0] if every_faulty else None,
        auc=_case_auc(result, name, healthy, faulty),
    )
    return (
        _revolutions(trace.cdd, faulty),
        _revolutions(trace.cdd, healthy),
        _records(fractions, faulty),
        _records(fractions, healthy),
        outcome,
    )


def detector_summaries(
    results: Sequence[CaseResult], names: Iterable[str] | None = None
) -> dict[str, DetectorSummary]:
    """Every detector (of ``names``) that ran on any of ``results``, in report order.

    Each over the cases it ran on.
    """
    ran = {n for r in results for n in r.traces}
    wanted = ran if names is None else ran & set(names)
    out = {}
    for name in detector_order(wanted):
        mine = [r for r in results if name in r.traces]
        counts = [Count(0, 0)] * 4
        outcomes = []
        for result in mine:
            *more, outcome = _one(result, name)
            counts = [a + b for a, b in zip(counts, more, strict=True)]
            outcomes.append(outcome)
        faulty, healthy, faulty_records, healthy_records_ = counts
        out[name] = DetectorSummary(
            detector=name,
            policy=mine[0].traces[name].policy_name,
            faulty_revolutions=faulty,
            healthy_revolutions=healthy,
            faulty_records=faulty_records,
            healthy_records=healthy_records_,
            cases=tuple(outcomes),
        )
    return out


def level_tracking(result: CaseResult, detector: str) -> tuple[float, float]:
    """Slope and correlation of log(median score) on log(RMS²) across the monitored records.

    A slope near 1 with a correlation near 1 means the score is, in effect,
    the signal's power: it rises with the level, whatever the cause. NaN when
    a record's median score is not positive (no logarithm) or fewer than three
    records are monitored.
    """
    trace = result.traces[detector]
    records = [i for i, s in enumerate(trace.scores) if np.isfinite(s).any()]
    medians = np.array([float(np.nanmedian(trace.scores[i])) for i in records])
    if len(records) < 3 or not np.all(medians > 0):
        return float("nan"), float("nan")
    power = np.log(result.rms[records] ** 2)
    score = np.log(medians)
    if np.ptp(score) == 0 or np.ptp(power) == 0:
        return float("nan"), float("nan")
    slope = float(np.polyfit(power, score, 1)[0])
    return slope, float(np.corrcoef(power, score)[0, 1])


def gain_response(steady: Sequence[CaseResult], moved: Sequence[CaseResult], name: str) -> float:
    """Median over seeds of a score's last-record median, a drifting twin's over the steady one's.

    The twins of one seed share every random draw and differ only by the gain,
    so the ratio is the score's response to that gain change alone: 1.0 for a
    scale-free score, the gain ratio for a level, its 4th power for a 4th
    moment. NaN where a score is not positive.
    """
    ratios = []
    for a, b in zip(steady, moved, strict=True):
        last_a, last_b = a.traces[name].scores[-1], b.traces[name].scores[-1]
        if last_a.size and last_b.size:
            ratios.append(float(np.median(last_b)) / float(np.median(last_a)))
    finite = [r for r in ratios if np.isfinite(r) and r > 0]
    return float(np.median(finite)) if finite else float("nan")


# -- the scorecard ---------------------------------------------------------------------


@dataclass(frozen=True)
class Aim:
    """Whether one aim is met (None: not measurable on what ran) and the figures behind it."""

    met: bool | None
    text: str


@dataclass(frozen=True)
class Scorecard:
    """One detector against the aims."""

    detector: str
    early_simulated: Aim
    """Alarms on the growing simulated spall, on or after its onset, no later than `REFERENCES`."""
    early_femto: Aim
    """Alarms on the growing real (bearing) fault no later than `REFERENCES`, the bearing
    louder, having flagged under half of the life before the RMS doubling."""
    healthy: Aim
    """Flags under `AIM_HEALTHY_RATE` of the revolutions of every labelled-healthy stretch."""
    drift: Aim
    """Raises no sustained alarm on any gain-drift twin."""
    separated: Count | None = None
    """Context, not an aim: SpectraQuest cases (load × channel) whose AUC is ≥ 0.9 or ≤ 0.1,
    the label's direction being in doubt; None if it did not run there."""

    @property
    def met(self) -> bool:
        """Every measurable aim met (and at least one measurable)."""
        aims = [self.early_simulated, self.early_femto, self.healthy, self.drift]
        measured = [a.met for a in aims if a.met is not None]
        return bool(measured) and all(measured)


def _earliest(result: CaseResult) -> int | None:
    """The earliest first sustained alarm of the references that ran (None: none alarms)."""
    found = [first_alarm(result, r) for r in REFERENCES if r in result.traces]
    return min((a for a in found if a is not None), default=None)


def _early_simulated(results: Sequence[CaseResult], name: str) -> Aim:
    spall = [r for r in results if r.case.group == SIM_SPALL_GROUP and name in r.traces]
    if not spall:
        return Aim(None, "not run")
    passed = 0
    for result in spall:
        alarm, onset = first_alarm(result, name), faulty_records(result)[0]
        reference = _earliest(result)
        ok = alarm is not None and alarm >= onset and (reference is None or alarm <= reference)
        passed += ok
    return Aim(passed == len(spall), f"{passed}/{len(spall)} seeds")


def _early_femto(results: Sequence[CaseResult], name: str) -> Aim:
    runs = [r for r in results if name in r.traces]
    if not runs:
        return Aim(None, "not run")
    passed = 0
    for result in runs:
        life = life_summary(result)
        alarm = life.alarms[name]
        early = float(np.median(life.rms[: life.learning_records]))
        reference = _earliest(result)
        ok = (
            alarm is not None
            and life.rms[alarm] >= QUIET * early
            and (reference is None or alarm <= reference)
            and flagged_before_doubling(result, name) < ALARM_FRACTION
        )
        passed += ok
    return Aim(passed == len(runs), f"{passed}/{len(runs)} bearings")


def flagged_before_doubling(result: CaseResult, name: str) -> float:
    """Share of a run to failure's revolutions flagged after learning and before the RMS doubling.

    Where it reaches `ALARM_FRACTION`, the detector flags most of the life the
    RMS rule calls healthy, and an alarm before the doubling cannot be told
    from flagging everything. NaN if there is no such revolution.
    """
    records = [i for i in healthy_records(result) if i >= result.learning_records]
    flags = [result.traces[name].cdd[i] for i in records]
    joined = np.concatenate(flags) if flags else np.zeros(0)
    return float(joined.mean()) if joined.size else float("nan")


def _healthy(rows: Sequence[FalseAlarmRow], name: str) -> Aim:
    rates = [(r.own.per_revolution or 0.0, r.stretch) for r in rows if r.detector == name]
    if not rates:
        return Aim(None, "not run")
    worst, where = max(rates)
    met = worst < AIM_HEALTHY_RATE
    return Aim(met, f"worst {100 * worst:.2g} % ({where})" if worst else "0 on every stretch")


def _drift(results: Sequence[CaseResult], name: str) -> Aim:
    runs = [r for r in results if r.case.group in SIM_DRIFT_GROUPS and name in r.traces]
    if not runs:
        return Aim(None, "not run")
    alarmed = sum(first_alarm(r, name) is not None for r in runs)
    return Aim(alarmed == 0, f"{alarmed}/{len(runs)} runs alarm")


STRONG = 0.1
"""An AUC within this of 0 or 1 is a strong separation (either direction)."""


def _separated(results: Sequence[CaseResult], name: str) -> Count | None:
    aucs = [s.auc for r in results for s in separability(r) if s.detector == name]
    if not aucs:
        return None
    strong = sum(a <= STRONG or a >= 1.0 - STRONG for a in aucs)
    return Count(strong, len(aucs))


def scorecard(results: Mapping[str, Sequence[CaseResult]]) -> list[Scorecard]:
    """Every detector that ran against the aims, in report order."""
    simulated = results.get("simulated", ())
    femto = results.get("femto", ())
    stretches = [s for s in healthy_stretches(results) if labelled(s)]
    rows = [row for s in stretches for row in false_alarm_rows(s, (), ())]
    names = detector_order(n for cases in results.values() for r in cases for n in r.traces)
    return [
        Scorecard(
            detector=name,
            early_simulated=_early_simulated(simulated, name),
            early_femto=_early_femto(femto, name),
            healthy=_healthy(rows, name),
            drift=_drift(simulated, name),
            separated=_separated(results.get("spectraquest", ()), name),
        )
        for name in names
    ]

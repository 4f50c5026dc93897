"""The report's numbers, computed from case results with the definitions of `scoring`.

One function per kind of table: a run to failure (FEMTO), a flagged-fraction
table per record (CWRU, the simulated bench), two-class separability
(SpectraQuest), and the false alarms of every healthy stretch at each
detector's own threshold and, for the detectors under the paper's max · f_m,
at other f_m (under ``false_alarm``, at other pfa). The report and the plots
only format what these return, so a figure and the table beside it can never
disagree. The per-detector rates over whole data sets are in `metrics`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gearwatch.offline.evaluation.datasets import Condition
from gearwatch.offline.evaluation.runner import CaseResult, Trace
from gearwatch.offline.evaluation.scoring import (
    FalseAlarms,
    auc,
    decisions,
    decisions_at_pfa,
    derived_fm,
    false_alarms,
    first_sustained_alarm,
    flagged_fractions,
    rms_doubling,
)

__all__ = [
    "FM_CURVE",
    "FM_SETTINGS",
    "PFA_SETTINGS",
    "FalseAlarmRow",
    "FlaggedTable",
    "LifeSummary",
    "Separability",
    "Stretch",
    "false_alarm_curve",
    "false_alarm_rows",
    "faulty_records",
    "first_alarm",
    "flagged_table",
    "healthy_records",
    "healthy_stretches",
    "labelled",
    "life_summary",
    "separability",
]

FM_SETTINGS: tuple[float, ...] = (1.1, 1.21, 1.5, 2.0)
"""Fixed f_m of the false-alarm table, beside the data-derived one: the paper's 1.21, others."""
PFA_SETTINGS: tuple[float, ...] = (1e-2, 1e-3, 1e-4)
"""pfa of the false-alarm table for detectors under the ``false_alarm`` policy."""
FM_CURVE = np.linspace(1.0, 3.0, 81)
"""f_m values of the false-alarm curves."""

Decide = Callable[[Trace, Sequence[int]], tuple[NDArray[np.int8], ...]]
"""C_dd of some records of a trace under one threshold setting."""


@dataclass(frozen=True)
class LifeSummary:
    """A run to failure: per record RMS and flagged fractions, alarms against RMS doubling."""

    case: str
    records: tuple[str, ...]
    rms: NDArray[np.float64]
    learning_records: int
    rms_doubling: int | None
    """Index of the RMS-doubling record."""
    fractions: Mapping[str, NDArray[np.float64]]
    alarms: Mapping[str, int | None]
    """Index of each detector's first sustained alarm."""


def first_alarm(result: CaseResult, detector: str) -> int | None:
    """Record index of one detector's first sustained alarm on a case (None: never)."""
    return first_sustained_alarm(flagged_fractions(result.traces[detector].cdd))


def life_summary(result: CaseResult) -> LifeSummary:
    """The run-to-failure summary of one case."""
    fractions = {name: flagged_fractions(t.cdd) for name, t in result.traces.items()}
    return LifeSummary(
        case=result.case.name,
        records=tuple(r.label for r in result.case.records),
        rms=result.rms,
        learning_records=result.learning_records,
        rms_doubling=rms_doubling(result.rms, learning_records=result.learning_records),
        fractions=fractions,
        alarms={name: first_sustained_alarm(f) for name, f in fractions.items()},
    )


@dataclass(frozen=True)
class FlaggedTable:
    """Flagged fraction per record × detector, with each detector's first sustained alarm."""

    case: str
    rows: tuple[str, ...]
    conditions: tuple[Condition, ...]
    fractions: Mapping[str, NDArray[np.float64]]
    alarms: Mapping[str, int | None]
    learning: NDArray[np.int64]
    """Learning revolutions in each record."""


def flagged_table(result: CaseResult) -> FlaggedTable:
    """The per-record table of one case."""
    fractions = {name: flagged_fractions(t.cdd) for name, t in result.traces.items()}
    first = next(iter(result.traces.values()))
    monitored = np.array([c.size for c in first.cdd], dtype=np.int64)
    return FlaggedTable(
        case=result.case.name,
        rows=tuple(r.label for r in result.case.records),
        conditions=tuple(r.condition for r in result.case.records),
        fractions=fractions,
        alarms={name: first_sustained_alarm(f) for name, f in fractions.items()},
        learning=result.revolutions - monitored,
    )


@dataclass(frozen=True)
class Separability:
    """How one detector tells a case's healthy held-out part from its faulty record."""

    case: str
    detector: str
    healthy_flagged: float
    faulty_flagged: float
    auc: float
    """P(faulty score > healthy score): 0.5 no separation, near 0 or 1 a strong one."""


def separability(result: CaseResult) -> list[Separability]:
    """Flagged fractions and AUC of the healthy held-out revolutions against the faulty ones."""
    conditions = [r.condition for r in result.case.records]
    healthy = [i for i, c in enumerate(conditions) if c is Condition.HEALTHY]
    faulty = [i for i, c in enumerate(conditions) if c is Condition.FAULTY]
    rows = []
    for name, trace in result.traces.items():
        h_scores = np.concatenate([trace.scores[i] for i in healthy])
        f_scores = np.concatenate([trace.scores[i] for i in faulty])
        h_cdd = np.concatenate([trace.cdd[i] for i in healthy])
        f_cdd = np.concatenate([trace.cdd[i] for i in faulty])
        rows.append(
            Separability(
                case=result.case.name,
                detector=name,
                healthy_flagged=float(h_cdd.mean()),
                faulty_flagged=float(f_cdd.mean()),
                auc=auc(h_scores, f_scores),
            )
        )
    return rows


def healthy_records(result: CaseResult) -> list[int]:
    """Records of a case known or taken to be healthy.

    Labelled healthy records, and the records of a run to failure before its
    RMS-doubling record (all of them if the RMS never doubles).
    """
    life = [i for i, r in enumerate(result.case.records) if r.condition is Condition.LIFE]
    labelled = [i for i, r in enumerate(result.case.records) if r.condition is Condition.HEALTHY]
    if not life:
        return labelled
    doubling = rms_doubling(result.rms, learning_records=result.learning_records)
    end = len(result.case.records) if doubling is None else doubling
    return labelled + [i for i in life if i < end]


def faulty_records(result: CaseResult) -> list[int]:
    """Records of a case known or taken to be faulty.

    Labelled faulty records, and the records of a run to failure from its
    RMS-doubling record on (none if the RMS never doubles): the RMS rule's own
    verdict, so on a run to failure a detection rate favours a level detector
    by construction.
    """
    labelled = [i for i, r in enumerate(result.case.records) if r.condition is Condition.FAULTY]
    if not any(r.condition is Condition.LIFE for r in result.case.records):
        return labelled
    doubling = rms_doubling(result.rms, learning_records=result.learning_records)
    return labelled + ([] if doubling is None else list(range(doubling, len(result.rms))))


@dataclass(frozen=True)
class Stretch:
    """A healthy stretch: some records of one or several cases."""

    name: str
    parts: tuple[tuple[CaseResult, tuple[int, ...]], ...]

    @property
    def cases(self) -> int:
        """Cases pooled in the stretch."""
        return len(self.parts)

    def monitored_records(self) -> list[str]:
        """Labels of the stretch's records that hold monitored revolutions (each label once)."""
        labels = (r.case.records[i].label for r, idx in self.parts for i in idx if _monitored(r, i))
        return list(dict.fromkeys(labels))

    def detectors(self) -> list[str]:
        """Detectors run on every part."""
        names = [list(r.traces) for r, _ in self.parts]
        return [n for n in names[0] if all(n in other for other in names)]


_STRETCH_NAMES = {
    "simulated": "simulated: {case}",
    "cwru": "CWRU normal_0_97, held-out half",
    "femto": "FEMTO {case}, before RMS doubling",
}
_POOLED = {"spectraquest": "SpectraQuest healthy held-out, pooled"}


def healthy_stretches(results: Mapping[str, Sequence[CaseResult]]) -> list[Stretch]:
    """Every healthy stretch of the evaluation: one per case, or per group of cases, pooled.

    SpectraQuest's cases are pooled into one stretch; cases of one group (the
    seeds of a simulated run) into one per group. Cases without a healthy
    monitored revolution (nothing to count) are left out.
    """
    out = []
    for key, cases in results.items():
        parts = [(r, tuple(healthy_records(r))) for r in cases]
        parts = [(r, idx) for r, idx in parts if any(_monitored(r, i) for i in idx)]
        if key in _POOLED and parts:
            out.append(Stretch(_POOLED[key], tuple(parts)))
            continue
        template = _STRETCH_NAMES.get(key, key + ": {case}")
        groups: dict[str, list[tuple[CaseResult, tuple[int, ...]]]] = {}
        for result, idx in parts:
            groups.setdefault(result.case.group or result.case.name, []).append((result, idx))
        for name, members in groups.items():
            label = name if len(members) == 1 else f"{name}, {len(members)} seeds"
            out.append(Stretch(template.format(case=label), tuple(members)))
    return out


def labelled(stretch: Stretch) -> bool:
    """Whether a stretch is labelled healthy (not a run to failure taken as healthy by its RMS)."""
    return all(
        r.case.records[i].condition is Condition.HEALTHY for r, idx in stretch.parts for i in idx
    )


def _monitored(result: CaseResult, record: int) -> bool:
    return any(t.cdd[record].size for t in result.traces.values())


@dataclass(frozen=True)
class FalseAlarmRow:
    """One healthy stretch and detector: its false alarms at its own threshold and others.

    ``by_fm`` is filled for detectors under the paper's max · f_m only,
    ``by_pfa`` for those under ``false_alarm`` only: a detector is never shown
    at a setting its policy does not have.
    """

    stretch: str
    detector: str
    policy: str
    own: FalseAlarms
    """At the threshold the detector set itself (its policy's default setting)."""
    by_fm: Mapping[float, FalseAlarms]
    by_pfa: Mapping[float, FalseAlarms]
    setting: tuple[float, float]
    """Lowest and highest data-derived f_m over the stretch's parts (max_mean), or the
    pfa (false_alarm); NaN for another policy."""


def _counts(stretch: Stretch, detector: str, decide: Decide) -> FalseAlarms:
    total = FalseAlarms(0, 0, 0, 0)
    for result, records in stretch.parts:
        total = total + false_alarms(decide(result.traces[detector], records))
    return total


def _at_fm(fm: float | None) -> Decide:
    return lambda trace, records: decisions(trace, fm, records)


def _at_pfa(pfa: float) -> Decide:
    return lambda trace, records: decisions_at_pfa(trace, pfa, records)


def _setting(traces: Sequence[Trace]) -> tuple[float, float]:
    policy = traces[0].policy_name
    if policy == "max_mean":
        fms = [derived_fm(t) for t in traces]
        return min(fms), max(fms)
    if policy == "false_alarm":
        pfa = float(traces[0].policy["pfa"])
        return pfa, pfa
    return float("nan"), float("nan")


def false_alarm_rows(
    stretch: Stretch,
    fms: Sequence[float] = FM_SETTINGS,
    pfas: Sequence[float] = PFA_SETTINGS,
) -> list[FalseAlarmRow]:
    """The false-alarm table rows of one stretch, one per detector."""
    rows = []
    for detector in stretch.detectors():
        traces = [r.traces[detector] for r, _ in stretch.parts]
        policy = traces[0].policy_name
        by_fm = {}
        if policy == "max_mean":
            by_fm = {fm: _counts(stretch, detector, _at_fm(fm)) for fm in fms}
        by_pfa = {}
        if policy == "false_alarm":
            by_pfa = {pfa: _counts(stretch, detector, _at_pfa(pfa)) for pfa in pfas}
        rows.append(
            FalseAlarmRow(
                stretch=stretch.name,
                detector=detector,
                policy=policy,
                own=_counts(stretch, detector, _at_fm(None)),
                by_fm=by_fm,
                by_pfa=by_pfa,
                setting=_setting(traces),
            )
        )
    return rows


def false_alarm_curve(
    stretch: Stretch, detector: str, fms: NDArray[np.float64] = FM_CURVE
) -> NDArray[np.float64]:
    """The per-revolution false-alarm rate of a stretch at each f_m (max_mean detectors only)."""
    rates = []
    for fm in fms:
        rate = _counts(stretch, detector, _at_fm(float(fm))).per_revolution
        rates.append(np.nan if rate is None else rate)
    return np.array(rates, dtype=np.float64)

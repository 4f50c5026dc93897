"""The report's findings: sentences that quote the numbers, computed like the tables.

Each finding states a measured fact (an alarm record, a flagged share, a
correlation) for whichever detectors ran, and, where the evidence supports
one, the reason; the reasons are the evaluation's reading of the numbers, and
say so. The numbers are recomputed on every run, so the text cannot drift
from the tables, and no sentence names a detector that is not selected by a
rule stated here or in `verdicts`: a detector's standing is whatever the rules
give it, the recommended one's included.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gearwatch.offline.evaluation.datasets import (
    SIM_DAYS,
    SIM_DRIFT_GROUPS,
    SIM_SPALL_GROUP,
    SIM_TWIN_GROUP,
    SIM_VARIANTS,
    Condition,
)
from gearwatch.offline.evaluation.metrics import (
    AIM_HEALTHY_RATE,
    QUIET,
    STRONG,
    DetectorSummary,
    detector_order,
    detector_summaries,
    flagged_before_doubling,
    gain_response,
    level_tracking,
    scorecard,
)
from gearwatch.offline.evaluation.runner import CaseResult
from gearwatch.offline.evaluation.scoring import ALARM_FRACTION
from gearwatch.offline.evaluation.sections import groups
from gearwatch.offline.evaluation.suite import Evaluation
from gearwatch.offline.evaluation.summaries import (
    PFA_SETTINGS,
    FalseAlarmRow,
    Stretch,
    false_alarm_rows,
    flagged_table,
    healthy_records,
    healthy_stretches,
    labelled,
    life_summary,
    separability,
)
from gearwatch.offline.evaluation.tables import pct, rate, signed_pct
from gearwatch.offline.evaluation.verdicts import wins_and_losses, wins_rules

__all__ = [
    "GAIN_MOVE",
    "LEVEL_RHO",
    "RECOMMENDED",
    "observations",
    "wins_rules",
]

RECOMMENDED = "gear_health"
"""The detector the README recommends for gearboxes: the findings say where it loses too."""
LEVEL_RHO = 0.9
"""A score whose log follows log RMS² with ρ ≥ this is, in effect, a level detector."""
GAIN_MOVE = 0.01
"""A score moved by this share or more by a gain drift responds to the gain."""


def _span(values: Sequence[int]) -> str:
    """``35`` or ``35–85``."""
    low, high = min(values), max(values)
    return str(low) if low == high else f"{low}–{high}"


def _names(names: Sequence[str]) -> str:
    return ", ".join(f"`{n}`" for n in names) or "none"


# -- where each detector wins and loses ---------------------------------------------------
def _wins_table(evaluation: Evaluation) -> list[str]:
    rows = wins_and_losses(evaluation)
    lines = [
        "- **Where each detector wins and loses**, by the fixed rules of *Method and "
        "definitions* (neither: in between, or not run):",
        "",
        "  | detector | wins | loses |",
        "  |---|---|---|",
    ]
    for name, wins, losses in rows:
        lines.append(f"  | `{name}` | {', '.join(wins) or '—'} | {', '.join(losses) or '—'} |")
    lines.append("")
    return lines


# -- the aims -----------------------------------------------------------------------------


def _aims(evaluation: Evaluation) -> list[str]:
    cards = scorecard(evaluation.results)
    met = [c.detector for c in cards if c.met]
    lines = [
        f"- **Against the aims** (the scorecard below): every measurable aim is met by "
        f"{_names(met)}."
    ]
    lines.extend(_caveats(evaluation, met))
    mine = next((c for c in cards if c.detector == RECOMMENDED), None)
    if mine is not None:
        aims = {
            "alarm on the simulated spall no later than `rms` and `kurtosis`": mine.early_simulated,
            "alarm on the FEMTO bearings no later than them": mine.early_femto,
            "under 1 % of labelled-healthy revolutions flagged": mine.healthy,
            "no sustained alarm under a ±2 % gain drift": mine.drift,
        }
        good = [f"{k} ({a.text})" for k, a in aims.items() if a.met]
        bad = [f"{k} ({a.text})" for k, a in aims.items() if a.met is False]
        lines.append(
            f"- `{RECOMMENDED}` (the detector the README recommends for gearboxes) meets: "
            f"{'; '.join(good) or 'none'}. It misses: {'; '.join(bad) or 'none'}."
        )
    return lines


def _caveats(evaluation: Evaluation, met: Sequence[str]) -> list[str]:
    """For each detector meeting every aim: whether it is a level detector, responds to gain."""
    femto = evaluation.results.get("femto", ())
    by_group = groups(evaluation.results.get("simulated", ()))
    lines = []
    for name in met:
        notes = []
        rhos = [level_tracking(r, name)[1] for r in femto if name in r.traces]
        if rhos and all(rho >= LEVEL_RHO for rho in rhos):
            listed = ", ".join(f"{rho:.2f}" for rho in rhos)
            notes.append(f"on FEMTO it is a level detector (ρ {listed} with log RMS²)")
        drift = [g for g in SIM_DRIFT_GROUPS if g in by_group]
        if SIM_TWIN_GROUP in by_group and drift:
            twins = by_group[SIM_TWIN_GROUP]
            ratios = [gain_response(twins, by_group[g], name) for g in drift]
            if any(abs(r - 1.0) >= GAIN_MOVE for r in ratios if np.isfinite(r)):
                moved = " / ".join(signed_pct(r - 1) for r in ratios)
                gains = " / ".join(signed_pct(_gain(g) - 1) for g in drift)
                notes.append(
                    f"its score moves {moved} under a gain change of {gains}: it passes the "
                    "drift on its threshold's margin"
                )
        if notes:
            lines.append(f"  - `{name}`, read with care: {'; '.join(notes)}.")
    return lines


# -- per data set --------------------------------------------------------------------------


def _simulated(results: Sequence[CaseResult]) -> list[str]:
    by_group = groups(results)
    lines = []
    spall = by_group.get(SIM_SPALL_GROUP, [])
    if spall:
        summaries = detector_summaries(spall)
        on_time = [n for n, s in summaries.items() if all(c.delay == 0 for c in s.cases)]
        never = {n: sum(c.alarm is None for c in s.cases) for n, s in summaries.items()}
        often_never = [n for n, k in never.items() if 2 * k >= len(spall)]
        text = (
            f"- **Simulated spall, {len(spall)} seeds**: first sustained alarm on the onset day "
            f"(day 6) for every seed: {_names(on_time)}. No sustained alarm for half the seeds "
            f"or more: {_names(often_never)}."
        )
        if "rms" in summaries:
            text += (
                f" `rms` flags {pct(summaries['rms'].faulty_revolutions.rate)} of the spall "
                "days' revolutions: a spall adds short impacts, little energy."
            )
        lines.append(text)
    lines.extend(_sim_healthy(by_group))
    return lines


def _sim_healthy(by_group: dict[str, list[CaseResult]]) -> list[str]:
    twins = by_group.get(SIM_TWIN_GROUP, [])
    if not twins:
        return []
    base = detector_summaries(twins)
    noisy = {n: s.healthy_revolutions.rate or 0.0 for n, s in base.items()}
    above = [f"`{n}` {rate(r)}" for n, r in noisy.items() if r >= AIM_HEALTHY_RATE]
    lines = [
        f"- **Healthy twins** ({len(twins)} seeds, days 2–12): 1 % or more of the revolutions "
        f"flagged by {', '.join(above) or 'no detector'}. The TSA detectors compute one value "
        "per 16 revolutions and repeat it, so one unlucky window flags 16 revolutions at once."
    ]
    drifting = {g: by_group[g] for g in SIM_DRIFT_GROUPS if g in by_group}
    if drifting:
        lines.append(_drift(base, drifting, by_group))
    return lines


def _drift(
    base: dict[str, DetectorSummary],
    drifting: dict[str, list[CaseResult]],
    by_group: dict[str, list[CaseResult]],
) -> str:
    """Sustained alarms under the drifts, and the detectors whose flags the drifts change."""
    drift = {g: detector_summaries(runs) for g, runs in drifting.items()}
    runs = sum(len(r) for r in drifting.values())
    alarmed = {
        n: sum(c.alarm is not None for s in drift.values() for c in s[n].cases) for n in base
    }
    raised = [f"`{n}` ({k}/{runs} runs)" for n, k in alarmed.items() if k]
    changed = []
    for name in base:
        if _same_flags(by_group, name):
            continue
        moved = " / ".join(rate(drift[g][name].healthy_revolutions.rate) for g in drift)
        changed.append(f"`{name}` {rate(base[name].healthy_revolutions.rate)} → {moved}")
    gains = [_gain(g) for g in drift]
    moving = []
    for name in base:
        ratios = [gain_response(by_group[SIM_TWIN_GROUP], drifting[g], name) for g in drift]
        if any(abs(r - 1.0) >= GAIN_MOVE for r in ratios if np.isfinite(r)):
            moving.append(f"`{name}` " + " / ".join(signed_pct(r - 1) for r in ratios))
    return (
        f"- **±2 % gain drift** ({', '.join(drift)}): sustained alarms from "
        f"{', '.join(raised) or 'no detector'}. Flags changed by the drift (revolutions "
        f"flagged, steady twin → drifts): {', '.join(changed) or 'none'}; every other "
        "detector flags the very same revolutions with and without the drift. What the "
        "drift does to the scores themselves (median on day 12 against the steady twin's; "
        f"the gains then differ by {' / '.join(signed_pct(g - 1) for g in gains)}), for "
        f"those moved by {100 * GAIN_MOVE:g} % or more: {', '.join(moving) or 'none'}; "
        "these pass the drift on their threshold's margin, not by design."
    )


def _gain(group: str) -> float:
    """The gain of a drifting twin on its last day over the steady twin's."""
    days = float(SIM_DAYS)
    return SIM_VARIANTS[group].gain(days) / SIM_VARIANTS[SIM_TWIN_GROUP].gain(days)


def _same_flags(by_group: dict[str, list[CaseResult]], name: str) -> bool:
    """Whether both drifting twins flag exactly the revolutions the steady twin flags."""
    twins = by_group[SIM_TWIN_GROUP]
    for group in SIM_DRIFT_GROUPS:
        for steady, moved in zip(twins, by_group.get(group, []), strict=False):
            a, b = steady.traces[name].cdd, moved.traces[name].cdd
            if any(not np.array_equal(x, y) for x, y in zip(a, b, strict=True)):
                return False
    return True


def _femto(results: Sequence[CaseResult]) -> list[str]:
    lines = []
    for result in results:
        life = life_summary(result)
        doubling = life.rms_doubling
        names = detector_order(life.alarms)
        alarms = {n: a for n, a in life.alarms.items() if a is not None}
        before = [n for n in names if n in alarms and (doubling is None or alarms[n] < doubling)]
        flooding = [n for n in before if flagged_before_doubling(result, n) >= ALARM_FRACTION]
        early = float(np.median(life.rms[: life.learning_records]))
        rest = [n for n in before if n not in flooding]
        quiet = [n for n in rest if life.rms[alarms[n]] < QUIET * early]
        clean = [n for n in rest if n not in quiet]
        never = [n for n in names if life.alarms[n] is None]
        lines.append(
            f"- **FEMTO {life.case}**: RMS doubles at record "
            f"{'never' if doubling is None else life.records[doubling]}. Sustained alarm before "
            f"it, with under half of the life before it flagged, on a louder bearing: "
            f"{_names(clean)}. Before it but flagging half or more of that life (not "
            f"distinguishable from flagging everything): {_names(flooding)}. Before it on a "
            f"bearing quieter than {QUIET:g}× its early level (a change from learning, not a "
            f"growing fault): {_names(quiet)}. Never: {_names(never)}."
        )
        if flooding:
            lines.append(_learning_period(result))
    lines.extend(_femto_levels(results))
    return lines


def _learning_period(result: CaseResult) -> str:
    records = [i for i in healthy_records(result) if i >= result.learning_records]
    learning = result.rms[: result.learning_records]
    later = result.rms[records]
    return (
        f"  - Why the early alarms on {result.case.name}: the learning records (the first ~20 "
        f"min) are not the bearing's steady running: their RMS has median "
        f"{np.median(learning):.2f} g (range {learning.min():.2f}–{learning.max():.2f} g), the "
        f"later records before the doubling a median of {np.median(later):.2f} g. A learning "
        "period that spans the run's operating states (or a re-learn after run-in) is what "
        "this bearing needs; the evaluation keeps one rule for all cases and does not tune it."
    )


def _femto_levels(results: Sequence[CaseResult]) -> list[str]:
    names = detector_order({n for r in results for n in r.traces})
    rhos = {n: [level_tracking(r, n)[1] for r in results if n in r.traces] for n in names}
    level = [n for n, v in rhos.items() if v and all(x >= LEVEL_RHO for x in v)]
    return [
        f"- Level detectors on FEMTO (log median score follows log RMS² with ρ ≥ {LEVEL_RHO:g} "
        f"on every bearing): {_names(level)}. Their alarms are level alarms: before the RMS "
        "doubling they fire on a tighter level threshold than 2×, not on a bearing-specific "
        "signature. The TSA detectors average revolutions of different records at unrelated "
        "phases here (no tacho, 0.1 s snapshots), so FEMTO does not test gear diagnostics."
    ]


def _cwru(results: Sequence[CaseResult]) -> list[str]:
    lines = []
    for result in results:
        tab = flagged_table(result)
        faults = [i for i, c in enumerate(tab.conditions) if c is Condition.FAULTY]
        normal = [i for i, c in enumerate(tab.conditions) if c is Condition.HEALTHY]
        names = detector_order(tab.fractions)
        every = [n for n in names if all(tab.fractions[n][i] >= ALARM_FRACTION for i in faults)]
        few = [n for n in names if sum(tab.fractions[n][i] >= ALARM_FRACTION for i in faults) <= 1]
        loud = result.rms[faults] / result.rms[normal[0]]
        rhos = {n: level_tracking(result, n)[1] for n in every}
        level = [n for n, rho in rhos.items() if rho >= LEVEL_RHO]
        lines.append(
            f"- **CWRU**: ≥ 50 % of every fault file flagged by {_names(every)}; at most one of "
            f"the {len(faults)} by {_names(few)}. The fault records are "
            f"{loud.min():.1f}–{loud.max():.1f}× louder than the normal one, and of those that "
            f"flag every file, {_names(level)} follow the level across the records "
            f"(ρ ≥ {LEVEL_RHO:g} of log score on log RMS²); SOURCE.md warns the normal and fault "
            "records were made with different bearings installed, which changes the level too. "
            "The TSA detectors keep what is synchronous with the shaft, and bearing defect "
            "frequencies are not shaft orders: they are not the tool for this data."
        )
    return lines


def _spectraquest(results: Sequence[CaseResult]) -> list[str]:
    rows = [s for r in results for s in separability(r)]
    names = detector_order({s.detector for s in rows})
    strong = {}
    for name in names:
        aucs = np.array([s.auc for s in rows if s.detector == name])
        strong[name] = (int(np.count_nonzero((aucs <= STRONG) | (aucs >= 1 - STRONG))), aucs)
    ranked = sorted(names, key=lambda n: -strong[n][0])
    top = [f"`{n}` {strong[n][0]}/{strong[n][1].size}" for n in ranked[:3] if strong[n][0]]
    none = [n for n in names if strong[n][0] == 0]
    one_way = [n for n in names if np.all(strong[n][1] > 0.5) or np.all(strong[n][1] < 0.5)]
    summaries = detector_summaries(results)
    flagging = [
        f"`{n}` {pct(s.faulty_revolutions.rate)}"
        for n, s in summaries.items()
        if (s.faulty_revolutions.rate or 0) >= 0.1
    ]
    return [
        f"- **SpectraQuest** ({len(results)} cases, load × channel), as separability: most "
        f"cases with a strong separation (AUC ≥ {1 - STRONG:g} or ≤ {STRONG:g}): "
        f"{', '.join(top) or 'none'}; none at all: {_names(none)}. The same direction (the "
        f"broken-labelled file higher, or lower) in every case: {_names(one_way)}; for the "
        "others the direction changes with the sensor on the same two recordings. At their "
        f"own thresholds, 10 % or more of the broken-labelled revolutions are flagged by "
        f"{', '.join(flagging) or 'no detector'}. A threshold flags only upward, so a "
        "separation with AUC near 0 flags nothing; and these files cannot say which label is "
        "right: what they show is which scores tell the two recordings apart.",
    ]


def _false_alarms(evaluation: Evaluation) -> list[str]:
    """How far each ``false_alarm`` detector's healthy rate is from the pfa it was set for."""
    stretches = [s for s in healthy_stretches(evaluation.results) if labelled(s)]
    worst: dict[str, tuple[float, Stretch, FalseAlarmRow]] = {}
    for stretch in stretches:
        for row in false_alarm_rows(stretch, (), (PFA_SETTINGS[-1],)):
            observed = row.own.per_revolution or 0.0
            if row.policy == "false_alarm" and observed > worst.get(row.detector, (-1.0,))[0]:
                worst[row.detector] = (observed, stretch, row)
    lines = []
    for name, (observed, stretch, row) in worst.items():
        pfa = row.setting[0]
        hit = sum(any(r.traces[name].cdd[i].sum() for i in idx) for r, idx in stretch.parts)
        windows = [int(np.isfinite(r.traces[name].learning_scores).sum()) for r, _ in stretch.parts]
        stricter = row.by_pfa[PFA_SETTINGS[-1]].per_revolution
        lines.append(
            f"- **`{name}`'s designed false-alarm rate**: its `false_alarm` threshold is set for "
            f"pfa = {pfa:g} per revolution; the highest rate it reaches on a labelled-healthy "
            f"stretch is {rate(observed)} ({stretch.name}: flags in {hit} of its "
            f"{stretch.cases} cases), {observed / pfa:.0f}× the design, and refitted at pfa = "
            f"{PFA_SETTINGS[-1]:g} still {rate(stricter)}. The flagged windows lie far beyond "
            f"the fitted tail, not just above it. Our reading: {_span(windows)} "
            "learning scores from one day, overlapping (the TSA slides over them), are too few "
            "to know the tail of the healthy scores; learning longer is the remedy the "
            "policy's own docstring gives."
        )
    return lines


MESH_INDICATORS = frozenset({"energy_ratio", "sideband_level", "fm0"})
"""Fused indicators defined only about a mesh: present when a tooth count was given or found."""

_TITLES = {
    "simulated": "the simulated runs",
    "femto": "FEMTO",
    "cwru": "CWRU",
    "spectraquest": "SpectraQuest",
}


def _fused(evaluation: Evaluation) -> list[str]:
    """Per fusing detector, the cases of each data set where it fused the mesh indicators."""
    seen: dict[str, set[frozenset[str]]] = {}
    for cases in evaluation.results.values():
        for result in cases:
            for name, trace in result.traces.items():
                seen.setdefault(name, set()).add(frozenset(trace.extras))
    # a detector fusing mesh indicators somewhere, or fusing different sets in different cases
    names = detector_order(
        n for n, sets in seen.items() if len(sets) > 1 or any(MESH_INDICATORS & e for e in sets)
    )
    lines = []
    for name in names:
        parts = []
        for key, cases in evaluation.results.items():
            mine = [r.traces[name].extras for r in cases if name in r.traces]
            with_mesh = sum(bool(MESH_INDICATORS & set(e)) for e in mine)
            parts.append(f"{_TITLES.get(key, key)} {with_mesh}/{len(mine)}")
        lines.append(f"`{name}` {', '.join(parts)}")
    if not lines:
        return []
    return [
        "- **Which indicators were fused** (cases where the mesh indicators, which need a "
        f"tooth count given or found, were in the set): {'; '.join(lines)}."
    ]


def observations(evaluation: Evaluation) -> list[str]:
    """Findings for the data sets that ran, as markdown bullets (and one table)."""
    lines: list[str] = [*_aims(evaluation)]
    sections = {
        "simulated": _simulated,
        "femto": _femto,
        "cwru": _cwru,
        "spectraquest": _spectraquest,
    }
    for key, finder in sections.items():
        if key in evaluation.results:
            lines.extend(finder(evaluation.results[key]))
    lines.extend(_fused(evaluation))
    lines.extend(_false_alarms(evaluation))
    lines.extend(_wins_table(evaluation))
    return lines

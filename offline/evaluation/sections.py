"""The report's section per data set: its description, its tables, its figures.

Each section formats what `summaries` and `metrics` compute; nothing here
computes a figure of its own, so a table, the figure beside it and the
findings can never disagree.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from gearwatch.offline.evaluation import plots
from gearwatch.offline.evaluation.datasets import (
    DETECTORS,
    FEMTO_SECONDS_PER_RECORD,
    SIM_DAYS,
    SIM_DRIFT_GROUPS,
    SIM_SPALL_GROUP,
    SIM_TWIN_GROUP,
    SIM_VARIANTS,
    Condition,
)
from gearwatch.offline.evaluation.metrics import (
    STRONG,
    DetectorSummary,
    detector_order,
    detector_summaries,
    flagged_before_doubling,
    gain_response,
    level_tracking,
)
from gearwatch.offline.evaluation.runner import CaseResult
from gearwatch.offline.evaluation.summaries import (
    FlaggedTable,
    LifeSummary,
    flagged_table,
    life_summary,
    separability,
)
from gearwatch.offline.evaluation.tables import (
    Lines,
    auc_cell,
    count_cell,
    pct,
    policy_cell,
    rate,
    signed_pct,
    summary_table,
    table,
)
from gearwatch.offline.evaluation.texts import DATASET_TEXT

__all__ = ["SECTIONS", "femto_first_alarms", "groups"]


def _cell(table_: FlaggedTable, name: str, index: int) -> str:
    fractions = table_.fractions.get(name)
    if fractions is None:
        return "n/a"
    return pct(fractions[index]) if np.isfinite(fractions[index]) else "learning"


def groups(results: Sequence[CaseResult]) -> dict[str, list[CaseResult]]:
    """Cases by group (by name for cases without one), in order of first appearance."""
    out: dict[str, list[CaseResult]] = {}
    for result in results:
        out.setdefault(result.case.group or result.case.name, []).append(result)
    return out


# -- FEMTO ---------------------------------------------------------------------------------


def _lead(life: LifeSummary, alarm: int | None) -> str:
    if alarm is None or life.rms_doubling is None:
        return "—"
    records = int(life.records[life.rms_doubling]) - int(life.records[alarm])
    minutes = records * FEMTO_SECONDS_PER_RECORD / 60.0
    return f"{minutes:.0f} min before" if minutes >= 0 else f"{-minutes:.0f} min after"


def femto_first_alarms(life: LifeSummary, result: CaseResult) -> list[tuple[str, ...]]:
    """The FEMTO rows of one bearing.

    Detector, first alarm record, RMS there over the early level, lead on the
    RMS doubling, share flagged before the doubling, level tracking, doubling record.
    """
    early = float(np.median(life.rms[: life.learning_records]))
    doubling = "never" if life.rms_doubling is None else life.records[life.rms_doubling]
    rows: list[tuple[str, ...]] = []
    for name in DETECTORS:
        if name not in life.alarms:
            rows.append((name, "n/a", "", "", "", "", doubling))
            continue
        alarm = life.alarms[name]
        record = "never" if alarm is None else life.records[alarm]
        ratio = "—" if alarm is None else f"{life.rms[alarm] / early:.2f}"
        slope, rho = level_tracking(result, name)
        tracking = "—" if not np.isfinite(rho) else f"{slope:.2f}, {rho:.2f}"
        before = rate(flagged_before_doubling(result, name))
        rows.append((name, record, ratio, _lead(life, alarm), before, tracking, doubling))
    return rows


def _femto(results: Sequence[CaseResult], out: Path) -> Lines:
    lines = ["## FEMTO PRONOSTIA: bearings run to failure", "", *DATASET_TEXT["femto"], ""]
    summaries = detector_summaries(results)
    lines += [
        "Both bearings pooled, at each detector's own threshold. The records from the RMS "
        "doubling on are counted as faulty, those before it (after learning) as healthy: "
        "the RMS rule's own verdict, so these two columns favour a level detector by "
        "construction; the first-alarm table below is the comparison that matters here.",
        "",
    ]
    lines += summary_table(
        summaries,
        DETECTORS,
        faulty="after RMS doubling",
        healthy="before RMS doubling",
        with_auc=False,
    )
    header = [
        "bearing",
        "detector",
        "first sustained alarm (record)",
        "RMS there (× early level)",
        "against RMS doubling",
        "flagged before the doubling",
        "log score on log RMS²: slope, ρ",
        "RMS-doubling record",
    ]
    lives = [life_summary(r) for r in results]
    rows = [
        (life.case, *row)
        for life, result in zip(lives, results, strict=True)
        for row in femto_first_alarms(life, result)
    ]
    lines += table(header, rows, "llrrrrrr")
    for life, result in zip(lives, results, strict=True):
        name = f"femto_{life.case}.png"
        plots.plot_life(life, out / name)
        first, last = life.records[0], life.records[-1]
        lines += [
            f"**{life.case}** ({len(life.records)} records, {first}–{last}; learning on records "
            f"{first}–{life.records[life.learning_records - 1]}, "
            f"{int(result.revolutions[: life.learning_records].sum())} revolutions):",
            "",
            f"![FEMTO {life.case}]({name})",
            "",
        ]
    return lines


# -- CWRU ----------------------------------------------------------------------------------


def _cwru(results: Sequence[CaseResult], out: Path) -> Lines:
    lines = ["## CWRU: seeded bearing faults", "", *DATASET_TEXT["cwru"], ""]
    lines += summary_table(
        detector_summaries(results),
        DETECTORS,
        faulty="fault files",
        healthy="normal, held-out half",
    )
    for result in results:
        tab = flagged_table(result)
        normal_rms = float(result.rms[0])
        labels = [
            f"{label} (held out)" if c is Condition.HEALTHY else label
            for label, c in zip(tab.rows, tab.conditions, strict=True)
        ]
        scored = [str(int(result.revolutions[i] - tab.learning[i])) for i in range(len(tab.rows))]
        level = [f"{r / normal_rms:.2f}" for r in result.rms]
        rows = [
            ("*revolutions scored*", *scored),
            ("*RMS (× normal)*", *level),
            *(
                (f"`{name}`", *(_cell(tab, name, i) for i in range(len(tab.rows))))
                for name in DETECTORS
            ),
        ]
        lines += ["Flagged fraction of the scored revolutions, per record:", ""]
        lines += table(["detector", *labels], rows)
        plots.plot_flag_map(tab, out / "cwru.png", title="CWRU drive end, 0 HP: flagged fraction")
        lines += ["![CWRU flagged fractions](cwru.png)", ""]
    return lines


# -- SpectraQuest --------------------------------------------------------------------------


def _rev_length(result: CaseResult, index: int) -> float:
    framing = result.case.records[index].framing
    assert framing.fs is not None and framing.rpm is not None
    return framing.fs * 60.0 / framing.rpm


def _sq_recordings(results: Sequence[CaseResult]) -> Lines:
    by_load: dict[str, list[CaseResult]] = {}
    for result in results:
        by_load.setdefault(result.case.name.split(", ")[0], []).append(result)
    channels = [r.case.name.split(", ")[1] for r in next(iter(by_load.values()))]
    rows = []
    for load, mine in by_load.items():
        lengths = "/".join(f"{_rev_length(mine[0], i) * 5:.1f}" for i in range(2))
        ratios = [f"{r.rms[1] / r.rms[0]:.2f}" for r in mine]
        rows.append((load.removeprefix("load "), lengths, *ratios))
    header = ["load", "hunting period h/b (samples)", *(f"RMS b/h, {c}" for c in channels)]
    return table(header, rows)


def _sq_directions(results: Sequence[CaseResult]) -> Lines:
    seps = [s for r in results for s in separability(r)]
    channels = list(dict.fromkeys(s.case.split(", ")[1] for s in seps))
    rows = []
    for name in DETECTORS:
        mine = [s for s in seps if s.detector == name]
        if not mine:
            rows.append((f"`{name}`", *["n/a"] * (len(channels) + 2)))
            continue
        cells = []
        for channel in channels:
            mine_here = [s.auc for s in mine if s.case.endswith(f", {channel}")]
            cells.append(f"{min(mine_here):.2f}–{max(mine_here):.2f}")
        aucs = np.array([s.auc for s in mine])
        strong = int(np.count_nonzero((aucs >= 1.0 - STRONG) | (aucs <= STRONG)))
        higher = int(np.count_nonzero(aucs > 0.5))
        rows.append((f"`{name}`", *cells, f"{strong}/{len(mine)}", f"{higher}/{len(mine)}"))
    header = [
        "detector",
        *(f"AUC {c}, over loads" for c in channels),
        "strong separations",
        "broken scores higher",
    ]
    return table(header, rows)


def _spectraquest(results: Sequence[CaseResult], out: Path) -> Lines:
    lines = ["## SpectraQuest gearbox: healthy against broken tooth", ""]
    lines += [*DATASET_TEXT["spectraquest"], ""]
    lines += ["The recordings, as framed:", "", *_sq_recordings(results)]
    lines += [
        f"All {len(results)} cases (load × channel) pooled, at each detector's own threshold; "
        "AUC is the median (range) over the cases: the probability that a broken-file "
        "revolution scores above a healthy held-out one (0.5 = no separation, 0 or 1 = "
        "complete separation in one direction or the other).",
        "",
    ]
    lines += summary_table(
        detector_summaries(results),
        DETECTORS,
        faulty="broken-labelled files",
        healthy="healthy held-out",
    )
    lines += [
        "Separation per channel: the AUC range over the five loads, the cases with a strong "
        "separation (AUC ≥ 0.9 or ≤ 0.1) and those where the broken-labelled file scores "
        "higher (AUC > 0.5).",
        "",
        *_sq_directions(results),
    ]
    plots.plot_separability(
        [s for r in results for s in separability(r)], out / "spectraquest_auc.png"
    )
    lines += ["![SpectraQuest AUC per case](spectraquest_auc.png)", ""]
    return lines


# -- simulated -----------------------------------------------------------------------------


def _histogram(days: Sequence[str | None]) -> str:
    """First-alarm days of the seeds as counts: ``6 ×8 · 7 ×2 · never ×1``."""
    counts: dict[str, int] = {}
    for day in sorted(days, key=lambda d: (d is None, d or "")):
        key = "never" if day is None else str(int(day.split()[-1]))
        counts[key] = counts.get(key, 0) + 1
    return " · ".join(f"{day} ×{n}" for day, n in counts.items())


def _alarm_days(summary: DetectorSummary, runs: Sequence[CaseResult]) -> list[str | None]:
    labels = []
    for outcome, result in zip(summary.cases, runs, strict=True):
        labels.append(None if outcome.alarm is None else result.case.records[outcome.alarm].label)
    return labels


def _sim_detection(runs: Sequence[CaseResult]) -> Lines:
    summaries = detector_summaries(runs)
    rows = []
    for name in detector_order(summaries):
        s = summaries[name]
        days = _alarm_days(s, runs)
        spall = [
            float(np.mean(np.concatenate([r.traces[name].cdd[i] for i in _faulty(r)])))
            for r in runs
        ]
        rows.append(
            (
                f"`{name}`",
                policy_cell(s.policy),
                _histogram(days),
                f"{pct(float(np.mean(spall)))} ({pct(min(spall))}–{pct(max(spall))})",
                auc_cell(s.aucs()),
                count_cell(s.healthy_revolutions),
            )
        )
    header = [
        "detector",
        "threshold",
        f"first sustained alarm: day × seeds (of {len(runs)})",
        "spall days flagged: mean (range over seeds)",
        "AUC: median (range)",
        "days 2–5 flagged",
    ]
    return table(header, rows, "llrrrr")


def _faulty(result: CaseResult) -> list[int]:
    return [i for i, r in enumerate(result.case.records) if r.condition is Condition.FAULTY]


def _sim_healthy(runs_by_group: dict[str, list[CaseResult]]) -> Lines:
    names = [SIM_TWIN_GROUP, *SIM_DRIFT_GROUPS]
    present = [g for g in names if g in runs_by_group]
    summaries = {g: detector_summaries(runs_by_group[g]) for g in present}
    header = ["detector"]
    for group in present:
        header += [f"{group}: revolutions flagged", "runs alarming"]
    rows = []
    for name in detector_order(n for s in summaries.values() for n in s):
        cells = [f"`{name}`"]
        for group in present:
            s = summaries[group].get(name)
            if s is None:
                cells += ["n/a", "n/a"]
                continue
            alarms = sum(c.alarm is not None for c in s.cases)
            cells += [count_cell(s.healthy_revolutions), f"{alarms}/{len(s.cases)}"]
        if SIM_TWIN_GROUP in present:
            twins = runs_by_group[SIM_TWIN_GROUP]
            ratios = [
                gain_response(twins, runs_by_group[g], name) for g in present if g != SIM_TWIN_GROUP
            ]
            cells.append(" / ".join("—" if np.isnan(r) else signed_pct(r - 1) for r in ratios))
        rows.append(tuple(cells))
    if SIM_TWIN_GROUP in present and len(present) > 1:
        header.append("score on day 12 against the steady twin's")
    return table(header, rows)


def _gains() -> str:
    last = float(SIM_DAYS)
    steady = SIM_VARIANTS[SIM_TWIN_GROUP].gain(last)
    return " / ".join(signed_pct(SIM_VARIANTS[g].gain(last) / steady - 1) for g in SIM_DRIFT_GROUPS)


def _day_table(tab: FlaggedTable) -> Lines:
    days = [label.removeprefix("day ").lstrip("0") for label in tab.rows]
    rows = []
    for name in DETECTORS:
        alarm = tab.alarms.get(name)
        first = "n/a" if name not in tab.alarms else "never" if alarm is None else days[alarm]
        rows.append((f"`{name}`", *(_cell(tab, name, i) for i in range(len(days))), first))
    return table(["detector", *(f"day {d}" for d in days), "first alarm"], rows)


def _simulated(results: Sequence[CaseResult], out: Path) -> Lines:
    lines = ["## Simulated CETIM-like bench", "", *DATASET_TEXT["simulated"], ""]
    by_group = groups(results)
    spall = by_group.get(SIM_SPALL_GROUP, [])
    if spall:
        lines += [
            f"**The spall run, {len(spall)} seeds**, each detector at its own threshold:",
            "",
            *_sim_detection(spall),
        ]
        plots.plot_seed_alarms(detector_summaries(spall), spall, out / "simulated_seeds.png")
        lines += ["![first sustained alarm per seed](simulated_seeds.png)", ""]
    lines += [
        "**The healthy twins**, same seeds (flagged revolutions of days 2–12, pooled over the "
        "seeds; runs with a sustained alarm; and the median score of day 12 on a drifting "
        "twin against the steady twin's, median over the seeds: the score's response to a "
        "gain change alone, the twins sharing every random draw, their gains differing by "
        f"{_gains()} on day 12):",
        "",
        *_sim_healthy(by_group),
    ]
    first = [cases[0] for cases in by_group.values()][:2]
    tables = [flagged_table(r) for r in first]
    for tab in tables:
        lines += [f"**{tab.case}**, flagged fraction per day:", "", *_day_table(tab)]
    plots.plot_days(tables, out / "simulated.png")
    lines += ["![per-day flagged fractions, first seed](simulated.png)", ""]
    return lines


SECTIONS: dict[str, Callable[[Sequence[CaseResult], Path], Lines]] = {
    "femto": _femto,
    "cwru": _cwru,
    "spectraquest": _spectraquest,
    "simulated": _simulated,
}
"""The section writer of each data set key, in report order."""

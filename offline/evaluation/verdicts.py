"""Where each detector wins and loses on each data set, by rules fixed in advance.

Each rule (`WINS`) is stated in the report's definitions and applied to
every detector alike; a verdict is a win, a loss, or neither (in between, or
not run). The findings print the resulting table: a detector's standing is
whatever these rules give it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from gearwatch.offline.evaluation.datasets import SIM_SPALL_GROUP, SIM_TWIN_GROUP
from gearwatch.offline.evaluation.metrics import (
    AIM_HEALTHY_RATE,
    QUIET,
    STRONG,
    detector_order,
    detector_summaries,
    flagged_before_doubling,
)
from gearwatch.offline.evaluation.runner import CaseResult
from gearwatch.offline.evaluation.scoring import ALARM_FRACTION
from gearwatch.offline.evaluation.suite import Evaluation
from gearwatch.offline.evaluation.summaries import life_summary, separability

__all__ = ["LABELS", "WINS", "wins_and_losses", "wins_rules"]

WINS = {
    "simulated": "wins: first sustained alarm on the spall's onset day for every seed and under "
    "1 % of the healthy twins' revolutions flagged; loses: no sustained alarm for half the "
    "seeds or more, or 1 % or more of the healthy twins flagged",
    "femto": "wins: a sustained alarm before the RMS doubling on a bearing louder than 0.9× "
    "its early level, with under half of the life before the doubling flagged; loses: no "
    "alarm before the doubling",
    "cwru": "wins: ≥ 50 % of every fault file flagged and under 50 % of the held-out normal "
    "half; loses: at most one of the seven fault files flagged",
    "spectraquest": "wins: a strong separation (AUC ≥ 0.9 or ≤ 0.1) in at least half the "
    "cases; loses: in none",
}
"""The rule by which a detector wins or loses on each data set, stated in the report."""


def _sim_verdict(results: Sequence[CaseResult], name: str) -> bool | None:
    spall = [r for r in results if r.case.group == SIM_SPALL_GROUP and name in r.traces]
    twins = [r for r in results if r.case.group == SIM_TWIN_GROUP and name in r.traces]
    if not spall or not twins:
        return None
    s = detector_summaries(spall, [name])[name]
    healthy = detector_summaries(twins, [name])[name].healthy_revolutions.rate or 0.0
    on_time = all(c.delay == 0 for c in s.cases)
    never = sum(c.alarm is None for c in s.cases)
    if on_time and healthy < AIM_HEALTHY_RATE:
        return True
    if 2 * never >= len(s.cases) or healthy >= AIM_HEALTHY_RATE:
        return False
    return None


def _femto_verdict(results: Sequence[CaseResult], name: str) -> bool | None:
    runs = [r for r in results if name in r.traces]
    if not runs:
        return None
    good, missed = 0, 0
    for result in runs:
        life = life_summary(result)
        alarm, doubling = life.alarms[name], life.rms_doubling
        early = float(np.median(life.rms[: life.learning_records]))
        before = alarm is not None and (doubling is None or alarm < doubling)
        missed += not before
        good += bool(
            before
            and alarm is not None
            and life.rms[alarm] >= QUIET * early
            and flagged_before_doubling(result, name) < ALARM_FRACTION
        )
    if good == len(runs):
        return True
    return False if missed == len(runs) else None


def _cwru_verdict(results: Sequence[CaseResult], name: str) -> bool | None:
    runs = [r for r in results if name in r.traces]
    if not runs:
        return None
    s = detector_summaries(runs, [name])[name]
    if s.faulty_records.hits == s.faulty_records.total and (
        s.healthy_records.hits < s.healthy_records.total or not s.healthy_records.total
    ):
        return True
    return False if s.faulty_records.hits <= 1 else None


def _sq_verdict(results: Sequence[CaseResult], name: str) -> bool | None:
    aucs = np.array([s.auc for r in results for s in separability(r) if s.detector == name])
    if not aucs.size:
        return None
    strong = int(np.count_nonzero((aucs <= STRONG) | (aucs >= 1.0 - STRONG)))
    if 2 * strong >= aucs.size:
        return True
    return False if strong == 0 else None


_VERDICTS: dict[str, Callable[[Sequence[CaseResult], str], bool | None]] = {
    "simulated": _sim_verdict,
    "femto": _femto_verdict,
    "cwru": _cwru_verdict,
    "spectraquest": _sq_verdict,
}
LABELS = {
    "simulated": "simulated",
    "femto": "FEMTO",
    "cwru": "CWRU",
    "spectraquest": "SpectraQuest",
}


def wins_and_losses(evaluation: Evaluation) -> list[tuple[str, list[str], list[str]]]:
    """Per detector, the data sets it wins and those it loses by the `WINS` rules."""
    names = detector_order(
        n for cases in evaluation.results.values() for r in cases for n in r.traces
    )
    out = []
    for name in names:
        wins, losses = [], []
        for key, verdict in _VERDICTS.items():
            if key not in evaluation.results:
                continue
            found = verdict(evaluation.results[key], name)
            if found is True:
                wins.append(LABELS[key])
            elif found is False:
                losses.append(LABELS[key])
        out.append((name, wins, losses))
    return out


def wins_rules() -> str:
    """The `WINS` rules as one definition bullet for the report."""
    rules = "; ".join(f"*{LABELS[k]}* {v}" for k, v in WINS.items())
    return f"- **Wins and losses** (the findings' table), per data set: {rules}."

"""The evaluation's definitions: flagged fraction, sustained alarm, RMS doubling, false alarms.

Every number in the report comes from one of these functions, so each is
defined once, here, in words and in code.

Flagged fraction of a record
    Its monitored revolutions with C_dd = 1, divided by its monitored
    revolutions. Undefined (NaN) for a record with none (all learning, or too
    short for a revolution).

First sustained alarm
    Take the records in time order that have a defined flagged fraction. A
    *sustained alarm* starts at record k when k and the next two such
    records each have a flagged fraction ≥ 0.5. The first sustained alarm is
    the first such k: the record where the evidence began (the alarm itself
    is confirmed two records later). One stray flagged record, or two in a
    row, is not an alarm: this is the offline counterpart of the live alert,
    which wants half the revolutions of a window flagged and holds for a
    while before it fires.

RMS doubling
    The early level is the median RMS of the learning records (those holding
    any learning revolution). The RMS-doubling record is the first record
    after them whose RMS is at least twice that level — the classic
    severity rule a user without a model-based detector would apply.

False-alarm rate on a healthy stretch
    Per revolution: flagged revolutions / monitored revolutions of the
    stretch. Per day: a day is one reading of 50 revolutions, as on the
    paper's bench; the stretch's monitored revolutions, in time order, are
    cut into consecutive 50-revolution readings (a trailing part shorter
    than 50 is not a day). Two per-day figures: the expected number of
    flagged revolutions in a day (50 × the per-revolution rate) and the
    number of days that would alarm (≥ 50 % of the day flagged).

Changing f_m (or pfa)
    No score depends on f_m: it only scales S_d = max · f_m. The decisions at
    another f_m are therefore recomputed exactly from the learning scores
    with the detectors' own rule (`~gearwatch.plugins.threshold.MaxMeanPolicy`).
    Only for detectors under that policy: a detector under the ``false_alarm``
    policy (``gear_health`` by default) has no f_m to change; its decisions at
    another pfa are recomputed the same way, with its own policy refitted on
    the same learning scores.

Per revolution and per record
    A rate per revolution counts revolutions; a rate per record counts
    records, a record counting as flagged when its flagged fraction is at
    least 0.5 (the level of a sustained alarm's records).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gearwatch.offline.evaluation.runner import Trace
from gearwatch.plugins.threshold import MaxMeanPolicy, Threshold, policy_from_config

__all__ = [
    "ALARM_FRACTION",
    "REVOLUTIONS_PER_DAY",
    "RMS_FACTOR",
    "SUSTAINED_RECORDS",
    "FalseAlarms",
    "auc",
    "decisions",
    "decisions_at_pfa",
    "derived_fm",
    "false_alarms",
    "first_sustained_alarm",
    "flagged_fractions",
    "record_flagged",
    "refit",
    "rms_doubling",
]

ALARM_FRACTION = 0.5
"""A record (or day) alarms when at least this share of its revolutions is flagged."""
SUSTAINED_RECORDS = 3
"""Consecutive alarming records that make a sustained alarm."""
RMS_FACTOR = 2.0
"""RMS over its early level that marks the RMS-doubling record."""
REVOLUTIONS_PER_DAY = 50
"""One daily reading of the paper's bench."""


def flagged_fractions(cdd: Sequence[NDArray[np.int8]]) -> NDArray[np.float64]:
    """The flagged fraction of each record; NaN where a record has no monitored revolution.

    Examples
    --------
    >>> import numpy as np
    >>> flagged_fractions([np.array([], np.int8), np.array([1, 0, 1, 1], np.int8)]).tolist()
    [nan, 0.75]
    """
    return np.array([float(c.mean()) if c.size else np.nan for c in cdd], dtype=np.float64)


def first_sustained_alarm(
    fractions: NDArray[np.float64],
    *,
    run: int = SUSTAINED_RECORDS,
    level: float = ALARM_FRACTION,
) -> int | None:
    """Index of the record where the first sustained alarm starts (see the module docstring).

    Parameters
    ----------
    fractions : numpy.ndarray
        Flagged fraction per record, NaN where undefined (such records are
        skipped: they neither break nor extend a run).
    run : int
        Consecutive defined records needed (≥ 1).
    level : float
        Flagged fraction each of them needs, in (0, 1].

    Returns
    -------
    int or None
        An index into ``fractions``, or None if no run is complete.

    Examples
    --------
    >>> import numpy as np
    >>> first_sustained_alarm(np.array([np.nan, 0.6, 0.0, 0.5, 0.9, np.nan, 1.0, 0.2]))
    3
    """
    if run < 1:
        raise ValueError(f"run must be >= 1, got {run}")
    if not 0.0 < level <= 1.0:
        raise ValueError(f"level must be in (0, 1], got {level}")
    defined = np.flatnonzero(np.isfinite(fractions))
    alarming = fractions[defined] >= level
    streak = 0
    for position, hit in enumerate(alarming):
        streak = streak + 1 if hit else 0
        if streak == run:
            return int(defined[position - run + 1])
    return None


def rms_doubling(
    rms: NDArray[np.float64], *, learning_records: int, factor: float = RMS_FACTOR
) -> int | None:
    """Index of the first record after the learning ones whose RMS ≥ factor × their median.

    Examples
    --------
    >>> import numpy as np
    >>> rms_doubling(np.array([1.0, 1.2, 0.9, 1.9, 2.5, 1.0]), learning_records=3)
    4
    """
    if not 1 <= learning_records <= rms.size:
        raise ValueError(f"learning_records must be in [1, {rms.size}], got {learning_records}")
    early = float(np.median(rms[:learning_records]))
    later = np.flatnonzero(rms[learning_records:] >= factor * early)
    return int(later[0]) + learning_records if later.size else None


def refit(trace: Trace, **changes: object) -> Threshold:
    """The trace's own threshold policy with ``changes`` applied, fitted on its learning scores.

    Exact: the policy sees the very scores the detector gave it, so with no
    change this is the detector's own S_d.
    """
    return policy_from_config({**trace.policy, **changes}).fit(trace.learning_scores)


def decisions(
    trace: Trace, fm: float | None, records: Sequence[int] | None = None
) -> tuple[NDArray[np.int8], ...]:
    """C_dd of each record's monitored revolutions with S_d = max · ``fm`` (None: max/mean).

    ``fm=None`` gives the detector's own decisions, under whatever policy it
    ran (for max_mean, the data-derived f_m); for a detector under another
    policy it is the only value allowed (there is no f_m to change).
    ``records`` picks the records (default all), in the order given.

    Raises
    ------
    ValueError
        If ``fm`` is given for a detector whose S_d is not max · f_m.
    """
    chosen = range(len(trace.scores)) if records is None else records
    if fm is None:  # the detector's own (a test holds them equal to a refit)
        return tuple(trace.cdd[i] for i in chosen)
    if trace.policy_name != "max_mean":
        raise ValueError(
            f"{trace.detector}: its threshold policy is {trace.policy_name!r}, not max · f_m; "
            "there is no f_m to change"
        )
    threshold = MaxMeanPolicy(fm).fit(trace.learning_scores)
    return tuple(threshold.decide(trace.scores[i]) for i in chosen)


def decisions_at_pfa(
    trace: Trace, pfa: float, records: Sequence[int] | None = None
) -> tuple[NDArray[np.int8], ...]:
    """C_dd of each record (or of ``records``) with the ``false_alarm`` policy refitted at ``pfa``.

    Raises
    ------
    ValueError
        If the detector does not run under the ``false_alarm`` policy.
    """
    if trace.policy_name != "false_alarm":
        raise ValueError(f"{trace.detector}: policy {trace.policy_name!r} has no pfa")
    threshold = refit(trace, pfa=pfa)
    chosen = range(len(trace.scores)) if records is None else records
    return tuple(threshold.decide(trace.scores[i]) for i in chosen)


def derived_fm(trace: Trace) -> float:
    """The data-derived f_m (max/mean of the learning scores) of a max_mean detector."""
    if trace.policy_name != "max_mean":
        raise ValueError(f"{trace.detector}: policy {trace.policy_name!r} has no f_m")
    return MaxMeanPolicy().fit(trace.learning_scores).fm_


def record_flagged(
    fractions: NDArray[np.float64], *, level: float = ALARM_FRACTION
) -> NDArray[np.float64]:
    """Per record: 1 where its flagged fraction reaches ``level``, 0 below, NaN if undefined.

    Examples
    --------
    >>> import numpy as np
    >>> record_flagged(np.array([0.2, 0.5, np.nan])).tolist()
    [0.0, 1.0, nan]
    """
    with np.errstate(invalid="ignore"):
        hit = (fractions >= level).astype(np.float64)
    flagged: NDArray[np.float64] = np.where(np.isfinite(fractions), hit, np.nan)
    return flagged


@dataclass(frozen=True)
class FalseAlarms:
    """Counts of a healthy stretch under one detector and f_m (see the module docstring)."""

    flagged: int
    revolutions: int
    day_alarms: int
    days: int

    @property
    def per_revolution(self) -> float | None:
        """Flagged share of the monitored revolutions (None for an empty stretch)."""
        return self.flagged / self.revolutions if self.revolutions else None

    @property
    def flagged_per_day(self) -> float | None:
        """Expected flagged revolutions in one 50-revolution day."""
        rate = self.per_revolution
        return None if rate is None else REVOLUTIONS_PER_DAY * rate

    def __add__(self, other: FalseAlarms) -> FalseAlarms:
        """Pool two stretches."""
        return FalseAlarms(
            self.flagged + other.flagged,
            self.revolutions + other.revolutions,
            self.day_alarms + other.day_alarms,
            self.days + other.days,
        )


def false_alarms(
    flags: Sequence[NDArray[np.int8]],
    *,
    revolutions_per_day: int = REVOLUTIONS_PER_DAY,
    alarm_fraction: float = ALARM_FRACTION,
) -> FalseAlarms:
    """Count the false alarms of a healthy stretch.

    Parameters
    ----------
    flags : sequence of numpy.ndarray
        C_dd of the stretch's monitored revolutions, record by record, in time order.
    revolutions_per_day : int
        Revolutions in one day's reading.
    alarm_fraction : float
        Share of a day's revolutions that must be flagged for the day to alarm.

    Examples
    --------
    >>> import numpy as np
    >>> day = np.zeros(50, np.int8)
    >>> bad = np.ones(30, np.int8)
    >>> counts = false_alarms([day, np.concatenate([bad, day[:20]]), bad[:10]])
    >>> counts
    FalseAlarms(flagged=40, revolutions=110, day_alarms=1, days=2)
    >>> round(counts.per_revolution, 4), round(counts.flagged_per_day, 2)
    (0.3636, 18.18)
    """
    if revolutions_per_day < 1:
        raise ValueError(f"revolutions_per_day must be >= 1, got {revolutions_per_day}")
    parts = [np.asarray(f, dtype=np.int64) for f in flags]
    joined = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
    days = joined.size // revolutions_per_day
    per_day = joined[: days * revolutions_per_day].reshape(days, revolutions_per_day).mean(axis=1)
    return FalseAlarms(
        flagged=int(joined.sum()),
        revolutions=int(joined.size),
        day_alarms=int(np.count_nonzero(per_day >= alarm_fraction)),
        days=int(days),
    )


def auc(negative: NDArray[np.float64], positive: NDArray[np.float64]) -> float:
    """Area under the ROC curve: P(a positive's score > a negative's), ties counting half.

    0.5 is no separation; 1.0 means every positive scores higher, 0.0 every
    positive lower (perfect separation in the other direction). Non-finite
    scores are left out.

    Examples
    --------
    >>> import numpy as np
    >>> auc(np.array([1.0, 2.0]), np.array([2.0, 3.0]))
    0.875
    """
    neg = negative[np.isfinite(negative)]
    pos = positive[np.isfinite(positive)]
    if neg.size == 0 or pos.size == 0:
        raise ValueError("auc needs at least one finite score in each class")
    ordered = np.sort(neg)
    below = np.searchsorted(ordered, pos, side="left")  # negatives under each positive
    ties = np.searchsorted(ordered, pos, side="right") - below
    return float((below.sum() + 0.5 * ties.sum()) / (neg.size * pos.size))

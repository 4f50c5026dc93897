"""The evaluation on public recordings: data sets, scoring, the report, ``gearwatch evaluate``.

Data flows one way: `datasets` (what each data set is, which detectors run
on it) → `runner` (a case through the offline replay, each detector's
threshold policy recorded) → `scoring` (the definitions) → `summaries` (the
numbers of each table) and `metrics` (per-detector rates over a data set, the
scorecard against the aims) → `tables`, `sections`, `report`, `plots` and
`observations` (the written report). `suite` runs the selected data sets;
`gearwatch.cli.evaluate` is the command.
"""

from gearwatch.offline.evaluation.datasets import (
    DATASETS,
    DETECTORS,
    NEED_TEETH,
    SIM_SEEDS,
    TSA_DETECTORS,
    Case,
    Condition,
    DataMissingError,
    DataSet,
    Record,
    compared_detectors,
)
from gearwatch.offline.evaluation.metrics import (
    Count,
    DetectorSummary,
    Scorecard,
    detector_summaries,
    scorecard,
)
from gearwatch.offline.evaluation.report import write_report
from gearwatch.offline.evaluation.runner import CaseResult, Trace, run_case
from gearwatch.offline.evaluation.scoring import (
    FalseAlarms,
    auc,
    decisions,
    decisions_at_pfa,
    false_alarms,
    first_sustained_alarm,
    flagged_fractions,
    record_flagged,
    refit,
    rms_doubling,
)
from gearwatch.offline.evaluation.suite import Evaluation, run_evaluation

__all__ = [
    "DATASETS",
    "DETECTORS",
    "NEED_TEETH",
    "SIM_SEEDS",
    "TSA_DETECTORS",
    "Case",
    "CaseResult",
    "Condition",
    "Count",
    "DataMissingError",
    "DataSet",
    "DetectorSummary",
    "Evaluation",
    "FalseAlarms",
    "Record",
    "Scorecard",
    "Trace",
    "auc",
    "compared_detectors",
    "decisions",
    "decisions_at_pfa",
    "detector_summaries",
    "false_alarms",
    "first_sustained_alarm",
    "flagged_fractions",
    "record_flagged",
    "refit",
    "rms_doubling",
    "run_case",
    "run_evaluation",
    "scorecard",
    "write_report",
]

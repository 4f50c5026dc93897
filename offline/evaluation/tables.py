"""Markdown tables and cell formats shared by the report's sections.

Every cell format is defined once here (a rate, a share of records, a policy,
an AUC over cases), so a number reads the same in every table of the report.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from gearwatch.offline.evaluation.metrics import Count, DetectorSummary

__all__ = [
    "Lines",
    "auc_cell",
    "count_cell",
    "pct",
    "policy_cell",
    "rate",
    "signed_pct",
    "summary_table",
    "table",
]

Lines = list[str]


def table(header: Sequence[str], rows: Iterable[Sequence[str]], align: str = "") -> Lines:
    """A markdown table; ``align`` has one ``l`` or ``r`` per column (default: first left)."""
    align = align or "l" + "r" * (len(header) - 1)
    rule = "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"
    return [
        "| " + " | ".join(header) + " |",
        rule,
        *("| " + " | ".join(row) + " |" for row in rows),
        "",
    ]


def pct(value: float | None) -> str:
    """A share as a whole percentage: ``61 %``; ``—`` when undefined."""
    if value is None or not np.isfinite(value):
        return "—"
    return f"{100 * value:.0f} %"


def rate(value: float | None) -> str:
    """A small rate readably: 0, 0.04 %, 1.2 %, 27 %."""
    if value is None or not np.isfinite(value):
        return "—"
    if value == 0:
        return "0"
    percent = 100 * value
    digits = 2 if percent < 1 else 1 if percent < 10 else 0
    return f"{percent:.{digits}f} %"


def signed_pct(value: float) -> str:
    """A change as a signed percentage with a true minus: ``+4.0 %``, ``−9.7 %``, ``0 %``."""
    if abs(value) < 0.0005:
        return "0 %"
    return f"{100 * value:+.1f} %".replace("-", "−")


def count_cell(count: Count, *, records: bool = False) -> str:
    """Revolutions as a rate (``0.36 %``), records as hits of total (``5/7``)."""
    if not count.total:
        return "—"
    return f"{count.hits}/{count.total}" if records else rate(count.rate)


def policy_cell(policy: str, setting: float | None = None) -> str:
    """How S_d is set: ``max · f_m`` or ``pfa 0.001`` (the policy's own setting)."""
    if policy == "max_mean":
        return "max · f_m"
    if policy == "false_alarm":
        return "pfa" if setting is None else f"pfa {setting:g}"
    return policy


def auc_cell(aucs: np.ndarray) -> str:
    """One AUC, or the median and range of several: ``0.46 (0.12–0.61)``."""
    if aucs.size == 0:
        return "—"
    if aucs.size == 1:
        return f"{aucs[0]:.2f}"
    return f"{np.median(aucs):.2f} ({aucs.min():.2f}–{aucs.max():.2f})"


def summary_table(
    summaries: dict[str, DetectorSummary],
    detectors: Sequence[str],
    *,
    faulty: str,
    healthy: str,
    with_auc: bool = True,
) -> Lines:
    """Rows of detectors: detection and false alarms per revolution and per record, AUC.

    ``faulty`` and ``healthy`` name the two classes in the header (they differ
    per data set); a detector that did not run is n/a.
    """
    header = [
        "detector",
        "threshold",
        f"{faulty}: revolutions flagged",
        "records flagged",
        f"{healthy}: revolutions flagged",
        "records flagged",
    ]
    if with_auc:
        header.append("AUC")
    rows = []
    for name in detectors:
        s = summaries.get(name)
        if s is None:
            rows.append((f"`{name}`", "n/a", *["n/a"] * (len(header) - 2)))
            continue
        cells = [
            f"`{name}`",
            policy_cell(s.policy),
            count_cell(s.faulty_revolutions),
            count_cell(s.faulty_records, records=True),
            count_cell(s.healthy_revolutions),
            count_cell(s.healthy_records, records=True),
        ]
        if with_auc:
            cells.append(auc_cell(s.aucs()))
        rows.append(tuple(cells))
    return table(header, rows, "ll" + "r" * (len(header) - 2))

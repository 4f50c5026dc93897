"""The comparison table: per file (day) and detector, the fraction of revolutions flagged.

This is the measured version of the paper's Table 2. A detector *alarms* on a
file when at least ``alarm_fraction`` of that file's monitored revolutions are
flagged (default one half: one stray revolution is not an alarm); the first
such file is the detector's first alarm. A detector that failed keeps its
column, marked failed, so a missing result never reads as a quiet one.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from gearwatch.offline.replay import ReplayRow
from gearwatch.plugins.detector import Phase

__all__ = ["Comparison", "FileCell", "compare_rows", "format_table"]


@dataclass
class FileCell:
    """Counts for one file and detector."""

    monitored: int = 0
    flagged: int = 0
    learning: int = 0

    @property
    def fraction(self) -> float | None:
        """Flagged share of the monitored revolutions (None if none was monitored)."""
        return self.flagged / self.monitored if self.monitored else None


@dataclass
class Comparison:
    """Flagged fractions per file × detector, and each detector's first alarm."""

    files: list[str] = field(default_factory=list)
    detectors: list[str] = field(default_factory=list)
    cells: dict[tuple[str, str], FileCell] = field(default_factory=dict)
    alarm_fraction: float = 0.5
    failed: dict[str, str] = field(default_factory=dict)
    """Detectors that raised, with their error: their cells say so instead of a fraction."""

    def cell(self, file: str, detector: str) -> FileCell:
        """The counts of ``file`` × ``detector`` (zero counts if never seen)."""
        return self.cells.get((file, detector), FileCell())

    def first_alarm(self, detector: str) -> str | None:
        """The first file on which ``detector`` alarms, or None."""
        for file in self.files:
            fraction = self.cell(file, detector).fraction
            if fraction is not None and fraction >= self.alarm_fraction:
                return file
        return None


def compare_rows(
    rows: Iterable[ReplayRow],
    *,
    alarm_fraction: float = 0.5,
    detectors: Sequence[str] = (),
    failed: Mapping[str, str] | None = None,
) -> Comparison:
    """Count rows into a `Comparison`.

    ``detectors`` are the columns in order (a detector with no rows keeps its
    column); detectors seen only in ``rows`` follow. ``failed`` names the
    detectors that raised, with their error.
    """
    if not 0.0 < alarm_fraction <= 1.0:
        raise ValueError(f"alarm_fraction must be in (0, 1], got {alarm_fraction}")
    table = Comparison(
        detectors=list(detectors), alarm_fraction=alarm_fraction, failed=dict(failed or {})
    )
    for name in table.failed:
        if name not in table.detectors:
            table.detectors.append(name)
    for row in rows:
        if row.file not in table.files:
            table.files.append(row.file)
        if row.detector not in table.detectors:
            table.detectors.append(row.detector)
        cell = table.cells.setdefault((row.file, row.detector), FileCell())
        if row.phase is Phase.LEARNING:
            cell.learning += 1
        else:
            cell.monitored += 1
            cell.flagged += row.cdd
    return table


def _cell_text(cell: FileCell, failed: bool) -> str:
    fraction = cell.fraction
    if failed and not cell.monitored:
        return "**failed**"
    if fraction is None:
        return "learning" if cell.learning else "—"
    text = f"{100 * fraction:.0f} %"
    return f"{text} (+{cell.learning} learning)" if cell.learning else text


def format_table(table: Comparison, *, name: str = "file") -> str:
    """A markdown table: one row per file, one column per detector, then first alarms."""
    titles = (f"{d} (failed)" if d in table.failed else d for d in table.detectors)
    header = f"| {name} | " + " | ".join(titles) + " |"
    rule = "|---|" + "---:|" * len(table.detectors)
    lines = [header, rule]
    for file in table.files:
        cells = (_cell_text(table.cell(file, d), d in table.failed) for d in table.detectors)
        lines.append(f"| {file} | " + " | ".join(cells) + " |")
    alarms = (
        table.first_alarm(d) or ("**failed**" if d in table.failed else "never")
        for d in table.detectors
    )
    lines.append(
        f"| **first alarm** (≥ {100 * table.alarm_fraction:.0f} % flagged) | "
        + " | ".join(alarms)
        + " |"
    )
    return "\n".join(lines)

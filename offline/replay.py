"""Offline replay: recordings, in order, through one asset's pipeline (the paper's offline mode).

The recordings are read with the agent's loaders and cut into revolutions with
the agent's framing, so a replay computes what the live server would for the
same data. The first ``learn_revolutions`` revolutions are the healthy learning
period. Rows come out per revolution and detector, in revolution order.

A file that cannot be read is reported with its name and problem and skipped
(or, with ``stop_on_error``, ends the replay); everything already computed is
kept. A file shorter than one revolution contributes nothing and is counted.
A file that reads but whose framing makes no sense (a column that only ever
grows, as a timestamp does; a revolution resampled from far fewer samples
than it is given) is replayed with a warning in its report naming the
numbers: the results are computed, but probably not on what was meant.
``channel`` may name a column of a text table with a header row.

Started from a baseline (`gearwatch.server.baseline`), the pipeline learns
nothing: every revolution is scored against the baseline's S_d, and the life
revolution count continues the baseline's, so replaying A then B from A's
baseline scores B exactly as one replay of A and B does. ``summary.pipeline``
is the pipeline as the replay left it, which ``--baseline-out`` saves.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gearwatch.agent.framing import Framing, frame_recording
from gearwatch.agent.recordings import RecordingError, load_recording
from gearwatch.plugins.detector import Phase
from gearwatch.server.baseline import Baseline, Restored, restore_baseline
from gearwatch.server.pipeline import AssetPipeline, Scored
from gearwatch.server.pipeline_config import PipelineConfig
from gearwatch.server.plugin_host import PluginHost

__all__ = [
    "MAX_UPSAMPLING",
    "OBSERVED_BLOCK",
    "FileReport",
    "Observer",
    "ReplayError",
    "ReplayRow",
    "ReplaySummary",
    "Warn",
    "column_index",
    "framing_warnings",
    "replay",
]


Observer = Callable[[AssetPipeline, list[Scored]], None]
"""Sees each pipeline call of a replay: the pipeline and what it scored."""

OBSERVED_BLOCK = 16
"""Revolutions per pipeline call when a replay is observed (one agent message's worth)."""


MAX_UPSAMPLING = 4.0
"""Resampling a time-sampled revolution up by more than this is warned about.

A revolution resampled from 85 recorded samples to 1,200 holds no more
information than the 85 (the band-limited resampler invents nothing above the
recording's Nyquist frequency) and shifts every detector's statistics; it is
usually a wrong ``--fs`` or ``--rpm``. Moderate factors are normal (CWRU's
12 kHz at 1,797 rpm is 400 samples a revolution, 3× to 1,200).
"""

_TEXT_SUFFIXES = (".csv", ".txt", ".csv.gz")


class ReplayError(RuntimeError):
    """The replay cannot produce a result (for example: too little data to learn)."""


@dataclass(frozen=True)
class ReplayRow:
    """One revolution's result for one detector."""

    file: str
    revolution: int
    """Index of the revolution within its file."""
    detector: str
    phase: Phase
    score: float
    threshold: float
    cdd: int
    extras: Mapping[str, float] = field(default_factory=dict)
    bin: str | None = None
    """The operating bin whose baseline judged the row (None: the detector has no bins)."""


@dataclass
class FileReport:
    """What one recording contributed."""

    file: str
    revolutions: int = 0
    dropped_samples: int = 0
    error: str | None = None
    sensor_faults: int = 0
    """Revolutions kept from the detectors for a sensor fault (they have no rows)."""
    warnings: list[str] = field(default_factory=list)
    """Framing that reads but makes no sense (`framing_warnings`), with the numbers."""


@dataclass
class ReplaySummary:
    """The files read, the revolutions learned on, and the detectors' failures."""

    files: list[FileReport] = field(default_factory=list)
    learn_revolutions: int = 0
    revolutions: int = 0
    detector_errors: dict[str, str] = field(default_factory=dict)
    sensor_faults: dict[str, int] = field(default_factory=dict)
    """Revolutions kept from the detectors, per `gearwatch.server.sensor_faults.SensorFault`."""
    started_from: Baseline | None = None
    """The baseline the replay started from (nothing was learned), if any."""
    restored: Restored | None = None
    """What restoring ``started_from`` did: detectors given it, ignored ones, notes."""
    pipeline: AssetPipeline | None = None
    """The pipeline as the replay left it (its state is what ``--baseline-out`` saves)."""

    @property
    def failed_files(self) -> list[FileReport]:
        """Files that could not be read."""
        return [f for f in self.files if f.error is not None]


Progress = Callable[[int, int, FileReport], None]
"""Called after each file with (1-based index, number of files, its report)."""

Warn = Callable[[FileReport, str], None]
"""Called with a file's report and a framing warning, before any of the file's rows."""


@dataclass(frozen=True)
class _Origin:
    """Where a range of life revolutions came from."""

    first: int
    file: str


class _RowMaker:
    """Turns pipeline output into rows, mapping life revolution numbers to files."""

    def __init__(self) -> None:
        self._origins: list[_Origin] = []

    def add_file(self, first: int, file: str) -> None:
        self._origins.append(_Origin(first, file))

    def _origin(self, life: int) -> _Origin:
        for origin in reversed(self._origins):
            if origin.first <= life:
                return origin
        raise AssertionError(f"revolution {life} precedes every file")

    def rows(self, scored: Sequence[Scored]) -> list[ReplayRow]:
        """Rows of one pipeline call, ordered by revolution, then detector."""
        keyed: list[tuple[int, int, ReplayRow]] = []
        for order, s in enumerate(scored):
            for i, result in enumerate(s.results.rows()):
                life = s.first + i if s.index is None else int(s.index[i])
                origin = self._origin(life)
                row = ReplayRow(
                    file=origin.file,
                    revolution=life - origin.first,
                    detector=s.detector,
                    phase=result.phase,
                    score=result.score,
                    threshold=result.threshold,
                    cdd=result.cdd,
                    extras=result.extras,
                    bin=s.bin,
                )
                keyed.append((life, order, row))
        keyed.sort(key=lambda k: (k[0], k[1]))
        return [row for _, _, row in keyed]


def replay(
    files: Sequence[Path],
    *,
    framing: Framing,
    pipeline: PipelineConfig,
    host: PluginHost,
    summary: ReplaySummary,
    channel: int | str | None = None,
    variable: str | None = None,
    stop_on_error: bool = False,
    progress: Progress | None = None,
    baseline: Baseline | None = None,
    baseline_name: str = "the baseline",
    observe: Observer | None = None,
    warn: Warn | None = None,
) -> Iterator[ReplayRow]:
    """Replay ``files`` in order; the rows come as they are scored, ``summary`` is filled.

    ``baseline``, if given, is restored at once, before any file is read and
    before this returns (``baseline_name`` names it in errors): nothing is
    learned, every revolution is scored. ``observe``, if given, sees every
    pipeline call (`gearwatch.offline.inspect.EvidenceCollector` keeps the
    evidence of flagged revolutions, as the server does); files are then fed
    in blocks of `OBSERVED_BLOCK` revolutions, as an agent sends them, so the
    evidence follows the recording instead of showing each file's end (the
    detectors' results do not depend on how the revolutions are cut).
    ``warn``, if given, hears each file's framing warnings (`framing_warnings`)
    before its rows, so a reader that stops early has still been told.

    Raises
    ------
    ReplayError
        While iterating: after the last file, if the recordings held fewer
        revolutions than the learning period (nothing could be monitored), or
        at the first unreadable file when ``stop_on_error`` is set.
    gearwatch.server.baseline.BaselineError
        At the call, if ``baseline`` does not fit the pipeline or the
        framing's revolution length.
    """
    asset = AssetPipeline("replay", pipeline, host)
    if baseline is not None:
        summary.restored = restore_baseline(
            baseline,
            asset,
            host.registrations(),
            where=baseline_name,
            samples_per_rev=framing.samples_per_rev,
        )
        summary.started_from = baseline
    summary.pipeline = asset
    summary.learn_revolutions = pipeline.learn_revolutions
    return _replayed(
        files,
        asset,
        framing=framing,
        summary=summary,
        channel=channel,
        variable=variable,
        stop_on_error=stop_on_error,
        progress=progress,
        observe=observe,
        warn=warn,
    )


def _replayed(
    files: Sequence[Path],
    asset: AssetPipeline,
    *,
    framing: Framing,
    summary: ReplaySummary,
    channel: int | str | None,
    variable: str | None,
    stop_on_error: bool,
    progress: Progress | None,
    observe: Observer | None = None,
    warn: Warn | None = None,
) -> Iterator[ReplayRow]:
    """The rows of `replay`, file by file, from ``asset`` as it is (new or restored)."""
    pipeline = asset.config
    start = asset.revolutions
    maker = _RowMaker()
    for index, path in enumerate(files, start=1):
        report = FileReport(file=str(path))
        summary.files.append(report)
        try:
            column = column_index(path, channel)
            recording = load_recording(path, channel=column, variable=variable)
            revolutions = frame_recording(recording, framing)
        except (RecordingError, ValueError) as exc:
            report.error = str(exc) if isinstance(exc, RecordingError) else f"{path}: {exc}"
            if progress:
                progress(index, len(files), report)
            if stop_on_error:
                raise ReplayError(report.error) from exc
            continue
        report.revolutions = int(revolutions.block.shape[0])
        report.warnings = framing_warnings(recording.samples, recording.fs, framing, column)
        if warn is not None:
            for warning in report.warnings:
                warn(report, warning)
        report.dropped_samples = revolutions.dropped_samples
        if report.revolutions:
            maker.add_file(asset.revolutions, report.file)
            speed = framing.rpm if recording.tacho is None else None  # what an agent sends
            step = report.revolutions if observe is None else OBSERVED_BLOCK
            for first in range(0, report.revolutions, step):
                block = revolutions.block[first : first + step]
                rpm = None if speed is None else np.full(block.shape[0], float(speed))
                scored = asset.process(block, speed_rpm=rpm)
                if observe is not None:
                    observe(asset, scored)
                yield from maker.rows(scored)
                _count_faults(asset, report, summary)
        if progress:
            progress(index, len(files), report)
    summary.revolutions = asset.revolutions - start
    summary.detector_errors = {s.name: s.last_error for s in asset.slots if s.last_error}
    faulty = sum(summary.sensor_faults.values())
    if summary.started_from is None and asset.revolutions - faulty < pipeline.learn_revolutions:
        kept_out = f" ({faulty} kept out for sensor faults)" if faulty else ""
        raise ReplayError(
            f"the learning period is {pipeline.learn_revolutions} revolutions but the "
            f"recordings hold only {asset.revolutions}{kept_out}: give more data or a smaller "
            "--learn-revolutions"
        )


def _count_faults(asset: AssetPipeline, report: FileReport, summary: ReplaySummary) -> None:
    """Add the last block's sensor faults to the file's report and the summary."""
    faults = asset.last_faults
    if faults is None or not faults.faulty:
        return
    report.sensor_faults += faults.faulty
    for kind, count in faults.counts().items():
        summary.sensor_faults[kind] = summary.sensor_faults.get(kind, 0) + count


def finite_or_none(value: float) -> float | None:
    """NaN and Inf as ``None`` (JSON null, an empty CSV cell)."""
    return value if math.isfinite(value) else None


def column_index(path: Path, channel: int | str | None) -> int | None:
    """``channel`` as a 0-based column: an index as given, a name looked up in the header row.

    A name is matched exactly, then ignoring case and surrounding quotes;
    digits are an index (``"1"`` is column 1).

    Raises
    ------
    gearwatch.agent.recordings.RecordingError
        If the name is not a column of the file's header, or the file is not
        a text table with a header row.
    """
    if channel is None or isinstance(channel, int):
        return channel
    if channel.strip().isdigit():
        return int(channel)
    if not path.name.lower().endswith(_TEXT_SUFFIXES):
        raise RecordingError(
            path,
            f"--channel {channel!r} names a column, which only a CSV or text table "
            "with a header row has: give a 0-based channel number",
        )
    header = _header_cells(path)
    exact = [i for i, cell in enumerate(header) if cell == channel]
    loose = [i for i, cell in enumerate(header) if cell.lower() == channel.strip().lower()]
    if exact or loose:
        return (exact or loose)[0]
    listing = ", ".join(f"{i}: {c!r}" for i, c in enumerate(header)) or "no header row"
    raise RecordingError(path, f"no column named {channel!r} (columns: {listing})")


def _header_cells(path: Path) -> list[str]:
    """The cells of the first non-blank line, split as the agent's reader splits them."""
    try:
        opener = gzip.open if path.name.lower().endswith(".gz") else open
        with opener(path, "rt", encoding="utf-8-sig", errors="replace") as text:
            line = next((line for line in text if line.strip()), "")
    except (OSError, EOFError) as exc:
        raise RecordingError(path, f"cannot read the header row: {exc}") from exc
    delimiter = next((d for d in (";", "\t", ",") if d in line), None)
    return [cell.strip().strip("\"'") for cell in line.strip().split(delimiter)]


def framing_warnings(
    samples: np.ndarray, fs: float | None, framing: Framing, channel: int | None
) -> list[str]:
    """What makes a recording's framing doubtful, each with the numbers that show it.

    Two mistakes read without error and give results about nothing: a column
    that holds a timestamp or an index (its values only ever grow, or only
    fall), and a time-sampled recording resampled to many times the samples a
    revolution really has (`MAX_UPSAMPLING`; usually a wrong ``--fs`` or
    ``--rpm``).
    """
    out: list[str] = []
    column = "the signal" if channel is None else f"column {channel}"
    if samples.size > 2:
        steps = np.diff(samples)
        if bool(np.all(steps > 0) or np.all(steps < 0)):
            out.append(
                f"{column} only ever {'grows' if steps[0] > 0 else 'falls'}, from "
                f"{samples[0]:.6g} to {samples[-1]:.6g} over {samples.size:,} samples: a "
                "timestamp or an index, not vibration; choose the signal with --channel"
            )
    rate = framing.fs if framing.fs is not None else fs
    if not framing.angular and rate is not None and framing.rpm is not None:
        recorded = rate * 60.0 / framing.rpm
        if framing.samples_per_rev > MAX_UPSAMPLING * recorded:
            out.append(
                f"{rate:,.6g} Hz at {framing.rpm:,.6g} rpm is {recorded:,.1f} samples a "
                f"revolution, resampled to {framing.samples_per_rev:,} "
                f"({framing.samples_per_rev / recorded:,.1f}× up: nothing is gained above the "
                "recording's band); check --fs and --rpm, or give a --samples-per-rev near "
                f"{recorded:,.0f}"
            )
    return out

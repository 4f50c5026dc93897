"""Run one evaluation case through the offline replay and keep what scoring needs.

Each record is read and cut into revolutions with its own framing (the
SpectraQuest files each have their own period, the CWRU files each their own
``.mat`` variable), written as an angular ``.npy`` in a work folder, and the
whole case is then replayed in one pass: the same code path as ``gearwatch
replay``, one pipeline for the whole life, learning on its first revolutions.

What is kept per detector is a `Trace`: the threshold policy it ran under,
the learning scores (from which the same policy at another setting, another
f_m or another pfa, gives its own S_d exactly, since no score depends on
it) and, per record, the monitored scores and decisions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.framing import Framing, frame_recording
from gearwatch.agent.recordings import load_recording
from gearwatch.offline.evaluation.datasets import Case, Record
from gearwatch.offline.replay import ReplayRow, ReplaySummary, replay
from gearwatch.plugins.base import apply_threshold_config
from gearwatch.plugins.detector import Phase
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost

__all__ = ["MAX_MEAN", "CaseResult", "Progress", "Trace", "policies", "run_case"]

Progress = Callable[[str], None]
"""Receives one line of progress text."""

MAX_MEAN: Mapping[str, Any] = {"policy": "max_mean", "fm": None}
"""The paper's rule with the data-derived f_m: every detector's default but ``gear_health``'s."""


@dataclass(frozen=True)
class Trace:
    """One detector over one case.

    ``scores[i]`` and ``cdd[i]`` hold record ``i``'s monitored revolutions
    (empty for a record that was all learning).
    """

    detector: str
    learning_scores: NDArray[np.float64]
    """The scores the threshold policy was fitted on (NaN for pending revolutions)."""
    threshold: float
    """S_d as the detector set it under its own policy."""
    scores: tuple[NDArray[np.float64], ...]
    cdd: tuple[NDArray[np.int8], ...]
    policy: Mapping[str, Any] = field(default_factory=lambda: dict(MAX_MEAN))
    """The threshold policy's configuration, ``{"policy": name, ...}``."""
    extras: tuple[str, ...] = ()
    """Names of the extras its monitored revolutions carried (``gear_health``: the
    indicators it fused, which with ``teeth: auto`` says whether it found a mesh)."""

    @property
    def policy_name(self) -> str:
        """``max_mean`` (the paper's max · f_m), ``false_alarm``, or another policy's name."""
        return str(self.policy.get("policy", "own"))


@dataclass(frozen=True)
class CaseResult:
    """A case's outcome: per record its RMS and revolution count, per detector its trace."""

    case: Case
    rms: NDArray[np.float64]
    """RMS (about the mean) of each record's raw samples, in the recording's units."""
    revolutions: NDArray[np.int64]
    """Revolutions framed from each record (learning and monitored)."""
    learning_records: int
    """Records holding at least one learning revolution (the first ones)."""
    traces: Mapping[str, Trace]
    seconds: float
    errors: Mapping[str, str] = field(default_factory=dict)
    """Detectors that failed, with the error (their traces may be partial)."""


@dataclass
class _Prepared:
    files: list[Path]
    record_of: dict[str, int]
    rms: NDArray[np.float64]
    revolutions: NDArray[np.int64]


def _prepare(case: Case, workdir: Path) -> _Prepared:
    """Frame every record with its own framing into an angular ``.npy``; measure its RMS."""
    workdir.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    record_of: dict[str, int] = {}
    rms = np.zeros(len(case.records))
    revolutions = np.zeros(len(case.records), dtype=np.int64)
    for index, record in enumerate(case.records):
        recording = load_recording(record.path, channel=record.channel, variable=record.variable)
        rms[index] = float(np.std(recording.samples))
        block = frame_recording(recording, record.framing).block
        revolutions[index] = block.shape[0]
        if block.shape[0] == 0:
            continue
        path = workdir / f"{index:05d}.npy"
        np.save(path, block.ravel())
        files.append(path)
        record_of[str(path)] = index
    return _Prepared(files, record_of, rms, revolutions)


def _samples_per_rev(records: tuple[Record, ...]) -> int:
    sizes = {r.framing.samples_per_rev for r in records}
    if len(sizes) != 1:
        raise ValueError(f"a case's records must share samples_per_rev, got {sorted(sizes)}")
    return sizes.pop()


def policies(detectors: tuple[DetectorSpec, ...], host: PluginHost) -> dict[str, dict[str, Any]]:
    """Each detector's threshold policy, read from a fresh instance built as the pipeline builds it.

    A detector not built on `~gearwatch.plugins.ThresholdedDetector` reports
    no policy: it decides by its own rule, ``{"policy": "own"}``.
    """
    out: dict[str, dict[str, Any]] = {}
    for spec in detectors:
        detector = host.create(spec.plugin, spec.params)
        apply_threshold_config(detector, spec.threshold)
        config = detector.params().get("threshold")
        out[spec.name] = dict(config) if isinstance(config, Mapping) else {"policy": "own"}
    return out


class _Collector:
    """Sorts replay rows into per-detector, per-record arrays."""

    def __init__(self, names: list[str], records: int) -> None:
        self._learning: dict[str, list[float]] = {n: [] for n in names}
        self._threshold: dict[str, float] = dict.fromkeys(names, float("nan"))
        self._scores: dict[str, list[list[float]]] = {
            n: [[] for _ in range(records)] for n in names
        }
        self._cdd: dict[str, list[list[int]]] = {n: [[] for _ in range(records)] for n in names}
        self._extras: dict[str, dict[str, None]] = {n: {} for n in names}
        self.learning_records = 0

    def add(self, row: ReplayRow, record: int) -> None:
        self._threshold[row.detector] = row.threshold
        if row.phase is Phase.LEARNING:
            self._learning[row.detector].append(row.score)
            self.learning_records = max(self.learning_records, record + 1)
            return
        self._scores[row.detector][record].append(row.score)
        self._cdd[row.detector][record].append(row.cdd)
        if row.extras:
            self._extras[row.detector].update(dict.fromkeys(row.extras))

    def traces(self, policy: Mapping[str, Mapping[str, Any]]) -> dict[str, Trace]:
        return {
            name: Trace(
                detector=name,
                learning_scores=np.array(self._learning[name], dtype=np.float64),
                threshold=self._threshold[name],
                scores=tuple(np.array(s, dtype=np.float64) for s in self._scores[name]),
                cdd=tuple(np.array(c, dtype=np.int8) for c in self._cdd[name]),
                policy=policy[name],
                extras=tuple(self._extras[name]),
            )
            for name in self._learning
        }


def run_case(
    case: Case, workdir: Path, *, host: PluginHost, progress: Progress | None = None
) -> CaseResult:
    """Replay ``case`` and collect its traces.

    Parameters
    ----------
    case : Case
        The records, learning length and detectors.
    workdir : pathlib.Path
        A folder for the framed copies of the records (the caller removes it).
    host : PluginHost
        Builds the detectors.
    progress : callable, optional
        Receives a line when the records are framed and when the replay ends.

    Returns
    -------
    CaseResult
        Everything the scoring needs.

    Raises
    ------
    gearwatch.agent.recordings.RecordingError
        If a record cannot be read (the data set is then not what its SOURCE.md says).
    gearwatch.offline.replay.ReplayError
        If the case holds fewer revolutions than its learning period.
    """
    start = time.perf_counter()
    spr = _samples_per_rev(case.records)
    prepared = _prepare(case, workdir)
    if progress:
        progress(f"{len(case.records)} records, {int(prepared.revolutions.sum())} revolutions")
    pipeline = PipelineConfig(detectors=case.detectors, learn_revolutions=case.learn_revolutions)
    collector = _Collector([d.name for d in case.detectors], len(case.records))
    summary = ReplaySummary()
    for row in replay(
        prepared.files,
        framing=Framing(samples_per_rev=spr),
        pipeline=pipeline,
        host=host,
        summary=summary,
        stop_on_error=True,
    ):
        collector.add(row, prepared.record_of[row.file])
    return CaseResult(
        case=case,
        rms=prepared.rms,
        revolutions=prepared.revolutions,
        learning_records=collector.learning_records,
        traces=collector.traces(policies(case.detectors, host)),
        seconds=time.perf_counter() - start,
        errors=dict(summary.detector_errors),
    )

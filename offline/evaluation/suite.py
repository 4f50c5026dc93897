"""Build the selected data sets, run every case, and gather the results for the report.

The full suite (eighteen detectors, 63 cases with the simulated seed sweep)
replays in about a minute on two idle cores, so the cases run one after
another, each reporting its progress; ``quick`` keeps one slice of each real
data set and two of the ten simulated seeds (for a smoke run).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from gearwatch.offline.evaluation import datasets
from gearwatch.offline.evaluation.datasets import DataMissingError, DataSet
from gearwatch.offline.evaluation.runner import CaseResult, Progress, run_case
from gearwatch.server.plugin_host import PluginHost

__all__ = ["QUICK_SLICES", "Evaluation", "build", "run_evaluation"]

QUICK_SLICES = {
    "femto": "Bearing2_1 only",
    "cwru": "normal, IR007, B007, OR007@6",
    "spectraquest": "loads 0 and 80 %, channel a1",
    "simulated": "seeds 0 and 1 of the ten",
}
"""What ``quick`` keeps of each data set."""
QUICK_SEEDS = (0, 1)
"""The simulated seeds of a quick run."""


@dataclass(frozen=True)
class Evaluation:
    """Results per data set key, in `datasets.DATASETS` order, and what was skipped."""

    datasets: Mapping[str, DataSet]
    results: Mapping[str, tuple[CaseResult, ...]]
    skipped: Mapping[str, str]
    """Data set key → why it did not run (its data is missing)."""
    quick: bool
    seconds: float


def build(key: str, root: Path, workdir: Path, *, quick: bool) -> DataSet:
    """The data set ``key`` (full, or its quick slice); simulated data is written to ``workdir``.

    Raises
    ------
    DataMissingError
        If the data set's files are not under ``root``.
    ValueError
        For an unknown key.
    """
    builders: dict[str, Callable[[], DataSet]] = {
        "femto": lambda: datasets.femto(root, bearings=("Bearing2_1",) if quick else None),
        "cwru": lambda: datasets.cwru(root, faults=("IR007", "B007", "OR007@6") if quick else None),
        "spectraquest": lambda: (
            datasets.spectraquest(root, loads=(0, 80), channels=("a1",))
            if quick
            else datasets.spectraquest(root)
        ),
        "simulated": lambda: datasets.simulated(
            workdir / "simulated", seeds=QUICK_SEEDS if quick else datasets.SIM_SEEDS
        ),
    }
    if key not in builders:
        raise ValueError(f"unknown data set {key!r}; expected one of {', '.join(builders)}")
    return builders[key]()


def run_evaluation(
    keys: Sequence[str],
    root: Path,
    *,
    quick: bool = False,
    require: bool = False,
    progress: Progress | None = None,
) -> Evaluation:
    """Run the data sets ``keys`` from ``root``.

    Parameters
    ----------
    keys : sequence of str
        Data set keys (see `datasets.DATASETS`).
    root : pathlib.Path
        The shared data folder.
    quick : bool
        Run the `QUICK_SLICES` only.
    require : bool
        Raise `DataMissingError` for a missing data set instead of skipping it.
    progress : callable, optional
        Receives one line per step.
    """
    start = time.perf_counter()
    host = PluginHost()
    built: dict[str, DataSet] = {}
    results: dict[str, tuple[CaseResult, ...]] = {}
    skipped: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="gearwatch-evaluate-") as tmp:
        work = Path(tmp)
        for key in keys:
            if progress:
                progress(
                    f"{key}: reading the data set"
                    if key != "simulated"
                    else f"{key}: writing the simulated runs"
                )
            try:
                data = build(key, root, work, quick=quick)
            except DataMissingError as exc:
                if require:
                    raise
                skipped[key] = str(exc)
                if progress:
                    progress(f"{key}: skipped: {exc}")
                continue
            built[key] = data
            results[key] = tuple(
                _run(data, index, work, host, progress) for index in range(len(data.cases))
            )
    return Evaluation(built, results, skipped, quick, time.perf_counter() - start)


def _run(
    data: DataSet, index: int, work: Path, host: PluginHost, progress: Progress | None
) -> CaseResult:
    case = data.cases[index]
    prefix = f"{data.key} [{index + 1}/{len(data.cases)}] {case.name}"

    def report(line: str) -> None:
        if progress:
            progress(f"{prefix}: {line}")

    result = run_case(case, work / f"{data.key}-{index:03d}", host=host, progress=report)
    report(f"done in {result.seconds:.1f} s")
    return result

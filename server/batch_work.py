"""A batch's detector work, cut in pieces of bounded cost, each run on a runner worker.

`gearwatch.server.ingest` runs a batch's revolutions through the asset's
pipeline and captures the record to commit. A 16 MiB message holds four
million samples, about a second of the default pipeline's work: run as one
call, four such batches held both workers of a 2-core server and another
asset's batch queued behind them for seconds. Cut into pieces of at most
`PIECE_SAMPLES` samples (≈ 10–15 ms of the default pipeline's work), each its
own call on the runner (`gearwatch.server.detector_runner`, which takes the
cheapest recent call first), a normal batch waits for the pieces running, not
for the others' whole batches. The pieces of one batch run in order
on the same pipeline and are committed together, so nothing of the batch is
acknowledged before all of it is applied.

Everything here changes nothing but the pipeline it is given: if a call
overruns, the caller drops that pipeline and nothing else holds what it was
doing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gearwatch.server.frames import ValidFrame
from gearwatch.server.pipeline import AssetPipeline, OperatingValues, Scored
from gearwatch.server.state import AssetState, LatestResult, SlotIdentity, capture

__all__ = [
    "PIECE_SAMPLES",
    "Computed",
    "capture_batch",
    "finite",
    "pieces",
    "process_last_piece",
    "process_piece",
]

PIECE_SAMPLES = 65_536
"""Samples one call of detector work takes at most (one revolution if it is longer).

≈ 10–15 ms of the default pipeline's work: what another asset's batch may wait
per busy worker (`gearwatch.server.detector_runner` takes small calls first).
"""


@dataclass(frozen=True)
class Computed:
    """What a batch's detector work gives: its results, latest values and record."""

    scored: list[Scored]
    latest: dict[str, LatestResult]
    state: AssetState


def pieces(
    frames: Sequence[ValidFrame], samples: int = PIECE_SAMPLES
) -> list[Sequence[ValidFrame]]:
    """``frames`` (one revolution length) in consecutive runs of at most ``samples`` samples."""
    rows = max(1, samples // int(frames[0].samples.shape[0]))
    return [frames[i : i + rows] for i in range(0, len(frames), rows)]


def process_piece(pipeline: AssetPipeline, frames: Sequence[ValidFrame]) -> list[Scored]:
    """Run one piece through ``pipeline`` (on a runner worker)."""
    block = np.stack([f.samples for f in frames])
    speed, load = _operating_state(frames) if pipeline.binned else (None, None)
    return pipeline.process(block, speed_rpm=speed, load=load)


def process_last_piece(
    pipeline: AssetPipeline,
    identities: Sequence[SlotIdentity],
    latest: dict[str, LatestResult],
    scored: Sequence[Scored],
    frames: Sequence[ValidFrame],
    piece: Sequence[ValidFrame],
) -> Computed:
    """The batch's last piece and its record, in one call: one wait for a worker, not two."""
    last = process_piece(pipeline, piece)
    return capture_batch(pipeline, identities, latest, [*scored, *last], frames)


def capture_batch(
    pipeline: AssetPipeline,
    identities: Sequence[SlotIdentity],
    latest: dict[str, LatestResult],
    scored: Sequence[Scored],
    frames: Sequence[ValidFrame],
) -> Computed:
    """The batch's latest values and the record to commit, once every piece has run."""
    latest = _latest_values(latest, scored, pipeline.stale_latest())
    state = capture(
        pipeline,
        identities,
        latest=latest,
        samples_per_rev=int(frames[0].samples.shape[0]),
        last_timestamp=frames[-1].timestamp,
    )
    return Computed(list(scored), latest, state)


def _latest_values(
    previous: dict[str, LatestResult],
    scored: Sequence[Scored],
    stale: frozenset[str] = frozenset(),
) -> dict[str, LatestResult]:
    """Each detector's last row after this block (unchanged detectors keep theirs).

    ``stale`` detectors have none: their last revolution's operating bin does
    not monitor, so a row of another bin must not stand for it
    (`AssetPipeline.stale_latest`).
    """
    latest = dict(previous)
    for s in scored:
        results = s.results
        if not len(results):
            continue
        residual = results.extras.get("residual_variance")
        latest[s.detector] = LatestResult(
            cdd=int(results.cdd[-1]),
            score=finite(results.score[-1]),
            threshold=finite(results.threshold),
            residual_variance=None if residual is None else finite(residual[-1]),
        )
    for name in stale:
        latest.pop(name, None)
    return latest


def _operating_state(frames: Sequence[ValidFrame]) -> tuple[OperatingValues, OperatingValues]:
    """Each frame's speed and load as arrays, NaN where the frame carried none."""
    speed = [np.nan if f.speed_rpm is None else f.speed_rpm for f in frames]
    load = [np.nan if f.load is None else f.load for f in frames]
    return np.array(speed, dtype=np.float64), np.array(load, dtype=np.float64)


def finite(value: float) -> float | None:
    """A float for strict JSON: NaN and Inf become None."""
    value = float(value)
    return value if np.isfinite(value) else None

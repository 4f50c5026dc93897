"""A batch's detector work within its deadline: pieces on the shared workers, overruns quarantined.

`gearwatch.server.ingest.Ingest` runs each channel's share of a batch here
before it commits. The work runs in pieces of bounded size on the detector
runner's workers (`gearwatch.server.batch_work`), each within the batch
deadline, so no asset's long revolutions hold another's batch for more than
a piece. A detector that overruns is quarantined on that asset (logged once,
counted in its slot's errors, skipped until the server restarts or the asset
re-learns): the overrunning call still holds the old pipeline, so the asset's
pipeline is restored from its last commit without it and the batch runs
again. A piece that waited its whole deadline for a worker runs again too,
from the last commit if earlier pieces had run.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence

from gearwatch.plugins.detector import Phase
from gearwatch.server.batch_work import Computed, pieces, process_last_piece, process_piece
from gearwatch.server.detector_runner import (
    DeadlineExceededError,
    DeadlineNotStartedError,
    DetectorRunner,
)
from gearwatch.server.frames import ValidFrame
from gearwatch.server.pipeline import Scored
from gearwatch.server.served_assets import ServedAsset

__all__ = ["DetectorWork"]

log = logging.getLogger("gearwatch.server.ingest")  # one logger for the ingest path

_WAIT_RETRIES = 2
"""Times a batch may wait a whole deadline for a worker before its stream fails."""


class DetectorWork:
    """Runs a batch's detectors on ``runner``'s workers, each piece within ``deadline``.

    Parameters
    ----------
    runner : DetectorRunner
        The shared workers.
    deadline : float
        Seconds each piece of a batch's work may take.
    load : callable
        A channel as last committed (a fresh one if it never was): what an
        overrun restores the pipeline from.
    """

    def __init__(
        self,
        runner: DetectorRunner,
        deadline: float,
        load: Callable[[ServedAsset], ServedAsset],
    ) -> None:
        self._runner = runner
        self._deadline = deadline
        self._load = load

    def run(self, served: ServedAsset, fresh: Sequence[ValidFrame]) -> Computed:
        """The batch's results and record, computed in pieces on runner workers.

        A detector that overruns is quarantined (`_quarantine`) and the batch
        runs again on the restored pipeline; so does a batch one of whose
        pieces waited its whole deadline for a worker (the overrunning ones
        have been replaced), from the last commit if earlier pieces had run.
        """
        for _ in range(len(served.pipeline.slots) + _WAIT_RETRIES + 1):
            pipeline, latest = served.pipeline, served.latest
            before = pipeline.revolutions
            scored: list[Scored] = []
            try:
                *first, last = pieces(fresh)
                for piece in first:
                    work = functools.partial(process_piece, pipeline, piece)
                    size = len(piece) * int(piece[0].samples.shape[0])
                    scored.extend(self._runner.run(work, deadline=self._deadline, samples=size))
                done = functools.partial(
                    process_last_piece, pipeline, served.identities, latest, scored, fresh, last
                )
                length = int(fresh[0].samples.shape[0])
                held = pipeline.config.learn_revolutions if pipeline.phase is Phase.LEARNING else 1
                size = length * (len(last) + held)  # the piece, and the record to capture
                return self._runner.run(done, deadline=self._deadline, samples=size)
            except DeadlineNotStartedError:
                if pipeline.revolutions != before:  # earlier pieces ran: start from the commit
                    self._quarantine(served, None, restart_only=True)
                continue
            except DeadlineExceededError:
                self._quarantine(served, pipeline.running)
        raise DeadlineExceededError(f"asset {served.name!r}: no detector work finished in time")

    def _quarantine(
        self, served: ServedAsset, hung: str | None, *, restart_only: bool = False
    ) -> None:
        """Take ``hung`` out of the asset's pipeline, restored from its last commit.

        The overrunning call still holds the old pipeline, so it is given up
        whole: the new one has every other detector as last committed, and
        carries the error counts on (a counter must not go back).
        ``restart_only`` restores the pipeline and quarantines nothing (a
        batch whose later piece found no worker in time).
        """
        old = served.pipeline
        if restart_only:
            restored = self._load(served).pipeline
            restored.quarantined = old.quarantined
            for before, after in zip(old.slots, restored.slots, strict=True):
                after.errors, after.last_error = before.errors, before.last_error
            served.pipeline = restored
            return
        if hung is None:
            raise DeadlineExceededError(
                f"asset {served.name!r}: the batch overran {self._deadline:g} s outside any "
                "detector (sensor-fault screen or state capture)"
            )
        log.error(
            "asset %s: detector %s overran the batch deadline of %g s: quarantined on this "
            "asset (not run until the server restarts or the asset re-learns)",
            served.name,
            hung,
            self._deadline,
        )
        restored = self._load(served).pipeline
        restored.quarantined = old.quarantined | {hung}
        for before, after in zip(old.slots, restored.slots, strict=True):
            after.errors, after.last_error = before.errors, before.last_error
            if after.name == hung:
                after.errors += 1
                after.last_error = f"timeout: overran the batch deadline of {self._deadline:g} s"
        served.pipeline = restored

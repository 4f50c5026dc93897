"""Which revolution length an asset's frames may have: its own, or a first one within budget.

The validator (`gearwatch.server.frames.StreamValidator`) rejects frames of
another length than the asset's once it has one. Two streams can open a new
asset at once, though, and both see no length; so the length is checked again
under the asset's lock, just before the frames touch its pipeline: the first
batch committed fixes it (with the asset's first record, so a restart keeps
it), and a batch of another length is refused whole (`LengthConflictError`:
its frames are rejected ``wrong_length``, none is acknowledged). A first
length above what the asset's budget allows (`gearwatch.server.budget`) is
refused the same way (`OverBudgetError`), before any of it is learned.
"""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable, Sequence

from gearwatch.server.budget import (
    FALLBACK_SAMPLES_PER_REV,
    AssetBudget,
    Footprint,
    measure_footprint,
)
from gearwatch.server.frames import Rejection, RejectReason, ValidFrame
from gearwatch.server.grpc_errors import LengthConflictError, OverBudgetError
from gearwatch.server.pipeline_config import PipelineConfig
from gearwatch.server.plugin_host import PluginHost

__all__ = ["LengthGuard"]

log = logging.getLogger(__name__)


class LengthGuard:
    """Checks a batch's revolution length against its asset's, or against its budget.

    Parameters
    ----------
    budget : AssetBudget
        What one asset may cost.
    host : PluginHost
        Builds the pipelines whose footprint is measured.
    run : callable or None
        Runs the measurement (plugin code) and returns its result: the
        detector runner with its deadline, so a plugin that hangs on the
        probe costs one deadline. None runs it in the caller's thread.
    """

    def __init__(
        self,
        budget: AssetBudget,
        host: PluginHost,
        run: Callable[[Callable[[], Footprint]], Footprint] | None = None,
    ) -> None:
        self._budget = budget
        self._host = host
        self._run = run or (lambda call: call())
        self._lock = threading.Lock()
        self._caps: dict[int, tuple[PipelineConfig, int]] = {}

    def max_samples_per_rev(self, config: PipelineConfig) -> int:
        """The longest revolution a new asset of ``config`` may take (measured once per config)."""
        with self._lock:
            known = self._caps.get(id(config))
            if known is not None and known[0] is config:
                return known[1]
            footprint = self._footprint(config)
            cap = (
                FALLBACK_SAMPLES_PER_REV
                if footprint is None
                else footprint.max_samples_per_rev(self._budget)
            )
            self._caps[id(config)] = (config, cap)
        if footprint is not None:
            log.info(
                "asset budget (%d MiB kept, %d MiB stored): revolutions of up to %d samples "
                "(%.0f bytes kept and %.0f stored per sample)",
                self._budget.memory_bytes >> 20,
                self._budget.state_bytes >> 20,
                cap,
                footprint.memory_per_sample,
                footprint.state_per_sample,
            )
        return cap

    def _footprint(self, config: PipelineConfig) -> Footprint | None:
        """The measured footprint; None (logged) if the probe failed."""
        if self._budget.max_samples_per_rev is not None:
            return Footprint(0.0, 0.0, 0.0, 0.0)
        try:
            return self._run(functools.partial(measure_footprint, config, self._host))
        except Exception as exc:
            log.warning(
                "asset budget: measuring the pipeline's footprint failed (%s: %s): new assets "
                "take revolutions of up to %d samples; set asset_budget.max_samples_per_rev "
                "to choose",
                type(exc).__name__,
                exc,
                FALLBACK_SAMPLES_PER_REV,
            )
            return None

    def check(
        self,
        asset: str,
        established: int | None,
        config: PipelineConfig,
        frames: Sequence[ValidFrame],
    ) -> None:
        """Raise if ``frames`` (one length, as the validator passed them) may not be applied.

        Raises
        ------
        LengthConflictError
            ``established`` is set and the frames have another length.
        OverBudgetError
            The asset has no length yet and the frames' is above its cap.
        """
        length = int(frames[0].samples.shape[0])
        if established is not None:
            if length != established:
                message = (
                    f"samples_per_rev {length} differs from the asset's {established}, "
                    "fixed by another stream's first frames"
                )
                raise LengthConflictError(
                    f"asset {asset!r}: {message}: reconnect", _rejections(frames, message)
                )
            return
        cap = self.max_samples_per_rev(config)
        if length > cap:
            message = (
                f"samples_per_rev {length} is above {cap}, the longest revolution the "
                "server's per-asset budget allows (asset_budget in the server config)"
            )
            raise OverBudgetError(f"asset {asset!r}: {message}", _rejections(frames, message))


def _rejections(frames: Sequence[ValidFrame], message: str) -> tuple[Rejection, ...]:
    return tuple(Rejection(f.asset, f.sequence, RejectReason.WRONG_LENGTH, message) for f in frames)

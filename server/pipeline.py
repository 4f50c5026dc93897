"""One asset's pipeline: its detectors, their learning length, and their saved state.

The pipeline feeds each block of revolutions to every detector: to ``learn``
until the detector has seen ``learn_revolutions``, then to ``score``. A
detector that raises is isolated: the error is logged and counted, that
detector's results for the block are dropped, the others go on. The same class
serves the offline replay and the live server, so both compute the same thing.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from gearwatch.plugins.detector import Block, Detector, DetectorResults, Phase, StateError
from gearwatch.server.pipeline_config import PipelineConfig
from gearwatch.server.plugin_host import PluginHost

__all__ = ["PIPELINE_STATE_VERSION", "AssetPipeline", "DetectorSlot", "Scored"]

log = logging.getLogger(__name__)

PIPELINE_STATE_VERSION = 1


@dataclass(frozen=True)
class Scored:
    """Results of one detector for consecutive revolutions starting at ``first``.

    ``first`` counts revolutions over the asset's life (0 is the first ever
    learned), so a writer can map results back to files or sequence numbers.
    """

    detector: str
    first: int
    results: DetectorResults


class DetectorSlot:
    """A detector in a pipeline, with its learning count and error count."""

    def __init__(self, name: str, plugin: str, detector: Detector, learn_revolutions: int) -> None:
        self.name = name
        self.plugin = plugin
        self.detector = detector
        self.learn_revolutions = learn_revolutions
        self.learned = 0
        self.errors = 0
        self.last_error: str | None = None

    @property
    def learning_progress(self) -> float:
        """Fraction of the learning period done (1.0 once monitoring)."""
        if self.detector.phase is Phase.MONITORING:
            return 1.0
        return min(self.learned / self.learn_revolutions, 1.0)

    def feed(self, block: Block, first: int) -> list[Scored]:
        """Learn on or score ``block``, whose first row is life revolution ``first``."""
        out: list[Scored] = []
        if self.detector.phase is Phase.LEARNING:
            take = min(self.learn_revolutions - self.learned, block.shape[0])
            if take > 0:
                self.detector.learn(block[:take])
                self.learned += take
            if self.learned < self.learn_revolutions:
                return out
            out.append(
                Scored(self.name, first + take - self.learned, self.detector.finish_learning())
            )
            block, first = block[take:], first + take
        if block.shape[0]:
            out.append(Scored(self.name, first, self.detector.score(block)))
        return out


class AssetPipeline:
    """The detectors of one asset.

    Parameters
    ----------
    asset : str
        The asset id (for logs).
    config : PipelineConfig
        Detectors and learning length.
    host : PluginHost
        Builds the detectors by name.
    """

    def __init__(self, asset: str, config: PipelineConfig, host: PluginHost) -> None:
        self.asset = asset
        self.config = config
        self._host = host
        self.slots = [self._new_slot(spec.name) for spec in config.detectors]
        self.revolutions = 0

    def _new_slot(self, name: str) -> DetectorSlot:
        spec = next(s for s in self.config.detectors if s.name == name)
        detector = self._host.create(spec.plugin, spec.params)
        return DetectorSlot(spec.name, spec.plugin, detector, self.config.learn_revolutions)

    def process(self, block: Block) -> list[Scored]:
        """Run every detector on ``block``; returns what was scored, detector by detector."""
        first = self.revolutions
        out: list[Scored] = []
        for slot in self.slots:
            try:
                out.extend(slot.feed(block, first))
            except Exception as exc:
                slot.errors += 1
                slot.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("asset %s: detector %s failed", self.asset, slot.name)
        self.revolutions += block.shape[0]
        return out

    @property
    def phase(self) -> Phase:
        """MONITORING once every detector monitors, else LEARNING."""
        if all(s.detector.phase is Phase.MONITORING for s in self.slots):
            return Phase.MONITORING
        return Phase.LEARNING

    def save_state(self) -> dict[str, Any]:
        """Plain data: the revolution count and each detector's own state."""
        return {
            "version": PIPELINE_STATE_VERSION,
            "revolutions": self.revolutions,
            "detectors": {
                s.name: {"plugin": s.plugin, "learned": s.learned, "state": s.detector.save_state()}
                for s in self.slots
            },
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore saved detectors; a detector new to the configuration starts learning.

        Raises `StateError` if the state is of another version or a detector's
        plugin changed (its state would not fit).
        """
        if state.get("version") != PIPELINE_STATE_VERSION:
            raise StateError(f"asset {self.asset}: pipeline state version {state.get('version')!r}")
        saved = state.get("detectors", {})
        for slot in self.slots:
            entry = saved.get(slot.name)
            if entry is None:
                log.warning(
                    "asset %s: detector %s has no saved state: it learns anew",
                    self.asset,
                    slot.name,
                )
                continue
            if entry.get("plugin") != slot.plugin:
                raise StateError(
                    f"asset {self.asset}: detector {slot.name} was {entry.get('plugin')!r}, "
                    f"is now {slot.plugin!r}: re-learn the asset to change it"
                )
            slot.detector.restore_state(entry["state"])
            slot.learned = int(entry.get("learned", 0))
        self.revolutions = int(state.get("revolutions", 0))

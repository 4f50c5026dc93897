"""One asset's pipeline: its detectors, their learning length, and their saved state.

The pipeline feeds each block of revolutions to every detector: to ``learn``
until the detector has seen ``learn_revolutions``, then to ``score``
(`gearwatch.server.slots`). A detector that raises is isolated: the error is
logged and counted, that detector's results for the block are dropped, the
others go on. The same class serves the offline replay and the live server, so
both compute the same thing.

With ``operating_bins`` configured, each revolution's speed and load pick its
bin (one vectorised ``searchsorted`` per block) and a binned detector learns
and scores each bin's rows with that bin's baseline only. Without them, the
speed and load play no part and nothing differs from a pipeline without bins.

Before the detectors, `gearwatch.server.sensor_faults` screens the block: a
clipped, flat or encoder-slipped revolution reaches no detector at all, so it
can neither enter a baseline nor raise C_dd by itself.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.base import apply_threshold_config
from gearwatch.plugins.detector import Block, Detector, Phase, StateError
from gearwatch.server.operating_bins import OperatingBins
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginError, PluginHost
from gearwatch.server.sensor_faults import FaultReport, SensorFaultCheck
from gearwatch.server.slots import BinnedSlot, DetectorSlot, OperatingBaselines, Scored

__all__ = [
    "PIPELINE_STATE_VERSION",
    "AssetPipeline",
    "BinnedSlot",
    "DetectorSlot",
    "OperatingValues",
    "Scored",
]

log = logging.getLogger(__name__)

PIPELINE_STATE_VERSION = 1
"""Version of `AssetPipeline.save_state`'s layout.

Operating bins did not change it: a binned detector's baselines travel inside
its own detector state (`gearwatch.server.slots.OperatingBaselines`, versioned
on its own), so a state saved without bins restores exactly as before, and one
saved per bin is refused by a detector configured without them (and back).
"""

OperatingValues = NDArray[np.float64]
"""One value per revolution of a block (speed in rpm, or load), NaN where unknown."""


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
        faults = config.sensor_faults
        self.faults = (
            None
            if faults is None
            else SensorFaultCheck(faults, learn_revolutions=config.learn_revolutions, asset=asset)
        )
        self.last_faults: FaultReport | None = None
        """The sensor faults of the last block `process` took in (None without a check)."""
        self.quarantined: frozenset[str] = frozenset()
        """Detectors `process` skips: they overran a batch's deadline on this asset."""
        self.running: str | None = None
        """The detector `process` is feeding now (who hung, if a deadline passes)."""

    def _new_slot(self, name: str) -> DetectorSlot:
        spec = next(s for s in self.config.detectors if s.name == name)
        learn = self.config.learn_revolutions
        bins = self.config.bins_for(spec)
        if bins is None:
            return DetectorSlot(spec.name, spec.plugin, self._detector(spec), learn)
        baselines = OperatingBaselines(
            spec.name, spec.plugin, bins, lambda: self._detector(spec), learn
        )
        return BinnedSlot(spec.name, spec.plugin, baselines, learn)

    def _detector(self, spec: DetectorSpec) -> Detector:
        detector = self._host.create(spec.plugin, spec.params)
        try:
            apply_threshold_config(detector, spec.threshold)
        except ValueError as exc:
            raise PluginError(f"detector {spec.name!r}: threshold: {exc}") from exc
        return detector

    @property
    def binned(self) -> bool:
        """True if a detector keeps baselines per operating bin (speed and load matter)."""
        return any(isinstance(s, BinnedSlot) for s in self.slots)

    def process(
        self,
        block: Block,
        *,
        speed_rpm: OperatingValues | None = None,
        load: OperatingValues | None = None,
    ) -> list[Scored]:
        """Run every detector on ``block``; returns what was scored, detector by detector.

        The sensor-fault check runs first: the revolutions it flags reach no
        detector, neither to learn nor to score (`last_faults` says which).
        ``speed_rpm`` and ``load`` (one value per row, NaN where unknown; None
        for all unknown) route each revolution to its operating bin; detectors
        without bins ignore them. A binned detector's results are per bin, the
        last revolution's bin last.
        """
        first = self.revolutions
        clean, index = self._screen(block, first)
        codes = self._route(block.shape[0], clean.shape[0], index, first, speed_rpm, load)
        out: list[Scored] = []
        for slot in self.slots if clean.shape[0] else ():
            if slot.name in self.quarantined:
                continue
            self.running = slot.name
            try:
                if isinstance(slot, BinnedSlot):
                    out.extend(slot.feed_binned(clean, first, index, codes[slot.bins]))
                else:
                    out.extend(slot.feed(clean, first, index))
            except Exception as exc:
                slot.errors += 1
                slot.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("asset %s: detector %s failed", self.asset, slot.name)
        self.running = None
        self.revolutions += block.shape[0]
        return out

    def _route(
        self,
        rows: int,
        kept: int,
        index: NDArray[np.int64] | None,
        first: int,
        speed_rpm: OperatingValues | None,
        load: OperatingValues | None,
    ) -> dict[OperatingBins, NDArray[np.intp]]:
        """Each binning's bin codes of the ``kept`` rows the screen left of ``rows``."""
        binned = [s for s in self.slots if isinstance(s, BinnedSlot)]
        if not binned:
            return {}
        for slot in binned:
            slot.baselines.last_routed = {}
        values = {"speed_rpm": speed_rpm, "load": load}
        for name, given in values.items():
            if given is not None and given.shape != (rows,):
                raise ValueError(f"{name}: expected {rows} values, got shape {given.shape}")
            if given is not None and index is not None:
                values[name] = given[index - first]
        return {
            bins: bins.route(kept, speed_rpm=values["speed_rpm"], load=values["load"])
            for bins in {s.bins for s in binned}
        }

    def bin_labels(self) -> dict[str, tuple[str, ...]]:
        """Each binned detector's bin labels (``unknown`` not among them), for the metrics."""
        return {s.name: s.bins.labels for s in self.slots if isinstance(s, BinnedSlot)}

    def stale_latest(self) -> frozenset[str]:
        """Binned detectors whose last revolution's bin does not monitor (learning, or unknown).

        Their last scored row is another bin's: it must not stand as the
        detector's current C_dd, score or threshold.
        """
        return frozenset(
            s.name
            for s in self.slots
            if isinstance(s, BinnedSlot) and s.detector.phase is not Phase.MONITORING
        )

    def _screen(self, block: Block, first: int) -> tuple[Block, NDArray[np.int64] | None]:
        """The block without its sensor-faulty revolutions, and their life index if any left."""
        self.last_faults = None
        if self.faults is None:
            return block, None
        try:
            screened = self.faults.screen(block, first=first)
        except Exception:  # a failing check must not stop monitoring: the block goes unscreened
            log.exception("asset %s: sensor-fault check failed", self.asset)
            return block, None
        self.last_faults = screened.report
        return screened.block, screened.index

    @property
    def phase(self) -> Phase:
        """MONITORING once every detector monitors, else LEARNING."""
        if all(s.detector.phase is Phase.MONITORING for s in self.slots):
            return Phase.MONITORING
        return Phase.LEARNING

    def save_state(self) -> dict[str, Any]:
        """Plain data: the revolution count, each detector's own state, the sensor checks'."""
        return {
            "version": PIPELINE_STATE_VERSION,
            "revolutions": self.revolutions,
            "detectors": {
                s.name: {"plugin": s.plugin, "learned": s.learned, "state": s.detector.save_state()}
                for s in self.slots
            },
            "sensor_faults": None if self.faults is None else self.faults.save_state(),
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
        faults = state.get("sensor_faults")
        if self.faults is not None and isinstance(faults, Mapping):
            self.faults.restore_state(faults)
        elif self.faults is not None:
            log.info("asset %s: no saved sensor-fault state: the checks learn anew", self.asset)

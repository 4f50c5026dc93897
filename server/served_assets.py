"""The assets a server serves: each one's pipelines, position and lock, loaded on first use.

`gearwatch.server.ingest` applies frames to a `ServedAsset`; this module
builds one from its stored record (checking that the baseline fits the
configured detectors, `StateMismatchError` otherwise), keeps it for the
server's life, and gives the metrics its series when it is first loaded.

*Channels.* An asset of several vibration channels (`gearwatch.v1.Frame.channel`)
has one `ServedAsset` per channel: the default channel's is the asset's own
(its store row and metric series keyed by the asset id, as before channels
existed) and holds the others in `ServedAsset.channels`, keyed
``ASSET#CHANNEL`` (`gearwatch.server.frames.channel_key`). They share the
asset's lock and position; each has its own pipeline, length and latest
results. A channel is created on its first valid frame and restored from its
row with the asset.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

from gearwatch.plugins.detector import Phase
from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import CHANNEL_SEPARATOR, channel_key, split_channel_key
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import (
    AssetState,
    LatestResult,
    SlotIdentity,
    StateMismatchError,
    capture,
    identify_pipeline,
    mismatches,
)
from gearwatch.server.store import AssetRecord, StateStore

__all__ = ["ServedAsset", "ServedAssets"]

log = logging.getLogger("gearwatch.server.ingest")


@dataclass
class ServedAsset:
    """One served asset: its pipeline, position and lock."""

    name: str
    pipeline: AssetPipeline
    identities: tuple[SlotIdentity, ...]
    last_sequence: int | None
    samples_per_rev: int | None
    last_timestamp: float | None
    lock: threading.Lock
    latest: dict[str, LatestResult] = field(default_factory=dict)
    """Each monitoring detector's last cdd, score, threshold and residual variance (stored too)."""
    channel: str = ""
    """The vibration channel of this pipeline ("" for the asset's default one)."""
    channels: dict[str, ServedAsset] = field(default_factory=dict)
    """The asset's other channels by channel id (on the default channel's only)."""

    @property
    def key(self) -> str:
        """The store row and metrics key: the asset id, or ``ASSET#CHANNEL``."""
        return channel_key(self.name, self.channel)

    def every_channel(self) -> list[ServedAsset]:
        """The default channel and then the others, by channel id."""
        return [self, *(self.channels[c] for c in sorted(self.channels))]

    def record(self) -> AssetState:
        """The record to commit for the asset as it is now."""
        return capture(
            self.pipeline,
            self.identities,
            latest=self.latest,
            samples_per_rev=self.samples_per_rev,
            last_timestamp=self.last_timestamp,
        )


class ServedAssets:
    """The served assets by id, each loaded from the store when first asked for.

    Parameters
    ----------
    config, store, metrics, host
        Those of the `gearwatch.server.ingest.Ingest` that serves them.
    """

    def __init__(
        self, config: ServerConfig, store: StateStore, metrics: ServerMetrics, host: PluginHost
    ) -> None:
        self._config = config
        self._store = store
        self._metrics = metrics
        self._host = host
        self._assets: dict[str, ServedAsset] = {}
        self._lock = threading.Lock()
        self._stored_channels: dict[str, list[str]] = {}
        """The channels of each asset with a row in the store when the server started."""
        for key in store.assets():
            asset, channel = split_channel_key(key)
            if channel:
                self._stored_channels.setdefault(asset, []).append(channel)

    @staticmethod
    def is_channel_key(key: str) -> bool:
        """Whether a store key is a non-default channel's (``ASSET#CHANNEL``), not an asset."""
        return CHANNEL_SEPARATOR in key

    def peek(self, name: str) -> ServedAsset | None:
        """The asset ``name`` if it is loaded; never loads it."""
        with self._lock:
            return self._assets.get(name)

    def all(self) -> list[ServedAsset]:
        """Every loaded asset, sorted by id."""
        with self._lock:
            return sorted(self._assets.values(), key=lambda a: a.name)

    def forget_uncommitted(self, name: str) -> bool:
        """Drop ``name`` from memory if nothing of it was ever committed; whether it was dropped.

        A Hello for a new asset loads it (a pipeline, ≈ 141 kB); if its
        stream ends without a frame or gap committed, keeping it would let
        Hellos alone grow the server without bound. Admission calls this for
        such a stream's assets only (no other stream can hold them then).
        """
        with self._lock:
            asset = self._assets.get(name)
            if asset is None:
                return False
            with asset.lock:
                if asset.last_sequence is not None or asset.pipeline.revolutions:
                    return False
                if self._store.load(name) is not None:  # a reset position, a stored model
                    return False
                del self._assets[name]
        return True

    def get(self, name: str) -> ServedAsset | None:
        """The served asset ``name``, loading it from the store on first use."""
        with self._lock:
            asset = self._assets.get(name)
            if asset is not None:
                return asset
            pipeline_config = self._config.pipeline_for(name)
            if pipeline_config is None:
                return None
            asset = self.load(name, self._store.load(name))
            for channel in sorted(self._stored_channels.get(name, ())):
                key = channel_key(name, channel)
                unit = self.load(name, self._store.load(key), channel=channel, lock=asset.lock)
                asset.channels[channel] = unit
            self._assets[name] = asset
        for unit in asset.every_channel():
            self._show(unit)
        return asset

    def channel(self, asset: ServedAsset, channel: str) -> ServedAsset:
        """The pipeline of ``asset``'s ``channel``, created fresh on its first frame.

        Called under the asset's lock (`gearwatch.server.ingest`).
        """
        if not channel:
            return asset
        unit = asset.channels.get(channel)
        if unit is None:
            unit = self.load(asset.name, None, channel=channel, lock=asset.lock)
            unit.last_sequence = asset.last_sequence
            asset.channels[channel] = unit
            self._show(unit)
            log.info("asset %s: new channel %s", asset.name, channel)
        return unit

    def _show(self, unit: ServedAsset) -> None:
        """Put the channel's series on the metrics board with its restored values."""
        self._metrics.board.ensure_asset(
            unit.key,
            [s.name for s in unit.pipeline.slots],
            revolutions=unit.pipeline.revolutions,
            last_timestamp=unit.last_timestamp,
        )
        latest = {name: asdict(value) for name, value in unit.latest.items()}
        self._metrics.board.restore(unit.key, latest, unit.pipeline.slots)

    def load(
        self,
        name: str,
        record: AssetRecord | None,
        *,
        channel: str = "",
        lock: threading.Lock | None = None,
    ) -> ServedAsset:
        """A channel of asset ``name`` from its stored record; `StateMismatchError` if it misfits.

        ``lock`` is the asset's (a non-default channel shares it); None makes one.
        """
        pipeline_config = self._config.pipeline_for(name)
        assert pipeline_config is not None
        pipeline = AssetPipeline(channel_key(name, channel), pipeline_config, self._host)
        identities = identify_pipeline(pipeline, self._host.registrations())
        state = None if record is None else record.state
        if record is not None:
            pipeline.revolutions = record.revolutions
        if state is not None:
            problems = mismatches(state, identities)
            if problems:
                raise StateMismatchError(self._config.state.path, problems)
            self._warn_on_plugin_versions(state, identities)
            pipeline.restore_state(state.pipeline_state())
            log.info(
                "asset %s: restored (%s, %d revolutions)",
                pipeline.asset,
                pipeline.phase.value,
                pipeline.revolutions,
            )
        restored = {s.name for s in pipeline.slots if s.detector.phase is Phase.MONITORING}
        return ServedAsset(
            name=name,
            pipeline=pipeline,
            identities=identities,
            last_sequence=None if record is None else record.last_sequence,
            samples_per_rev=None if state is None else state.samples_per_rev,
            last_timestamp=None if state is None else state.last_timestamp,
            lock=threading.Lock() if lock is None else lock,
            latest={}
            if state is None
            else {k: v for k, v in state.latest().items() if k in restored},
            channel=channel,
        )

    def _warn_on_plugin_versions(
        self, state: AssetState, identities: Sequence[SlotIdentity]
    ) -> None:
        for identity in identities:
            stored = state.slot(identity.name)
            if stored is not None and stored.plugin_version != identity.plugin_version:
                log.warning(
                    "asset %s: detector %s was learned with plugin %s version %s, now %s "
                    "(same parameters: the baseline is kept)",
                    state.asset,
                    identity.name,
                    identity.plugin,
                    stored.plugin_version,
                    identity.plugin_version,
                )

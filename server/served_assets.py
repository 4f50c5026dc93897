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

*Shared store.* On a database that replicas share (PostgreSQL,
`ServerConfig.state` ``shared``) nothing is served from a summary or cached
for the server's life: `take_over` acquires an asset and loads it fresh from
the store at every stream open, and `drop` forgets it when that stream ends
or its ownership is lost (`gearwatch.server.ingest`), since another replica
may commit it meanwhile.

*Start.* Building and restoring an asset's pipelines from its whole record
costs about 1.4 ms (the record's parts decoded, every detector built and
restored): 7 s for 5,000 assets. `ServedAssets.open_stored` serves the
stored assets from their rows' summaries instead (`StateSummary`: position,
life count, each detector's fingerprint, phase and latest results): it checks
every stored baseline against the configured detectors by fingerprint (a
mismatch refuses the start, as a whole restore would, with the same
message), puts each asset's series on the metrics board with its stored
values, and restores an asset's detectors when it is first used: its first
stream, or an operator action on it (`get`). Until then `waiting` lists it
with what status needs. An asset whose restore the summary cannot stand in
for (several channels stored, operating bins, detectors configured that its
record does not hold, no stored state) is restored at start, as before.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from gearwatch.plugins.detector import Phase
from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import CHANNEL_SEPARATOR, channel_key, split_channel_key
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.slots import BinnedSlot, DetectorSlot
from gearwatch.server.state import (
    AssetState,
    LatestResult,
    ParameterMismatch,
    SlotIdentity,
    StateMismatchError,
    capture,
    identify_pipeline,
    mismatches,
)
from gearwatch.server.state_summary import RecordSummary
from gearwatch.server.store import AssetRecord, StateStore

__all__ = ["ServedAsset", "ServedAssets", "WaitingAsset"]

log = logging.getLogger("gearwatch.server.ingest")


@dataclass(slots=True)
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


@dataclass(frozen=True, slots=True)
class WaitingAsset:
    """A served asset whose detectors are not restored yet: what its stored row says.

    ``record`` None: a configured asset the store holds nothing of.
    """

    name: str
    config: PipelineConfig
    record: RecordSummary | None

    @property
    def last_sequence(self) -> int | None:
        """The committed position (None: nothing committed)."""
        return None if self.record is None else self.record.last_sequence

    @property
    def revolutions(self) -> int:
        """Revolutions applied over the asset's life."""
        return 0 if self.record is None else self.record.revolutions

    @property
    def samples_per_rev(self) -> int | None:
        """The revolution length its detectors were started on (None: not known yet)."""
        state = None if self.record is None else self.record.state
        return None if state is None else state.samples_per_rev

    def detectors(self) -> list[tuple[str, Phase, float, LatestResult | None]]:
        """Each configured detector: name, phase, learning progress, latest results.

        As its restored slot would report them (`DetectorSlot.learning_progress`):
        1.0 once monitoring, learned / learn_revolutions while learning.
        """
        state = None if self.record is None else self.record.state
        stored = {} if state is None else {s.name: s for s in state.slots}
        learn = self.config.learn_revolutions if state is None else state.learn_revolutions
        out: list[tuple[str, Phase, float, LatestResult | None]] = []
        for spec in self.config.detectors:
            slot = stored.get(spec.name)
            if slot is None:
                out.append((spec.name, Phase.LEARNING, 0.0, None))
            elif slot.phase is Phase.MONITORING:
                out.append((spec.name, slot.phase, 1.0, slot.latest))
            else:
                out.append((spec.name, slot.phase, min(slot.learned / learn, 1.0), None))
        return out


class _StoredSlot(DetectorSlot):
    """A template slot with the learning progress a stored summary gives, for the board."""

    def __init__(self, template: DetectorSlot, progress: float) -> None:
        super().__init__(
            template.name, template.plugin, template.detector, template.learn_revolutions
        )
        self._progress = progress

    @property
    def learning_progress(self) -> float:
        """The stored slot's progress (1.0 once monitoring)."""
        return self._progress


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
        self._identities: dict[int, tuple[PipelineConfig, tuple[SlotIdentity, ...]]] = {}
        """The detectors' identities of each configured pipeline, by the config's id."""
        self._templates: dict[int, tuple[PipelineConfig, AssetPipeline]] = {}
        """One pipeline built per configured pipeline, for its slots' names and identities."""
        self._waiting: dict[str, WaitingAsset] = {}
        """Served assets whose detectors are not restored yet (`open_stored`)."""
        self._channels_stored: dict[str, list[str]] | None = None
        """The channels of each asset with a row in the store at start (`_stored_channels`)."""

    def _stored_channels(self, keys: Iterable[str] | None = None) -> dict[str, list[str]]:
        """The channels of each asset with a row in the store at start, by asset.

        Read once: from ``keys`` (the rows `open_stored` was given) or the store.
        """
        if self._channels_stored is None:
            found: dict[str, list[str]] = {}
            for key in self._store.assets() if keys is None else keys:
                asset, channel = split_channel_key(key)
                if channel:
                    found.setdefault(asset, []).append(channel)
            self._channels_stored = found
        return self._channels_stored

    def _channels_of(self, name: str) -> list[str]:
        """The channels ``name`` has rows for: read now on a shared store, else as at start.

        On a shared store another replica may have added a channel since
        this one started, so the rows are listed at every load.
        """
        if not self._config.state.shared:
            return self._stored_channels().get(name, [])
        keys = (split_channel_key(key) for key in self._store.assets())
        return [channel for asset, channel in keys if asset == name and channel]

    @staticmethod
    def is_channel_key(key: str) -> bool:
        """Whether a store key is a non-default channel's (``ASSET#CHANNEL``), not an asset."""
        return CHANNEL_SEPARATOR in key

    def peek(self, name: str) -> ServedAsset | None:
        """The asset ``name`` if it is loaded; never loads it."""
        with self._lock:
            return self._assets.get(name)

    def all(self) -> list[ServedAsset]:
        """Every loaded asset, sorted by id (`waiting` has the others)."""
        with self._lock:
            return sorted(self._assets.values(), key=lambda a: a.name)

    def waiting(self) -> list[WaitingAsset]:
        """The served assets not restored yet, sorted by id."""
        with self._lock:
            return [self._waiting[name] for name in sorted(self._waiting)]

    def is_waiting(self, name: str) -> bool:
        """Whether ``name`` is served but its detectors are not restored yet."""
        return self.waiting_asset(name) is not None

    def waiting_asset(self, name: str) -> WaitingAsset | None:
        """The asset ``name`` if it waits for its first use (`open_stored`); never restores it."""
        with self._lock:
            return self._waiting.get(name)

    def open_stored(
        self, summaries: Mapping[str, RecordSummary], configured: Iterable[str]
    ) -> None:
        """Serve every stored asset and every ``configured`` one, restoring only what must be.

        ``summaries`` are the store's rows by key (``load_summaries``). An
        asset the summary can stand in for waits for its first use (module
        docstring), its metric series on the board from its stored values;
        the others are restored now. A stored baseline learned under other
        parameters than configured refuses the start: `StateMismatchError`
        listing every one.
        """
        problems: list[ParameterMismatch] = []
        channels = self._stored_channels(summaries)
        names = {k for k in summaries if not self.is_channel_key(k)} | set(configured)
        for name in sorted(names):
            config = self._config.pipeline_for(name)
            if config is None:
                continue
            record = summaries.get(name)
            try:
                if name in channels or not self._wait(name, config, record):
                    self.get(name)
            except StateMismatchError as exc:
                problems.extend(exc.problems)
        if problems:
            raise StateMismatchError(self._config.state.where, problems)

    def check_stored(self, summaries: Mapping[str, RecordSummary]) -> None:
        """Refuse a start whose stored baselines misfit the configured detectors; serve none.

        A shared store's start (nothing is served before its stream opens):
        the same check as `open_stored`, by fingerprint, a row that differs
        restored once to name its differences, then forgotten.
        """
        problems: list[ParameterMismatch] = []
        for key, record in sorted(summaries.items()):
            name, channel = split_channel_key(key)
            config = self._config.pipeline_for(name)
            if config is None or record.state is None:
                continue
            template = self._template(config)
            stored = [(s.name, s.fingerprint) for s in record.state.slots]
            configured = [(i.name, i.fingerprint) for i in self.identities(template)]
            if stored == configured:
                continue
            try:
                self.load(name, self._store.load(key), channel=channel)
            except StateMismatchError as exc:
                problems.extend(exc.problems)
        if problems:
            raise StateMismatchError(self._config.state.where, problems)

    def _wait(self, name: str, config: PipelineConfig, record: RecordSummary | None) -> bool:
        """Make ``name`` wait for its first use, if its summary stands in for a restore."""
        template = self._template(config)
        if any(isinstance(slot, BinnedSlot) for slot in template.slots):
            return False
        names = [slot.name for slot in template.slots]
        state = None if record is None else record.state
        if record is not None:
            if state is None or [s.name for s in state.slots] != names:
                return False
            fingerprints = [i.fingerprint for i in self.identities(template)]
            if [s.fingerprint for s in state.slots] != fingerprints:
                return False  # restored now: its mismatch is reported with its differences
        waiting = WaitingAsset(name, config, record)
        with self._lock:
            if name in self._assets:
                return True
            self._waiting[name] = waiting
        self._show_waiting(waiting, template)
        return True

    def _template(self, config: PipelineConfig) -> AssetPipeline:
        cached = self._templates.get(id(config))
        if cached is not None and cached[0] is config:
            return cached[1]
        template = AssetPipeline("template", config, self._host)
        self._templates[id(config)] = (config, template)
        return template

    def _show_waiting(self, waiting: WaitingAsset, template: AssetPipeline) -> None:
        """A waiting asset's series on the board, as `_show` puts them after a restore."""
        state = None if waiting.record is None else waiting.record.state
        slots = {slot.name: slot for slot in template.slots}
        stored = [
            (_StoredSlot(slots[name], progress), latest)
            for name, _, progress, latest in waiting.detectors()
        ]
        self._metrics.board.ensure_asset(
            waiting.name,
            [slot.name for slot, _ in stored],
            revolutions=waiting.revolutions,
            last_timestamp=None if state is None else state.last_timestamp,
        )
        latest = {slot.name: value.values() for slot, value in stored if value is not None}
        self._metrics.board.restore(waiting.name, latest, [slot for slot, _ in stored])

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

    def take_over(self, name: str) -> ServedAsset | None:
        """Own ``name`` for a new stream on a shared store: acquire it, then load it fresh.

        Whatever this process held of the asset is dropped first: another
        replica may have committed since (`StateStore.acquire` waits for a
        commit of the previous owner under way, so the load after it sees
        every commit that owner acknowledged). None if ``name`` is not served.
        Raises `StoreError` if the store cannot acquire or load it.
        """
        if self._config.pipeline_for(name) is None:
            return None
        self.drop(name)
        self._store.acquire(name)
        return self.get(name)

    def drop(self, name: str) -> ServedAsset | None:
        """Forget ``name`` in memory (loaded or waiting); what was loaded, if anything.

        For a shared store, when the asset's stream ended or its ownership
        was lost: its next stream, here or on another replica, loads it from
        the store. The caller takes its series off the metrics board.
        """
        with self._lock:
            self._waiting.pop(name, None)
            return self._assets.pop(name, None)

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
            for channel in sorted(self._channels_of(name)):
                key = channel_key(name, channel)
                unit = self.load(name, self._store.load(key), channel=channel, lock=asset.lock)
                asset.channels[channel] = unit
            self._assets[name] = asset
            self._waiting.pop(name, None)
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
        latest = {name: value.values() for name, value in unit.latest.items()}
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
        identities = self.identities(pipeline)
        state = None if record is None else record.state
        if record is not None:
            pipeline.revolutions = record.revolutions
        if state is not None:
            problems = mismatches(state, identities)
            if problems:
                raise StateMismatchError(self._config.state.where, problems)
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

    def identities(self, pipeline: AssetPipeline) -> tuple[SlotIdentity, ...]:
        """The identities of ``pipeline``'s detectors, taken once per configured pipeline.

        An identity depends on the detector's configuration alone (its
        ``params()`` must not change after construction), so every asset of
        one pipeline configuration shares one tuple: taking it costs a
        signature inspection per detector (a fifth of a restore), and a
        tuple per asset would hold the same parameter dicts thousands of
        times.
        """
        config = pipeline.config
        cached = self._identities.get(id(config))
        if cached is not None and cached[0] is config:
            return cached[1]
        identities = identify_pipeline(pipeline, self._host.registrations())
        self._identities[id(config)] = (config, identities)
        return identities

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

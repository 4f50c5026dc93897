"""Ingest: valid frames of an asset → its pipeline → one commit → metrics.

This is the server's side of the stream (the `FrameSink` the gRPC servicer
calls) and its admin actions. Each asset has its own lock, so streams of
different assets run their detectors in parallel threads and never wait on
each other; two streams of the same asset are serialised.

A block is committed (pipeline state and highest sequence number in one
transaction) before `apply` returns, and the servicer acknowledges only after
that. If the commit fails, the asset's pipeline is reloaded from the last
committed state, so memory never runs ahead of the disk: the agent resends
and the revolutions are applied once.

What is committed is one `gearwatch.server.state.AssetState` per asset. On
start, every stored asset is checked against its configured detectors: a
baseline learned under other parameters (its fingerprint differs) stops the
server with `StateMismatchError`, naming asset, detector and the differing keys,
rather than being applied or silently re-learnt. A re-learn forgets the
stored state in one transaction and starts from a fresh record in memory
(learning phase, no S_d, no C_dd). An imported baseline (`Ingest.import_baseline`,
commissioning on a known-good recording) is checked in full, then committed
like a block before it replaces the asset's state in memory.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from gearwatch.plugins.detector import Phase
from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.baseline import decode_baseline, restore_baseline
from gearwatch.server.config import ServerConfig
from gearwatch.server.detector_runner import (
    DEFAULT_DEADLINE_SECONDS,
    DeadlineExceededError,
    DeadlineNotStartedError,
    DetectorRunner,
)
from gearwatch.server.evidence import EvidenceStore
from gearwatch.server.frames import Rejection, ValidFrame
from gearwatch.server.grpc_errors import AssetNotFoundError, FailedPreconditionError
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import AssetPipeline, OperatingValues, Scored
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

__all__ = ["Ingest"]

log = logging.getLogger(__name__)


@dataclass
class _Asset:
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

    def record(self) -> AssetState:
        """The record to commit for the asset as it is now."""
        return capture(
            self.pipeline,
            self.identities,
            latest=self.latest,
            samples_per_rev=self.samples_per_rev,
            last_timestamp=self.last_timestamp,
        )


class Ingest:
    """The per-asset pipelines of a server, their persistence and their metrics.

    Parameters
    ----------
    config : ServerConfig
        Which assets are served, with which pipeline.
    store : StateStore
        Where each asset's state and last sequence number are committed.
    metrics : ServerMetrics
        The exposition the results go to.
    host : PluginHost
        Builds the detectors.
    runner : DetectorRunner or None
        Where batches' detector work runs (default: one worker per core),
        each batch within ``deadline`` seconds. Bounding the workers keeps a
        thousand stream threads from trading the GIL; the commit is waited
        for outside it, so every asset whose batch is done joins the next
        group commit.
    deadline : float
        Seconds a batch's detector work may take. A detector that overruns
        is quarantined on that asset (logged once, counted in
        ``gearwatch_detector_errors_total``, skipped until the server
        restarts or the asset re-learns); the asset's pipeline is restored
        from its last commit and the batch runs again without it, so the
        batch is acknowledged after one deadline and no other asset waits.
    """

    def __init__(
        self,
        config: ServerConfig,
        store: StateStore,
        metrics: ServerMetrics,
        host: PluginHost,
        *,
        runner: DetectorRunner | None = None,
        deadline: float = DEFAULT_DEADLINE_SECONDS,
    ) -> None:
        self._config = config
        self._runner = runner or DetectorRunner()
        self._deadline = deadline
        self._store = store
        self._metrics = metrics
        self._host = host
        self._evidence = EvidenceStore()  # in memory only: gearwatch.server.evidence
        self._assets: dict[str, _Asset] = {}
        self._registry_lock = threading.Lock()
        refused: list[StateMismatchError] = []
        for asset in sorted(set(config.assets) | set(store.assets())):
            if config.pipeline_for(asset) is not None:
                try:
                    self._asset(asset)
                except StateMismatchError as exc:
                    refused.append(exc)
        if refused:
            raise StateMismatchError(config.state.path, [p for e in refused for p in e.problems])

    # -- loading -------------------------------------------------------------------

    def _asset(self, name: str) -> _Asset | None:
        """The served asset ``name``, loading it from the store on first use."""
        with self._registry_lock:
            asset = self._assets.get(name)
            if asset is not None:
                return asset
            pipeline_config = self._config.pipeline_for(name)
            if pipeline_config is None:
                return None
            asset = self._load(name, self._store.load(name))
            self._assets[name] = asset
        self._metrics.board.ensure_asset(
            name,
            [s.name for s in asset.pipeline.slots],
            revolutions=asset.pipeline.revolutions,
            last_timestamp=asset.last_timestamp,
        )
        latest = {name: asdict(value) for name, value in asset.latest.items()}
        self._metrics.board.restore(name, latest, asset.pipeline.slots)
        return asset

    def _load(self, name: str, record: AssetRecord | None) -> _Asset:
        """The asset ``name`` from its stored record; `StateMismatchError` if it does not fit."""
        pipeline_config = self._config.pipeline_for(name)
        assert pipeline_config is not None
        pipeline = AssetPipeline(name, pipeline_config, self._host)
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
                name,
                pipeline.phase.value,
                pipeline.revolutions,
            )
        restored = {s.name for s in pipeline.slots if s.detector.phase is Phase.MONITORING}
        return _Asset(
            name=name,
            pipeline=pipeline,
            identities=identities,
            last_sequence=None if record is None else record.last_sequence,
            samples_per_rev=None if state is None else state.samples_per_rev,
            last_timestamp=None if state is None else state.last_timestamp,
            lock=threading.Lock(),
            latest={}
            if state is None
            else {k: v for k, v in state.latest().items() if k in restored},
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

    def close(self) -> None:
        """Stop the detector workers once their current batch is done (the server stops)."""
        self._runner.close()

    # -- FrameSink ---------------------------------------------------------------------

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        """Last committed sequence per served asset; refused assets are left out."""
        positions: dict[str, int | None] = {}
        for name in assets:
            asset = self._asset(name)
            if asset is None:
                log.warning("asset %s refused: not configured and unknown assets are refused", name)
                continue
            with asset.lock:
                positions[name] = asset.last_sequence
        return positions

    def samples_per_rev(self, asset: str) -> int | None:
        """The revolution length the asset's detectors were started on, if known."""
        served = self._assets.get(asset)
        return None if served is None else served.samples_per_rev

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        """Run the frames through the asset's pipeline, commit, record metrics.

        Frames whose sequence number is already committed are skipped (a
        resend after a lost ack), so each revolution changes state once.
        """
        served = self._asset(asset)
        if served is None:
            raise KeyError(f"asset {asset!r} is not served")
        started = time.monotonic()
        with served.lock:
            fresh = [
                f
                for f in frames
                if served.last_sequence is None or f.sequence > served.last_sequence
            ]
            if not fresh:
                return served.last_sequence if served.last_sequence is not None else -1
            last = fresh[-1]
            try:
                done = self._run_detectors(served, fresh)
                self._store.commit(asset, last.sequence, done.state, served.pipeline.revolutions)
            except Exception:
                log.exception("asset %s: batch not committed; reloading the committed state", asset)
                self._reload(served)
                raise
            served.latest = done.latest
            served.samples_per_rev = done.state.samples_per_rev
            served.last_timestamp = last.timestamp
            served.last_sequence = last.sequence
            scored = done.scored
            self._evidence.observe(asset, served.pipeline, scored, fresh)
            self._metrics.board.record(
                asset, scored, served.pipeline.slots, served.pipeline.revolutions, last.timestamp
            )
            faults = served.pipeline.last_faults
            if faults is not None and faults.faulty:
                self._metrics.board.sensor_faults(asset, faults.counts())
        self._metrics.observe_latency(time.monotonic() - started)
        return last.sequence

    def _run_detectors(self, served: _Asset, fresh: Sequence[ValidFrame]) -> _Computed:
        """The batch's results and record, computed on a runner worker within the deadline.

        A detector that overruns is quarantined (`_quarantine`) and the batch
        runs again on the restored pipeline; so does a batch that waited its
        whole deadline for a worker (the overrunning ones have been replaced).
        """
        for _ in range(len(served.pipeline.slots) + _WAIT_RETRIES + 1):
            pipeline, latest = served.pipeline, served.latest
            try:
                work = functools.partial(_compute, pipeline, served.identities, latest, fresh)
                return self._runner.run(work, deadline=self._deadline)
            except DeadlineNotStartedError:
                continue
            except DeadlineExceededError:
                self._quarantine(served, pipeline.running)
        raise DeadlineExceededError(f"asset {served.name!r}: no detector work finished in time")

    def _quarantine(self, served: _Asset, hung: str | None) -> None:
        """Take ``hung`` out of the asset's pipeline, restored from its last commit.

        The overrunning call still holds the old pipeline, so it is given up
        whole: the new one has every other detector as last committed, and
        carries the error counts on (a counter must not go back).
        """
        old = served.pipeline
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
        restored = self._load(served.name, self._store.load(served.name)).pipeline
        restored.quarantined = old.quarantined | {hung}
        for before, after in zip(old.slots, restored.slots, strict=True):
            after.errors, after.last_error = before.errors, before.last_error
            if after.name == hung:
                after.errors += 1
                after.last_error = f"timeout: overran the batch deadline of {self._deadline:g} s"
        served.pipeline = restored

    def _reload(self, served: _Asset) -> None:
        fresh = self._load(served.name, self._store.load(served.name))
        fresh.pipeline.quarantined = served.pipeline.quarantined
        served.pipeline = fresh.pipeline
        served.last_sequence = fresh.last_sequence
        served.samples_per_rev = fresh.samples_per_rev
        served.last_timestamp = fresh.last_timestamp
        served.latest = fresh.latest

    def reject(self, rejection: Rejection) -> None:
        """Count a rejected frame (under its asset if served, else ``_unknown``)."""
        asset = rejection.asset if rejection.asset in self._assets else "_unknown"
        self._metrics.board.reject(asset, rejection.reason.value)
        log.info(
            "rejected frame %s/%d: %s (%s)",
            rejection.asset,
            rejection.sequence,
            rejection.reason.value,
            rejection.message,
        )

    def report_gap(self, asset: str, first: int, last: int, reason: str) -> int:
        """Count the numbers an agent lost and commit ``last`` as the asset's position.

        Numbers at or below the committed position are not lost (the server
        has them, or counted them when the gap came the first time); the rest
        are counted in ``gearwatch_frames_dropped_total{asset,reason}`` once
        the new position is committed, with the detector state unchanged.
        """
        served = self._asset(asset)
        if served is None:
            raise KeyError(f"asset {asset!r} is not served")
        with served.lock:
            committed = served.last_sequence
            start = first if committed is None else max(first, committed + 1)
            if start > last:
                return -1 if committed is None else committed
            self._store.commit(asset, last, served.record(), served.pipeline.revolutions)
            served.last_sequence = last
        self._metrics.board.drop(asset, reason, last - start + 1)
        log.warning(
            "asset %s: %d revolutions lost before reaching the server (%s): sequence numbers "
            "%d to %d",
            asset,
            last - start + 1,
            reason,
            start,
            last,
        )
        return last

    def agent_connected(self, delta: int) -> None:
        """Track connected agents for the ``gearwatch_connected_agents`` gauge."""
        self._metrics.board.agents(delta)

    # -- admin ---------------------------------------------------------------------------

    def relearn(self, asset: str) -> bool:
        """Start the asset's detectors learning anew (after a repair); keep its sequence.

        The stored state is dropped in one commit (sequence number and life
        count kept; the next block commits a fresh record), and the state in
        memory is replaced by a fresh one (every detector learning, no S_d, no
        C_dd, no latest results): neither status nor metrics, nor a restart,
        show anything learned before.
        False if the server has never seen ``asset`` (a typo must not create one).
        """
        if asset not in self._assets and self._store.load(asset) is None:
            return False
        served = self._asset(asset)
        if served is None:
            return False
        with served.lock:
            revolutions = served.pipeline.revolutions
            pipeline_config = self._config.pipeline_for(asset)
            assert pipeline_config is not None
            pipeline = AssetPipeline(asset, pipeline_config, self._host)
            pipeline.revolutions = revolutions
            identities = identify_pipeline(pipeline, self._host.registrations())
            self._store.forget_state(asset)  # one transaction; sequence and life count kept
            served.pipeline = pipeline
            served.identities = identities
            served.samples_per_rev = None
            served.latest = {}
        self._metrics.board.remove_asset(asset)
        self._metrics.board.ensure_asset(
            asset,
            [s.name for s in served.pipeline.slots],
            revolutions=revolutions,
            last_timestamp=served.last_timestamp,
            bins=served.pipeline.bin_labels(),
        )
        log.warning("asset %s: re-learning on operator request", asset)
        return True

    def import_baseline(self, asset: str, baseline: bytes) -> tuple[str, ...]:
        """Commission ``asset`` on a baseline file's bytes: it monitors from its next revolution.

        Everything is checked before anything changes: the file's checksum and
        version, then its fit to the asset's configured pipeline and revolution
        length (`gearwatch.server.baseline.restore_baseline`, into a new
        pipeline). Then, under the asset's lock, the new state is committed at
        the asset's committed sequence number, as a block's would be, so a
        restart keeps it; only after the commit does memory change. What a
        re-learn resets is reset (latest results: no S_d or C_dd until the next
        revolution); the sequence number and life revolutions are kept.
        Returns the detectors that took the baseline, in pipeline order.

        Raises
        ------
        AssetNotFoundError
            If the server does not serve ``asset`` (a typo must not create one).
        FailedPreconditionError
            If ``asset`` has committed no frame yet: the store keeps an asset's
            state with its committed sequence number, and inventing one would
            drop a frame the agent has not sent.
        gearwatch.server.baseline.BaselineError
            If the bytes are not a valid baseline, or it does not fit (why).
        """
        with self._registry_lock:
            served = self._assets.get(asset)
        pipeline_config = self._config.pipeline_for(asset)
        if served is None or pipeline_config is None:
            raise AssetNotFoundError(f"no asset {asset!r} on this server")
        where = f"the baseline for asset {asset!r}"
        learned = decode_baseline(baseline, where)
        with served.lock:
            if served.last_sequence is None:
                raise FailedPreconditionError(
                    f"asset {asset!r} has committed no frame yet, and the state file keeps a "
                    "baseline with the asset's committed position: start its agent, then import "
                    "(what it learns meanwhile is replaced)"
                )
            pipeline = AssetPipeline(asset, pipeline_config, self._host)
            restored = restore_baseline(
                learned,
                pipeline,
                self._host.registrations(),
                where=where,
                samples_per_rev=served.samples_per_rev,
            )
            pipeline.revolutions = served.pipeline.revolutions
            identities = identify_pipeline(pipeline, self._host.registrations())
            record = capture(
                pipeline,
                identities,
                latest={},
                samples_per_rev=learned.samples_per_rev,
                last_timestamp=served.last_timestamp,
            )
            self._store.commit(asset, served.last_sequence, record, pipeline.revolutions)
            served.pipeline = pipeline
            served.identities = identities
            served.samples_per_rev = learned.samples_per_rev
            served.latest = {}
            self._reset_board(served)
        log.warning(
            "asset %s: baseline imported, monitoring from the next revolution: %s%s%s",
            asset,
            learned.describe(),
            f"; not run here (ignored): {', '.join(restored.ignored)}" if restored.ignored else "",
            "".join(f"; {note}" for note in restored.notes),
        )
        return restored.detectors

    def _reset_board(self, served: _Asset) -> None:
        """The asset's metrics as after a restart on its new state (counters start again)."""
        self._metrics.board.remove_asset(served.name)
        self._metrics.board.ensure_asset(
            served.name,
            [s.name for s in served.pipeline.slots],
            revolutions=served.pipeline.revolutions,
            last_timestamp=served.last_timestamp,
        )
        self._metrics.board.restore(served.name, {}, served.pipeline.slots)

    def evidence(self, asset: str) -> list[bytes] | None:
        """The asset's kept evidence (`gearwatch.server.evidence`); None if it is not served."""
        with self._registry_lock:
            if asset not in self._assets:
                return None
        return self._evidence.records(asset)

    def status(self) -> list[AssetStatusData]:
        """A snapshot of every served asset, sorted by id."""
        with self._registry_lock:
            assets = sorted(self._assets.values(), key=lambda a: a.name)
        rows = []
        for a in assets:
            with a.lock:
                detectors = tuple(
                    DetectorStatusData(
                        name=s.name,
                        phase=s.detector.phase.value,
                        learning_progress=s.learning_progress,
                        threshold=_or_nan(_get(a.latest.get(s.name), "threshold")),
                        cdd=int(_get(a.latest.get(s.name), "cdd") or 0),
                    )
                    for s in a.pipeline.slots
                )
                rows.append(
                    AssetStatusData(a.name, a.last_sequence, a.pipeline.revolutions, detectors)
                )
        return rows


_WAIT_RETRIES = 2
"""Times a batch may wait a whole deadline for a worker before its stream fails."""


@dataclass(frozen=True)
class _Computed:
    """What a batch's detector work gives: its results, latest values and record."""

    scored: list[Scored]
    latest: dict[str, LatestResult]
    state: AssetState


def _compute(
    pipeline: AssetPipeline,
    identities: Sequence[SlotIdentity],
    latest: dict[str, LatestResult],
    fresh: Sequence[ValidFrame],
) -> _Computed:
    """Run ``fresh`` through ``pipeline`` and capture the record (on a runner worker).

    It changes nothing but ``pipeline``: if it overruns, the caller drops the
    pipeline and nothing else holds what it was doing.
    """
    block = np.stack([f.samples for f in fresh])
    speed, load = _operating_state(fresh) if pipeline.binned else (None, None)
    scored = pipeline.process(block, speed_rpm=speed, load=load)
    latest = _latest_values(latest, scored, pipeline.stale_latest())
    state = capture(
        pipeline,
        identities,
        latest=latest,
        samples_per_rev=int(block.shape[1]),
        last_timestamp=fresh[-1].timestamp,
    )
    return _Computed(scored, latest, state)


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
            score=_finite(results.score[-1]),
            threshold=_finite(results.threshold),
            residual_variance=None if residual is None else _finite(residual[-1]),
        )
    for name in stale:
        latest.pop(name, None)
    return latest


def _operating_state(frames: Sequence[ValidFrame]) -> tuple[OperatingValues, OperatingValues]:
    """Each frame's speed and load as arrays, NaN where the frame carried none."""
    speed = [np.nan if f.speed_rpm is None else f.speed_rpm for f in frames]
    load = [np.nan if f.load is None else f.load for f in frames]
    return np.array(speed, dtype=np.float64), np.array(load, dtype=np.float64)


def _get(latest: LatestResult | None, name: str) -> float | None:
    return None if latest is None else getattr(latest, name)


def _finite(value: float) -> float | None:
    """A float for strict JSON: NaN and Inf become None."""
    value = float(value)
    return value if np.isfinite(value) else None


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)

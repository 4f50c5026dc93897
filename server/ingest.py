"""Ingest: valid frames of an asset → its pipeline → one commit → metrics.

This is the server's side of the stream (the `FrameSink` the gRPC servicer
calls). Each asset has its own lock, so streams of different assets run
their detectors in parallel threads and never wait on each other; two
streams of the same asset are serialised. The operator actions are
`gearwatch.server.ingest_admin`'s, the shared store's acquisition and
release `gearwatch.server.ingest_shared`'s, each built on this sink's parts.

A block is committed (pipeline state and highest sequence number in one
transaction) before `apply` returns, and the servicer acknowledges only after
that. If the commit fails, the asset's pipeline is reloaded from the last
committed state, so memory never runs ahead of the disk: the agent resends
and the revolutions are applied once. A full disk fails the commit with
`StoreFullError` (UNAVAILABLE to the agent, which retries), counted and
logged once per episode (`gearwatch.server.store_errors`).

Before frames reach the pipeline, their revolution length is checked under
the asset's lock (`gearwatch.server.length_guard`): the asset's own, or for a
new asset one within its resource budget (`gearwatch.server.budget`); the
first batch committed fixes it. The detector work runs in pieces of bounded
size on the shared workers, an overrunning detector quarantined
(`gearwatch.server.ingest_detectors`), so no asset's long revolutions hold
another's batch for more than a piece.

What is committed is one `gearwatch.server.state.AssetState` per asset. On
start, every stored asset is checked against its configured detectors: a
baseline learned under other parameters (its fingerprint differs) stops the
server with `StateMismatchError`, naming asset, detector and the differing keys,
rather than being applied or silently re-learnt.

*Channels.* An asset may stream several vibration channels
(`gearwatch.v1.Frame.channel`): each has its own pipeline
(`gearwatch.server.served_assets`), length check and budget, and a batch's
frames are run per channel and committed in one transaction, every channel's
row with the asset's highest sequence number, so exactly-once and
commit-before-ack hold across channels.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.batch_work import Computed
from gearwatch.server.config import ServerConfig
from gearwatch.server.detector_runner import DEFAULT_DEADLINE_SECONDS, DetectorRunner
from gearwatch.server.evidence import EvidenceStore
from gearwatch.server.frames import (
    Rejection,
    RejectReason,
    ValidFrame,
    channel_key,
    split_channel_key,
)
from gearwatch.server.grpc_errors import FramesRefusedError
from gearwatch.server.ingest_admin import AssetAdmin, is_served
from gearwatch.server.ingest_detectors import DetectorWork
from gearwatch.server.ingest_shared import StreamHolds
from gearwatch.server.length_guard import LengthGuard
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.served_assets import ServedAsset, ServedAssets
from gearwatch.server.state import AssetState
from gearwatch.server.store import StateStore
from gearwatch.server.store_errors import StoreErrorLog
from gearwatch.server.store_postgres_fence import OwnershipLostError

__all__ = ["Ingest"]

log = logging.getLogger(__name__)

_T = TypeVar("_T")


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
        A batch's work runs in pieces of bounded size
        (`gearwatch.server.batch_work`), each with this deadline.
    store_errors : callable or None
        Called with the reason of every failed commit (``disk_full`` or
        ``other``): the ``inc`` of ``gearwatch_store_errors_total{reason}``
        (`gearwatch.server.store_errors`).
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
        store_errors: Callable[[str], None] | None = None,
    ) -> None:
        self._config = config
        self._lengths = LengthGuard(
            config.asset_budget,
            host,
            functools.partial(self._runner_call, deadline=deadline),
        )
        self._store_errors = StoreErrorLog(store_errors)
        self._runner = runner or DetectorRunner()
        self._store = store
        self._metrics = metrics
        self._evidence = EvidenceStore()  # in memory only: gearwatch.server.evidence
        self._served = ServedAssets(config, store, metrics, host)
        self.shared = config.state.shared
        """A store replicas share (PostgreSQL): assets are acquired and loaded per stream."""
        self._holds = StreamHolds(config, self._served, metrics.board, shared=self.shared)
        self._detectors = DetectorWork(self._runner, deadline, self._load)
        self._admin = AssetAdmin(
            config=config,
            store=store,
            board=metrics.board,
            host=host,
            served=self._served,
            evidence=self._evidence,
            holds=self._holds,
            commit=self._commit,
        )
        if self.shared:
            # nothing served before its stream opens (another replica may own it); a baseline
            # of other parameters still refuses the start
            self._served.check_stored(store.load_summaries())
        else:
            # every stored and configured asset served from its row's summary, its detectors
            # restored on first use (gearwatch.server.served_assets); a baseline of other
            # parameters refuses the start
            self._served.open_stored(store.load_summaries(), configured=config.assets)

    def _runner_call(self, call: Callable[[], _T], *, deadline: float) -> _T:
        return self._runner.run(call, deadline=deadline)

    def close(self) -> None:
        """Stop the detector workers once their current batch is done (the server stops)."""
        self._runner.close()

    # -- FrameSink ---------------------------------------------------------------------

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        """Last committed sequence per served asset; refused assets are left out.

        On a shared store each asset is acquired (its epoch bumped: a former
        owner's later commits are refused) and then loaded from the store,
        never from this process's memory; `release` lets it go when the
        stream ends.
        """
        positions: dict[str, int | None] = {}
        for name in assets:
            asset = self._holds.take_over(name) if self.shared else self._served.get(name)
            if asset is None:
                log.warning("asset %s refused: not configured and unknown assets are refused", name)
                continue
            with asset.lock:
                positions[name] = asset.last_sequence
        return positions

    def release(self, asset: str) -> None:
        """A stream of ``asset`` ended: on a shared store, drop it once no stream holds it.

        Dropped from memory and from the metrics but for its flat life
        revolutions (`ResultsBoard.retire`): its next stream, here or on
        another replica, acquires and loads it. Nothing on an SQLite store,
        whose assets stay served for the server's life.
        """
        self._holds.release(asset)

    def forget_uncommitted(self, asset: str) -> None:
        """Forget an asset whose stream ended with nothing committed (`ServedAssets`)."""
        self._served.forget_uncommitted(asset)

    def samples_per_rev(self, asset: str) -> int | None:
        """The revolution length a channel's detectors were started on, if known.

        ``asset`` is the channel's key (`gearwatch.server.frames.channel_key`).
        """
        name, channel = split_channel_key(asset)
        served = self._served.peek(name)
        if served is None:  # not restored yet: what its row says (it has no other channel)
            waiting = self._served.waiting_asset(name)
            return None if waiting is None or channel else waiting.samples_per_rev
        unit = served.channels.get(channel) if channel else served
        return None if unit is None else unit.samples_per_rev

    def channels(self, asset: str) -> frozenset[str]:
        """The channels ``asset`` has on this server ("" once its default one has a frame)."""
        served = self._served.peek(asset)
        if served is None:  # not restored yet: its default channel, once it had a frame
            waiting = self._served.waiting_asset(asset)
            known = waiting is not None and waiting.samples_per_rev is not None
            return frozenset({""}) if known else frozenset()
        with served.lock:
            return _channels_of(served)

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        """Run the frames through the asset's pipeline, commit, record metrics.

        Frames whose sequence number is already committed are skipped (a
        resend after a lost ack), so each revolution changes state once.
        """
        served = self._served.get(asset)
        if served is None:
            raise KeyError(f"asset {asset!r} is not served")
        started = time.monotonic()
        try:
            top, committed = self._apply_locked(served, frames)
        except OwnershipLostError:
            self._holds.lost(asset)
            raise
        if committed:
            self._metrics.observe_latency(time.monotonic() - started)
        return top

    def _apply_locked(self, served: ServedAsset, frames: Sequence[ValidFrame]) -> tuple[int, bool]:
        """`apply` under the asset's lock: the position, and whether this batch committed."""
        asset = served.name
        with served.lock:
            by_channel: dict[str, list[ValidFrame]] = {}
            for f in frames:
                by_channel.setdefault(f.channel, []).append(f)
            self._check_channel_count(served, by_channel, frames)
            # The length first: a frame of another length is not one already committed.
            pipeline_config = self._config.pipeline_for(asset)
            assert pipeline_config is not None
            for channel, own in by_channel.items():
                unit = served.channels.get(channel) if channel else served
                established = None if unit is None else unit.samples_per_rev
                key = channel_key(asset, channel)
                self._lengths.check(key, established, pipeline_config, own)
            last = served.last_sequence
            work = [
                (self._served.channel(served, channel), fresh)
                for channel, own in by_channel.items()
                if (fresh := [f for f in own if last is None or f.sequence > last])
            ]
            if not work:
                return (last if last is not None else -1), False
            top = max(fresh[-1].sequence for _, fresh in work)
            done = self._commit_batch(served, work, top)
            for (unit, fresh), computed in zip(work, done, strict=True):
                self._applied(unit, computed, fresh)
            for unit in served.every_channel():
                unit.last_sequence = top
            if served.channels:
                newest = max(fresh[-1].timestamp for _, fresh in work)
                self._metrics.board.heard(asset, newest)
        return top, True

    def _check_channel_count(
        self,
        served: ServedAsset,
        by_channel: dict[str, list[ValidFrame]],
        frames: Sequence[ValidFrame],
    ) -> None:
        """Refuse the batch whole if it would give the asset more channels than its budget.

        The stream's validator rejects such frames one by one when the
        servicer gives it `channels` (`gearwatch.server.frames.StreamValidator`);
        this is the sink's own guard, so no stream can grow an asset past its cap.
        """
        cap = self._config.asset_budget.max_channels
        known = _channels_of(served)
        new = [c for c in by_channel if c not in known]
        if len(known) + len(new) <= cap:
            return
        allowed = set(new[: max(0, cap - len(known))])
        over = sorted(c for c in new if c not in allowed)
        message = (
            f"channels {over} would take asset {served.name!r} above the {cap} channels the "
            "server allows (asset_budget.max_channels)"
        )
        rejections = tuple(
            Rejection(
                f.asset,
                f.sequence,
                RejectReason.TOO_MANY_CHANNELS,
                message if f.channel in over else f"refused with its batch: {message}",
                f.channel,
            )
            for f in frames
        )
        raise FramesRefusedError(f"asset {served.name!r}: {message}", rejections)

    def _commit_batch(
        self,
        served: ServedAsset,
        work: Sequence[tuple[ServedAsset, Sequence[ValidFrame]]],
        top: int,
    ) -> list[Computed]:
        """Run each channel's detectors and commit them all at ``top``; on failure reload them.

        The asset's own row carries its position: it is written with the
        channels' even when its default channel had no frame in the batch.
        """
        try:
            done = [self._detectors.run(unit, fresh) for unit, fresh in work]
            records = [
                (unit.key, top, computed.state, unit.pipeline.revolutions)
                for (unit, _), computed in zip(work, done, strict=True)
            ]
            if all(unit is not served for unit, _ in work):
                records.insert(0, (served.key, top, served.record(), served.pipeline.revolutions))
            self._commit_rows(served.name, records)
        except OwnershipLostError:
            raise  # the asset is dropped (`apply`): the new owner's state is not this one's
        except Exception:
            for unit in {id(u): u for u in [served, *(u for u, _ in work)]}.values():
                self._reload(unit)
            raise
        return done

    def _commit_rows(self, asset: str, records: list[tuple[str, int, AssetState, int]]) -> None:
        """The rows of one asset's batch in one transaction (`_commit` for one row)."""
        if len(records) == 1:
            self._commit(*records[0])
            return
        try:
            self._store.commit_rows(records)
        except Exception as exc:
            self._store_errors.failed(asset, exc)
            raise
        self._store_errors.succeeded()

    def _commit(self, asset: str, sequence: int, state: AssetState, revolutions: int) -> None:
        """`StateStore.commit`, its failures counted and logged once per episode."""
        try:
            self._store.commit(asset, sequence, state, revolutions)
        except Exception as exc:
            self._store_errors.failed(asset, exc)
            raise
        self._store_errors.succeeded()

    def _applied(self, served: ServedAsset, done: Computed, fresh: Sequence[ValidFrame]) -> None:
        """Memory, evidence and metrics after the batch's commit (under the asset's lock)."""
        last = fresh[-1]
        served.latest = done.latest
        served.samples_per_rev = done.state.samples_per_rev
        served.last_timestamp = last.timestamp
        served.last_sequence = last.sequence
        self._evidence.observe(served.key, served.pipeline, done.scored, fresh)
        slots, revolutions = served.pipeline.slots, served.pipeline.revolutions
        self._metrics.board.record(served.key, done.scored, slots, revolutions, last.timestamp)
        faults = served.pipeline.last_faults
        if faults is not None and faults.faulty:
            self._metrics.board.sensor_faults(served.key, faults.counts())

    def _load(self, unit: ServedAsset) -> ServedAsset:
        """A channel as last committed (a fresh one if it never was)."""
        record = self._store.load(unit.key)
        return self._served.load(unit.name, record, channel=unit.channel, lock=unit.lock)

    def _reload(self, served: ServedAsset) -> None:
        fresh = self._load(served)
        fresh.pipeline.quarantined = served.pipeline.quarantined
        served.pipeline = fresh.pipeline
        served.last_sequence = fresh.last_sequence
        served.samples_per_rev = fresh.samples_per_rev
        served.last_timestamp = fresh.last_timestamp
        served.latest = fresh.latest

    def reject(self, rejection: Rejection) -> None:
        """Count a rejected frame (under its asset if served, else ``_unknown``)."""
        asset = rejection.asset if is_served(self._served, rejection.asset) else "_unknown"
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
        served = self._served.get(asset)
        if served is None:
            raise KeyError(f"asset {asset!r} is not served")
        try:
            with served.lock:
                committed = served.last_sequence
                start = first if committed is None else max(first, committed + 1)
                if start > last:
                    return -1 if committed is None else committed
                self._commit(asset, last, served.record(), served.pipeline.revolutions)
                served.last_sequence = last
        except OwnershipLostError:
            self._holds.lost(asset)
            raise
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

    # -- admin: `gearwatch.server.ingest_admin` ---------------------------------------------

    def relearn(self, asset: str) -> bool:
        """Start the asset's detectors learning anew, its sequence kept (`AssetAdmin.relearn`)."""
        return self._admin.relearn(asset)

    def reset_numbering(self, asset: str) -> bool:
        """Forget the asset's committed position (`AssetAdmin.reset_numbering`)."""
        return self._admin.reset_numbering(asset)

    def export_baseline(self, asset: str) -> bytes | None:
        """The asset's learned state as baseline-file bytes (`AssetAdmin.export_baseline`)."""
        return self._admin.export_baseline(asset)

    def import_baseline(self, asset: str, baseline: bytes) -> tuple[str, ...]:
        """Commission ``asset`` on a baseline file's bytes (`AssetAdmin.import_baseline`)."""
        return self._admin.import_baseline(asset, baseline)

    def evidence(self, asset: str) -> list[bytes] | None:
        """The asset's kept evidence; None if it is not served (`AssetAdmin.evidence`)."""
        return self._admin.evidence(asset)

    def status(self) -> list[AssetStatusData]:
        """A snapshot of every served asset, sorted by id (`AssetAdmin.status`)."""
        return self._admin.status()


def _channels_of(served: ServedAsset) -> frozenset[str]:
    """The channels of a served asset whose lock the caller holds ("" once the default has one)."""
    default = {""} if served.samples_per_rev is not None else set()
    return frozenset(default | set(served.channels))

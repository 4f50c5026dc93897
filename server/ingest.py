"""Ingest: valid frames of an asset → its pipeline → one commit → metrics.

This is the server's side of the stream (the `FrameSink` the gRPC servicer
calls) and its admin actions. Each asset has its own lock, so streams of
different assets run their detectors in parallel threads and never wait on
each other; two streams of the same asset are serialised.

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
size on the shared workers (`gearwatch.server.batch_work`), so no asset's
long revolutions hold another's batch for more than a piece.

What is committed is one `gearwatch.server.state.AssetState` per asset. On
start, every stored asset is checked against its configured detectors: a
baseline learned under other parameters (its fingerprint differs) stops the
server with `StateMismatchError`, naming asset, detector and the differing keys,
rather than being applied or silently re-learnt. A re-learn forgets the
stored state in one transaction and starts from a fresh record in memory
(learning phase, no S_d, no C_dd). An imported baseline (`Ingest.import_baseline`,
commissioning on a known-good recording) is checked in full, then committed
like a block before it replaces the asset's state in memory.

*Channels.* An asset may stream several vibration channels
(`gearwatch.v1.Frame.channel`): each has its own pipeline
(`gearwatch.server.served_assets`), length check and budget, and a batch's
frames are run per channel and committed in one transaction, every channel's
row with the asset's highest sequence number, so exactly-once and
commit-before-ack hold across channels. Re-learn, numbering reset, status and
evidence act on every channel of the asset; an imported baseline (one
pipeline's) goes to the default channel.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

from gearwatch.plugins.detector import Phase
from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.baseline import (
    BaselineError,
    capture_baseline,
    decode_baseline,
    encode_baseline,
    restore_baseline,
)
from gearwatch.server.batch_work import Computed, pieces, process_last_piece, process_piece
from gearwatch.server.config import ServerConfig
from gearwatch.server.detector_runner import (
    DEFAULT_DEADLINE_SECONDS,
    DeadlineExceededError,
    DeadlineNotStartedError,
    DetectorRunner,
)
from gearwatch.server.evidence import EvidenceStore
from gearwatch.server.frames import (
    Rejection,
    RejectReason,
    ValidFrame,
    channel_key,
    split_channel_key,
)
from gearwatch.server.grpc_errors import (
    AssetNotFoundError,
    FailedPreconditionError,
    FramesRefusedError,
)
from gearwatch.server.length_guard import LengthGuard
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline import AssetPipeline, Scored
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.served_assets import ServedAsset, ServedAssets, WaitingAsset
from gearwatch.server.state import (
    AssetState,
    LatestResult,
    capture,
    identify_pipeline,
)
from gearwatch.server.store import StateStore
from gearwatch.server.store_errors import StoreErrorLog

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
        self._deadline = deadline
        self._store = store
        self._metrics = metrics
        self._host = host
        self._evidence = EvidenceStore()  # in memory only: gearwatch.server.evidence
        self._served = ServedAssets(config, store, metrics, host)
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
        """Last committed sequence per served asset; refused assets are left out."""
        positions: dict[str, int | None] = {}
        for name in assets:
            asset = self._served.get(name)
            if asset is None:
                log.warning("asset %s refused: not configured and unknown assets are refused", name)
                continue
            with asset.lock:
                positions[name] = asset.last_sequence
        return positions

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
                return last if last is not None else -1
            top = max(fresh[-1].sequence for _, fresh in work)
            done = self._commit_batch(served, work, top)
            for (unit, fresh), computed in zip(work, done, strict=True):
                self._applied(unit, computed, fresh)
            for unit in served.every_channel():
                unit.last_sequence = top
            if served.channels:
                newest = max(fresh[-1].timestamp for _, fresh in work)
                self._metrics.board.heard(asset, newest)
        self._metrics.observe_latency(time.monotonic() - started)
        return top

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
            done = [self._run_detectors(unit, fresh) for unit, fresh in work]
            records = [
                (unit.key, top, computed.state, unit.pipeline.revolutions)
                for (unit, _), computed in zip(work, done, strict=True)
            ]
            if all(unit is not served for unit, _ in work):
                records.insert(0, (served.key, top, served.record(), served.pipeline.revolutions))
            self._commit_rows(served.name, records)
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

    def _run_detectors(self, served: ServedAsset, fresh: Sequence[ValidFrame]) -> Computed:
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
        asset = rejection.asset if self._served_or_waiting(rejection.asset) else "_unknown"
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
        with served.lock:
            committed = served.last_sequence
            start = first if committed is None else max(first, committed + 1)
            if start > last:
                return -1 if committed is None else committed
            self._commit(asset, last, served.record(), served.pipeline.revolutions)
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
        if not self._served_or_waiting(asset) and self._store.load(asset) is None:
            return False
        served = self._served.get(asset)
        if served is None:
            return False
        with served.lock:
            units = served.every_channel()
            for unit in units[::-1]:  # the asset's own row last: channels first
                self._relearn_channel(unit)
        for unit in units:
            self._reset_board(unit)
        log.warning("asset %s: re-learning on operator request (%d channels)", asset, len(units))
        return True

    def _relearn_channel(self, unit: ServedAsset) -> None:
        """One channel learning anew: its stored state forgotten, a fresh pipeline in memory."""
        revolutions = unit.pipeline.revolutions
        pipeline_config = self._config.pipeline_for(unit.name)
        assert pipeline_config is not None
        pipeline = AssetPipeline(unit.key, pipeline_config, self._host)
        pipeline.revolutions = revolutions
        identities = identify_pipeline(pipeline, self._host.registrations())
        self._store.forget_state(unit.key)  # one transaction; sequence and life count kept
        unit.pipeline = pipeline
        unit.identities = identities
        unit.samples_per_rev = None
        unit.latest = {}

    def reset_numbering(self, asset: str) -> bool:
        """Forget the asset's committed position, so its next frame is accepted as its first.

        For an agent whose numbering restarted (a replaced agent box with a
        fresh buffer) or was pushed to the top of the range: the position goes
        from the store and from memory in one step under the asset's lock (a
        batch being applied finishes first; the next one finds no position).
        The learned model, the revolution length, the life count, counters and
        evidence are kept. The agent learns of it on its next stream (its
        Welcome says nothing is committed); a stream open meanwhile keeps the
        position it was told. False if the server has never seen ``asset``.
        """
        if not self._served_or_waiting(asset) and self._store.load(asset) is None:
            return False
        served = self._served.get(asset)
        if served is None:
            return False
        with served.lock:
            before = served.last_sequence
            for unit in served.every_channel()[::-1]:  # the asset's own row (its position) last
                self._store.forget_sequence(unit.key)  # one transaction; memory only after it
                unit.last_sequence = None
        log.warning(
            "asset %s: sequence numbering reset on operator request (was at %s): its next "
            "frame is its first position",
            asset,
            before,
        )
        return True

    def export_baseline(self, asset: str) -> bytes | None:
        """The asset's learned state as baseline-file bytes, for an undo to restore.

        None if the server has never seen ``asset``, or if a detector is still
        learning (a half-learned state is no baseline to go back to).
        """
        if not self._served_or_waiting(asset) and self._store.load(asset) is None:
            return None
        served = self._served.get(asset)
        if served is None:
            return None
        with served.lock:
            if served.samples_per_rev is None:
                return None
            try:
                learned = capture_baseline(
                    served.pipeline,
                    self._host.registrations(),
                    samples_per_rev=served.samples_per_rev,
                )
            except BaselineError:  # a detector still learning: nothing learned to keep
                return None
        return encode_baseline(learned)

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
        served = self._served.peek(asset)
        if served is None and (  # stored or configured, not restored yet
            self._served.is_waiting(asset) or self._store.load(asset) is not None
        ):
            served = self._served.get(asset)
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
            self._commit(asset, served.last_sequence, record, pipeline.revolutions)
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

    def _reset_board(self, served: ServedAsset) -> None:
        """A channel's metrics as after a restart on its new state (counters start again)."""
        self._metrics.board.remove_asset(served.key)
        self._metrics.board.ensure_asset(
            served.key,
            [s.name for s in served.pipeline.slots],
            revolutions=served.pipeline.revolutions,
            last_timestamp=served.last_timestamp,
            bins=served.pipeline.bin_labels(),
        )
        self._metrics.board.restore(served.key, {}, served.pipeline.slots)

    def evidence(self, asset: str) -> list[bytes] | None:
        """The asset's kept evidence (`gearwatch.server.evidence`); None if it is not served."""
        served = self._served.peek(asset)
        if served is None:  # not restored yet: nothing kept since the start
            return self._evidence.records_of([asset]) if self._served.is_waiting(asset) else None
        return self._evidence.records_of([unit.key for unit in served.every_channel()])

    def _served_or_waiting(self, asset: str) -> bool:
        """Whether ``asset`` is served: restored, or waiting for its first use."""
        return self._served.peek(asset) is not None or self._served.is_waiting(asset)

    def status(self) -> list[AssetStatusData]:
        """A snapshot of every served asset, sorted by id."""
        assets = self._served.all()
        rows = []
        for a in assets:
            with a.lock:
                detectors = tuple(
                    DetectorStatusData(
                        name=s.name,
                        phase=s.detector.phase.value,
                        learning_progress=s.learning_progress,
                        threshold=_or_nan(_get(unit.latest.get(s.name), "threshold")),
                        cdd=int(_get(unit.latest.get(s.name), "cdd") or 0),
                        channel=unit.channel,
                    )
                    for unit in a.every_channel()
                    for s in unit.pipeline.slots
                )
                # Every channel is cut at the same revolutions: the asset's count is the
                # most any of its channels applied (its default one's without channels).
                revolutions = max(unit.pipeline.revolutions for unit in a.every_channel())
                rows.append(AssetStatusData(a.name, a.last_sequence, revolutions, detectors))
        rows += [_waiting_status(w) for w in self._served.waiting()]
        return sorted(rows, key=lambda row: row.asset)


_WAIT_RETRIES = 2
"""Times a batch may wait a whole deadline for a worker before its stream fails."""


def _channels_of(served: ServedAsset) -> frozenset[str]:
    """The channels of a served asset whose lock the caller holds ("" once the default has one)."""
    default = {""} if served.samples_per_rev is not None else set()
    return frozenset(default | set(served.channels))


def _waiting_status(waiting: WaitingAsset) -> AssetStatusData:
    """The status of an asset not restored yet, from its stored summary (as restored)."""
    detectors = tuple(
        DetectorStatusData(
            name=name,
            phase=phase.value,
            learning_progress=progress,
            threshold=_or_nan(_get(latest, "threshold")),
            cdd=int(_get(latest, "cdd") or 0),
        )
        for name, phase, progress, latest in waiting.detectors()
    )
    return AssetStatusData(waiting.name, waiting.last_sequence, waiting.revolutions, detectors)


def _get(latest: LatestResult | None, name: str) -> float | None:
    return None if latest is None else getattr(latest, name)


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)

"""The operator actions on a server's assets: re-learn, numbering reset, baselines, status.

`gearwatch.server.ingest.Ingest` hands these to an `AssetAdmin` built on its
own parts (the served assets, the store, the metrics), so what an operator
does goes through the same locks and commits as the frames: each action
takes the asset's lock, so a batch being applied finishes first.

A re-learn forgets the stored state in one transaction and starts from a
fresh record in memory (learning phase, no S_d, no C_dd). An imported
baseline (`AssetAdmin.import_baseline`, commissioning on a known-good
recording) is checked in full, then committed like a block before it
replaces the asset's state in memory. Re-learn, numbering reset, status and
evidence act on every channel of the asset; an imported baseline (one
pipeline's) goes to the default channel. On a shared store an action that
loaded an asset no stream holds here lets it go again once done
(`gearwatch.server.ingest_shared`).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Concatenate, ParamSpec, TypeVar

from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.baseline import (
    BaselineError,
    capture_baseline,
    decode_baseline,
    encode_baseline,
    restore_baseline,
)
from gearwatch.server.config import ServerConfig
from gearwatch.server.evidence import EvidenceStore
from gearwatch.server.grpc_errors import AssetNotFoundError, FailedPreconditionError
from gearwatch.server.ingest_shared import StreamHolds
from gearwatch.server.metrics_board import ResultsBoard
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.served_assets import ServedAsset, ServedAssets, WaitingAsset
from gearwatch.server.state import AssetState, LatestResult, capture, identify_pipeline
from gearwatch.server.store import StateStore

__all__ = ["AssetAdmin", "Commit", "is_served"]

log = logging.getLogger("gearwatch.server.ingest")  # one logger for the ingest path

_T = TypeVar("_T")
_P = ParamSpec("_P")

Commit = Callable[[str, int, AssetState, int], None]
"""One row committed as a block's would be: asset key, sequence, state, life revolutions."""


def is_served(served: ServedAssets, asset: str) -> bool:
    """Whether ``asset`` is served: restored, or waiting for its first use."""
    return served.peek(asset) is not None or served.is_waiting(asset)


def _unheld_dropped(
    action: Callable[Concatenate[AssetAdmin, str, _P], _T],
) -> Callable[Concatenate[AssetAdmin, str, _P], _T]:
    """An admin action on an asset, after which a shared store's unstreamed asset is let go.

    The action loads the asset if it is not in memory; on a shared store an
    asset no stream holds here must not stay (another replica may own it,
    and its series would go stale), so it is dropped again once done.
    """

    @functools.wraps(action)
    def run(admin: AssetAdmin, asset: str, /, *args: _P.args, **kwargs: _P.kwargs) -> _T:
        try:
            return action(admin, asset, *args, **kwargs)
        finally:
            admin._holds.drop_unheld(asset)

    return run


class AssetAdmin:
    """The operator actions on the assets an `Ingest` serves.

    Parameters
    ----------
    config : ServerConfig
        Which pipeline each asset runs (a re-learn or an import builds one).
    store : StateStore
        Where a re-learn or a numbering reset forgets, and what says an asset was seen.
    board : ResultsBoard
        The metrics, reset as after a restart when an asset's state is replaced.
    host : PluginHost
        Builds the detectors of a fresh pipeline.
    served : ServedAssets
        The assets in memory.
    evidence : EvidenceStore
        The evidence the batches keep.
    holds : StreamHolds
        Which assets open streams hold here (shared store).
    commit : Commit
        The ingest's commit of one row, its failures counted like a block's.
    """

    def __init__(
        self,
        *,
        config: ServerConfig,
        store: StateStore,
        board: ResultsBoard,
        host: PluginHost,
        served: ServedAssets,
        evidence: EvidenceStore,
        holds: StreamHolds,
        commit: Commit,
    ) -> None:
        self._config = config
        self._store = store
        self._board = board
        self._host = host
        self._served = served
        self._evidence = evidence
        self._holds = holds
        self._commit = commit

    def _seen(self, asset: str) -> ServedAsset | None:
        """``asset`` in memory if the server has ever seen it (a typo must not create one)."""
        if not is_served(self._served, asset) and self._store.load(asset) is None:
            return None
        return self._served.get(asset)

    @_unheld_dropped
    def relearn(self, asset: str) -> bool:
        """Start the asset's detectors learning anew (after a repair); keep its sequence.

        The stored state is dropped in one commit (sequence number and life
        count kept; the next block commits a fresh record), and the state in
        memory is replaced by a fresh one (every detector learning, no S_d, no
        C_dd, no latest results): neither status nor metrics, nor a restart,
        show anything learned before.
        False if the server has never seen ``asset`` (a typo must not create one).
        """
        served = self._seen(asset)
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

    @_unheld_dropped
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
        served = self._seen(asset)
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

    @_unheld_dropped
    def export_baseline(self, asset: str) -> bytes | None:
        """The asset's learned state as baseline-file bytes, for an undo to restore.

        None if the server has never seen ``asset``, or if a detector is still
        learning (a half-learned state is no baseline to go back to).
        """
        served = self._seen(asset)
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

    @_unheld_dropped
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
        self._board.remove_asset(served.key)
        self._board.ensure_asset(
            served.key,
            [s.name for s in served.pipeline.slots],
            revolutions=served.pipeline.revolutions,
            last_timestamp=served.last_timestamp,
            bins=served.pipeline.bin_labels(),
        )
        self._board.restore(served.key, {}, served.pipeline.slots)

    def evidence(self, asset: str) -> list[bytes] | None:
        """The asset's kept evidence (`gearwatch.server.evidence`); None if it is not served."""
        served = self._served.peek(asset)
        if served is None:  # not restored yet: nothing kept since the start
            return self._evidence.records_of([asset]) if self._served.is_waiting(asset) else None
        return self._evidence.records_of([unit.key for unit in served.every_channel()])

    def status(self) -> list[AssetStatusData]:
        """A snapshot of every served asset, sorted by id."""
        rows = [_served_status(a) for a in self._served.all()]
        rows += [_waiting_status(w) for w in self._served.waiting()]
        return sorted(rows, key=lambda row: row.asset)


def _served_status(served: ServedAsset) -> AssetStatusData:
    """The status of an asset in memory, every channel's detectors, read under its lock."""
    with served.lock:
        detectors = tuple(
            DetectorStatusData(
                name=s.name,
                phase=s.detector.phase.value,
                learning_progress=s.learning_progress,
                threshold=_or_nan(_get(unit.latest.get(s.name), "threshold")),
                cdd=int(_get(unit.latest.get(s.name), "cdd") or 0),
                channel=unit.channel,
            )
            for unit in served.every_channel()
            for s in unit.pipeline.slots
        )
        # Every channel is cut at the same revolutions: the asset's count is the
        # most any of its channels applied (its default one's without channels).
        revolutions = max(unit.pipeline.revolutions for unit in served.every_channel())
        return AssetStatusData(served.name, served.last_sequence, revolutions, detectors)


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

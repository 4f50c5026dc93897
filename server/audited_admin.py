"""The Admin handler with an audit trail: each operator action recorded, and a relearn undoable.

`AuditedAdmin` wraps the server's `AdminHandler` (the ingest) and is what the
Admin service calls. Around each action that changes an asset (relearn,
baseline import, undo, numbering reset) it

1. notes who asked (`principal_identity`: the authenticated identity, how it
   was proved and from where; without ``auth``, the caller's address), and
   each detector's phase, S_d and C_dd as ``gearwatch status`` shows them;
2. for a relearn or import, takes the asset's learned baseline
   (`AdminHandler.export_baseline`), which the action is about to replace;
3. writes the record ``pending`` (`gearwatch.server.audit`), runs the action,
   and finishes the record ``done`` (keeping the replaced baseline) or
   ``failed`` with the client-facing reason. An action on an unknown asset
   leaves no record.

An undo gives the kept baseline to the handler's own `import_baseline`, so it
is checked and committed as any import is, and uses it up. Actions are
serialised: they are rare, and a relearn racing an undo must not keep the
wrong baseline.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import TypeVar

import grpc

from gearwatch.server.admin_service import (
    AdminHandler,
    AssetStatusData,
    current_call,
)
from gearwatch.server.audit import (
    KEPT_BASELINE_MAX_BYTES,
    RECORDS_PER_ASSET,
    Action,
    AuditEntry,
    AuditStore,
    DetectorSnapshot,
    HistoryEntry,
    Outcome,
    resolve_history,
)
from gearwatch.server.auth import Authenticator
from gearwatch.server.baseline import BaselineError, decode_baseline
from gearwatch.server.grpc_errors import (
    AssetNotFoundError,
    FailedPreconditionError,
    UnauthenticatedError,
    status_for,
)
from gearwatch.server.security_config import AuthConfig

__all__ = ["AuditedAdmin", "Identify", "peer_identity", "principal_identity"]

log = logging.getLogger(__name__)

Identify = Callable[[grpc.ServicerContext | None], str]
"""Who is calling, from the Admin call being served (None: an in-process call)."""

_T = TypeVar("_T")


def peer_identity(call: grpc.ServicerContext | None) -> str:
    """The caller's address (a server without ``auth`` knows no more)."""
    return "in-process" if call is None else f"peer {call.peer()}"


def principal_identity(auth: AuthConfig) -> Identify:
    """The authenticated identity (as `gearwatch.server.auth` found it) and the address.

    The auth interceptor has admitted the call before the servicer runs, so
    authenticating its metadata again finds the same principal (a token
    digest lookup: cheap beside a relearn).
    """
    authenticator = Authenticator(auth)

    def identify(call: grpc.ServicerContext | None) -> str:
        if call is None:
            return "in-process"
        try:
            principal = authenticator.authenticate(call.invocation_metadata(), call.auth_context())
        except UnauthenticatedError as exc:  # not admitted by the interceptor: say so
            return f"peer {call.peer()} (not authenticated: {exc})"
        return f"{principal.identity} ({principal.method}, peer {call.peer()})"

    return identify


def _snapshots(row: AssetStatusData | None) -> tuple[DetectorSnapshot, ...]:
    if row is None:
        return ()
    return tuple(
        DetectorSnapshot(
            d.name if not d.channel else f"{d.channel}:{d.name}",  # a channel's: one per channel
            d.phase,
            d.threshold if math.isfinite(d.threshold) else None,
            d.cdd,
        )
        for d in row.detectors
    )


def _when(entry: AuditEntry) -> str:
    when = datetime.fromtimestamp(entry.time_unix_nano / 1e9, UTC).replace(microsecond=0)
    return when.isoformat().replace("+00:00", "Z")


class AuditedAdmin:
    """An `AdminHandler` that records every change in an `AuditStore` (module docstring).

    Parameters
    ----------
    handler : AdminHandler
        Does the work (the server's ingest).
    store : AuditStore
        Where the records and the kept baselines go.
    identify : Identify
        Names the caller: `principal_identity` with ``auth``, else `peer_identity`.
    """

    kept_per_asset = RECORDS_PER_ASSET

    def __init__(
        self, handler: AdminHandler, store: AuditStore, identify: Identify = peer_identity
    ) -> None:
        self._handler = handler
        self._store = store
        self._identify = identify
        self._lock = threading.Lock()

    # -- passed through ----------------------------------------------------------------

    def status(self) -> list[AssetStatusData]:
        """The handler's status."""
        return self._handler.status()

    def evidence(self, asset: str) -> list[bytes] | None:
        """The handler's evidence."""
        return self._handler.evidence(asset)

    def export_baseline(self, asset: str) -> bytes | None:
        """The handler's learned baseline of ``asset``; None if it can give none."""
        return self._handler.export_baseline(asset)

    # -- audited actions ---------------------------------------------------------------

    def relearn(self, asset: str) -> bool:
        """Relearn, recorded; the learned baseline it replaces is kept for an undo."""
        return self._run(asset, Action.RELEARN, "", lambda: self._handler.relearn(asset), keep=True)

    def import_baseline(self, asset: str, baseline: bytes) -> Sequence[str]:
        """Import, recorded with the file's description; the replaced baseline is kept."""
        try:
            detail = f"baseline {decode_baseline(baseline, 'the baseline').describe()}"
        except BaselineError:
            detail = f"a baseline of {len(baseline)} bytes"  # the handler refuses it, recorded
        return self._run(
            asset,
            Action.IMPORT_BASELINE,
            detail,
            lambda: self._handler.import_baseline(asset, baseline),
            keep=True,
        )

    def reset_numbering(self, asset: str) -> bool:
        """Reset the asset's numbering, recorded with the position it forgot."""
        row = self._row(asset)
        position = None if row is None else row.committed_sequence
        detail = "nothing committed" if position is None else f"committed sequence was {position}"
        return self._run(
            asset,
            Action.RESET_NUMBERING,
            detail,
            lambda: self._handler.reset_numbering(asset),
            keep=False,
        )

    def undo_relearn(self, asset: str) -> tuple[Sequence[str], int]:
        """Restore the kept baseline through `AdminHandler.import_baseline`, recorded; use it up."""
        with self._lock:
            kept = self._store.kept(asset)
            if kept is None:
                raise self._nothing_kept(asset)
            replaced = next((e for e in self._store.records(asset) if e.id == kept.record_id), None)
            what = (
                f"record {kept.record_id}"
                if replaced is None
                else f"record {replaced.id} ({replaced.action.value} at {_when(replaced)} "
                f"by {replaced.identity})"
            )
            detectors = self._act(
                asset,
                Action.UNDO_RELEARN,
                f"restored the baseline replaced by {what}",
                lambda: self._handler.import_baseline(asset, kept.body),
                keep=None,
                drop_kept=True,
            )
        return detectors, kept.record_id

    def _nothing_kept(self, asset: str) -> Exception:
        records = self._store.records(asset)
        if not records and self._row(asset) is None:
            return AssetNotFoundError(f"no asset {asset!r} on this server")
        done = [
            e
            for e in records
            if e.outcome is Outcome.DONE and e.action is not Action.RESET_NUMBERING
        ]
        if done and done[-1].action is Action.UNDO_RELEARN:
            reason = f"the undo of {_when(done[-1])} (record {done[-1].id}) already restored it"
        else:
            reason = (
                "no relearn or import has replaced a learned baseline of it since the audit "
                "trail began (a relearn while learning replaces nothing learned)"
            )
        return FailedPreconditionError(f"asset {asset!r}: no previous baseline is kept: {reason}")

    def history(self, asset: str) -> list[HistoryEntry] | None:
        """The asset's records with the S_d each led to (`HistoryEntry`); None if never known."""
        entries = self._store.records(asset)
        row = self._row(asset)
        if not entries and row is None:
            return None
        return resolve_history(entries, _snapshots(row))

    # -- the recording -----------------------------------------------------------------

    def _row(self, asset: str) -> AssetStatusData | None:
        return next((r for r in self._handler.status() if r.asset == asset), None)

    def _run(
        self, asset: str, action: Action, detail: str, work: Callable[[], _T], *, keep: bool
    ) -> _T:
        with self._lock:
            kept = self.export_baseline(asset) if keep else None
            return self._act(asset, action, detail, work, keep=kept, drop_kept=False)

    def _act(
        self,
        asset: str,
        action: Action,
        detail: str,
        work: Callable[[], _T],
        *,
        keep: bytes | None,
        drop_kept: bool,
    ) -> _T:
        """Record, run ``work``, finish the record; a False result (unknown asset) leaves none."""
        identity = self._identify(current_call())
        record = self._store.begin(asset, action, identity, _snapshots(self._row(asset)), detail)
        try:
            result = work()
        except Exception as exc:
            code, message = status_for(exc)
            failed = f"{detail}; " if detail else ""
            self._store.finish(record, Outcome.FAILED, f"{failed}{code.name}: {message}")
            raise
        if result is False:
            self._store.discard(record)
            return result
        if keep is not None and len(keep) > KEPT_BASELINE_MAX_BYTES:
            detail = (f"{detail}; " if detail else "") + (
                f"the replaced baseline ({len(keep)} bytes) is over the "
                f"{KEPT_BASELINE_MAX_BYTES} bytes kept for an undo: not kept"
            )
            keep, drop_kept = None, True
        self._store.finish(record, Outcome.DONE, detail, keep=keep, drop_kept=drop_kept)
        log.warning("asset %s: %s by %s (audit record %d)", asset, action.value, identity, record)
        return result

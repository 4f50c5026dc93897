"""The Admin service: operator calls (relearn, status, baseline import, evidence) over gRPC.

The servicer checks the request and turns the `AdminHandler`'s answers and
errors into messages and status codes; the work itself is the handler's
(``gearwatch.server.ingest``). Undo and history need a handler that keeps an
audit trail (`AuditedAdminHandler`, `gearwatch.server.audited_admin`); over
a plain one they answer FAILED_PRECONDITION. The audit needs to know who
called: while the servicer runs a call, `current_call` returns its
`grpc.ServicerContext` (a context variable, so the handler's signature stays
the ingest's).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import grpc

from gearwatch.common.ids import check_asset_id
from gearwatch.server.audit import Action, HistoryEntry, Outcome
from gearwatch.server.frames import ProtocolError
from gearwatch.server.grpc_errors import AssetNotFoundError, FailedPreconditionError, abort_with
from gearwatch.v1 import ingest_pb2

__all__ = [
    "ADMIN_SERVICE_NAME",
    "AdminHandler",
    "AdminServicer",
    "AssetStatusData",
    "AuditedAdminHandler",
    "DetectorStatusData",
    "admin_rpc_handler",
    "current_call",
]

log = logging.getLogger("gearwatch.server.grpc_service")

_ADMIN_SERVICE = ingest_pb2.DESCRIPTOR.services_by_name["Admin"]
ADMIN_SERVICE_NAME: str = _ADMIN_SERVICE.full_name
"""``gearwatch.v1.Admin``, as health and the auth interceptor name it."""


@dataclass(frozen=True)
class DetectorStatusData:
    """One detector of an asset, as `AdminHandler.status` reports it.

    ``threshold`` is NaN while not learned; ``cdd`` is the last revolution's decision;
    ``channel`` the vibration channel whose pipeline it is of ("" for the default one).
    """

    name: str
    phase: str
    learning_progress: float
    threshold: float
    cdd: int
    channel: str = ""


@dataclass(frozen=True)
class AssetStatusData:
    """One asset as `AdminHandler.status` reports it (``committed_sequence`` None: nothing yet)."""

    asset: str
    committed_sequence: int | None
    revolutions: int
    detectors: tuple[DetectorStatusData, ...] = ()


class AdminHandler(Protocol):
    """What the Admin service calls (implemented by ``gearwatch.server.ingest``)."""

    def relearn(self, asset: str) -> bool:
        """Forget ``asset``'s baseline and learn anew; ``False`` if the asset is unknown."""
        ...

    def import_baseline(self, asset: str, baseline: bytes) -> Sequence[str]:
        """Put a baseline file's bytes under ``asset``; the detectors that took it.

        Raises `AssetNotFoundError`, `FailedPreconditionError`, or
        ``gearwatch.server.baseline.BaselineError`` (a bad or unfitting file).
        """
        ...

    def status(self) -> list[AssetStatusData]:
        """Every asset the server holds state for."""
        ...

    def evidence(self, asset: str) -> list[bytes] | None:
        """The JSON records kept for ``asset`` (``gearwatch.server.evidence``); None if unknown."""
        ...

    def export_baseline(self, asset: str) -> bytes | None:
        """The asset's learned state as baseline file bytes (`gearwatch.server.baseline`).

        None if the asset is unknown or a detector has not finished learning
        (there is no baseline to keep). The audit keeps it before a relearn
        or an import replaces it, and an undo gives it to `import_baseline`.
        """
        ...

    def reset_numbering(self, asset: str) -> bool:
        """Forget the asset's committed position, keeping its baseline; False if unknown."""
        ...


@runtime_checkable
class AuditedAdminHandler(AdminHandler, Protocol):
    """An `AdminHandler` that keeps an audit trail (`gearwatch.server.audited_admin`)."""

    kept_per_asset: int
    """How many records per asset the trail keeps."""

    def undo_relearn(self, asset: str) -> tuple[Sequence[str], int]:
        """Restore the kept baseline: the detectors that took it, and the record it undid.

        Raises `FailedPreconditionError` if none is kept, `AssetNotFoundError`
        or ``BaselineError`` as `AdminHandler.import_baseline` does.
        """
        ...

    def history(self, asset: str) -> list[HistoryEntry] | None:
        """The asset's records, oldest first; None if unknown and never audited."""
        ...


_CALL: ContextVar[grpc.ServicerContext | None] = ContextVar("gearwatch_admin_call", default=None)


def current_call() -> grpc.ServicerContext | None:
    """The Admin call this thread is serving (for its caller's identity); None outside one."""
    return _CALL.get()


@contextmanager
def _serving(context: grpc.ServicerContext) -> Iterator[None]:
    token = _CALL.set(context)
    try:
        yield
    finally:
        _CALL.reset(token)


def _requested_asset(asset: str) -> str:
    """An Admin request's asset id, checked; `ProtocolError` (INVALID_ARGUMENT) if malformed."""
    try:
        return check_asset_id(asset)
    except ValueError as exc:
        raise ProtocolError(str(exc)) from None


class AdminServicer:
    """Serves ``gearwatch.v1.Admin`` over an `AdminHandler`."""

    def __init__(self, handler: AdminHandler) -> None:
        self._handler = handler

    def relearn(
        self, request: ingest_pb2.RelearnRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.RelearnResponse:
        """Re-learn one asset; NOT_FOUND if unknown, INVALID_ARGUMENT if malformed."""
        try:
            asset = _requested_asset(request.asset)
            with _serving(context):
                if not self._handler.relearn(asset):
                    raise AssetNotFoundError(f"no asset {asset!r} on this server")
            log.warning("asset %s: re-learn requested by %s", asset, context.peer())
            return ingest_pb2.RelearnResponse()
        except Exception as exc:
            abort_with(context, exc, "Admin.Relearn")

    def import_baseline(
        self, request: ingest_pb2.ImportBaselineRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.ImportBaselineResponse:
        """Commission an asset on a baseline file; INVALID_ARGUMENT with the reason if refused.

        NOT_FOUND for an asset the server does not serve, FAILED_PRECONDITION
        for one that has committed no frame yet. The file travels whole in one
        message, so it must fit the server's ``grpc.max_message_bytes``
        (default 16 MiB; a larger one is refused RESOURCE_EXHAUSTED by gRPC).
        """
        try:
            asset = _requested_asset(request.asset)
            log.warning(
                "asset %s: baseline import (%d bytes) requested by %s",
                asset,
                len(request.baseline),
                context.peer(),
            )
            with _serving(context):
                detectors = self._handler.import_baseline(asset, request.baseline)
            return ingest_pb2.ImportBaselineResponse(detectors=list(detectors))
        except Exception as exc:
            abort_with(context, exc, "Admin.ImportBaseline")

    def status(
        self, request: ingest_pb2.StatusRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.StatusResponse:
        """Every asset's position, revolutions and detector phases, sorted by asset id."""
        try:
            rows = sorted(self._handler.status(), key=lambda row: row.asset)
            return ingest_pb2.StatusResponse(assets=[_asset_status(row) for row in rows])
        except Exception as exc:
            abort_with(context, exc, "Admin.Status")

    def evidence(
        self, request: ingest_pb2.EvidenceRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.EvidenceResponse:
        """The evidence kept for one asset; NOT_FOUND if unknown, INVALID_ARGUMENT if malformed."""
        try:
            asset = _requested_asset(request.asset)
            records = self._handler.evidence(asset)
            if records is None:
                raise AssetNotFoundError(f"no asset {asset!r} on this server")
            return ingest_pb2.EvidenceResponse(records=records)
        except Exception as exc:
            abort_with(context, exc, "Admin.Evidence")

    def _audited(self) -> AuditedAdminHandler:
        if not isinstance(self._handler, AuditedAdminHandler):
            raise FailedPreconditionError(
                "this server keeps no audit trail (it is built without one), so it has no "
                "history and no baseline to restore"
            )
        return self._handler

    def undo_relearn(
        self, request: ingest_pb2.UndoRelearnRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.UndoRelearnResponse:
        """Restore the baseline the last relearn or import replaced; see the proto for codes."""
        try:
            asset = _requested_asset(request.asset)
            with _serving(context):
                detectors, undone = self._audited().undo_relearn(asset)
            log.warning(
                "asset %s: undo of record %d requested by %s", asset, undone, context.peer()
            )
            return ingest_pb2.UndoRelearnResponse(detectors=list(detectors), undone_record=undone)
        except Exception as exc:
            abort_with(context, exc, "Admin.UndoRelearn")

    def history(
        self, request: ingest_pb2.HistoryRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.HistoryResponse:
        """The asset's audit records, oldest first; NOT_FOUND if unknown and never audited."""
        try:
            asset = _requested_asset(request.asset)
            audited = self._audited()
            entries = audited.history(asset)
            if entries is None:
                raise AssetNotFoundError(f"no asset {asset!r} on this server, and no record of it")
            return ingest_pb2.HistoryResponse(
                records=[_audit_record(e) for e in entries],
                kept_per_asset=audited.kept_per_asset,
            )
        except Exception as exc:
            abort_with(context, exc, "Admin.History")

    def reset_numbering(
        self, request: ingest_pb2.ResetNumberingRequest, context: grpc.ServicerContext
    ) -> ingest_pb2.ResetNumberingResponse:
        """Forget the asset's committed position; NOT_FOUND if unknown."""
        try:
            asset = _requested_asset(request.asset)
            before = _position(self._handler.status(), asset)
            with _serving(context):
                if not self._handler.reset_numbering(asset):
                    raise AssetNotFoundError(f"no asset {asset!r} on this server")
            log.warning(
                "asset %s: numbering reset (was %s) requested by %s", asset, before, context.peer()
            )
            return ingest_pb2.ResetNumberingResponse(
                had_committed=before is not None, previous_sequence=before or 0
            )
        except Exception as exc:
            abort_with(context, exc, "Admin.ResetNumbering")


def _position(rows: Sequence[AssetStatusData], asset: str) -> int | None:
    return next((r.committed_sequence for r in rows if r.asset == asset), None)


_ACTIONS = {
    Action.RELEARN: ingest_pb2.AuditRecord.RELEARN,
    Action.IMPORT_BASELINE: ingest_pb2.AuditRecord.IMPORT_BASELINE,
    Action.UNDO_RELEARN: ingest_pb2.AuditRecord.UNDO_RELEARN,
    Action.RESET_NUMBERING: ingest_pb2.AuditRecord.RESET_NUMBERING,
}
_OUTCOMES = {
    Outcome.DONE: ingest_pb2.AuditRecord.DONE,
    Outcome.FAILED: ingest_pb2.AuditRecord.FAILED,
    Outcome.UNCONFIRMED: ingest_pb2.AuditRecord.UNCONFIRMED,
    Outcome.PENDING: ingest_pb2.AuditRecord.UNCONFIRMED,
}


def _or_nan(value: float | None) -> float:
    return math.nan if value is None else value


def _audit_record(item: HistoryEntry) -> ingest_pb2.AuditRecord:
    entry = item.entry
    detectors = []
    for d in entry.detectors:
        after = item.after.get(d.name)
        detectors.append(
            ingest_pb2.AuditDetector(
                name=d.name,
                phase_before=d.phase,
                threshold_before=_or_nan(d.threshold),
                cdd_before=d.cdd,
                threshold_after=_or_nan(None if after is None else after.threshold),
                phase_after="" if after is None else after.phase,
            )
        )
    return ingest_pb2.AuditRecord(
        id=entry.id,
        time_unix_nano=entry.time_unix_nano,
        identity=entry.identity,
        action=_ACTIONS[entry.action],
        outcome=_OUTCOMES[entry.outcome],
        detail=entry.detail,
        detectors=detectors,
        undoable=entry.undoable,
    )


def _asset_status(row: AssetStatusData) -> ingest_pb2.AssetStatus:
    return ingest_pb2.AssetStatus(
        asset=row.asset,
        has_committed=row.committed_sequence is not None,
        committed_sequence=row.committed_sequence or 0,
        revolutions=row.revolutions,
        detectors=[
            ingest_pb2.DetectorStatus(
                name=d.name,
                phase=d.phase,
                learning_progress=d.learning_progress,
                threshold=d.threshold,
                cdd=d.cdd,
                channel=d.channel,
            )
            for d in row.detectors
        ],
    )


def admin_rpc_handler(admin: AdminServicer) -> grpc.GenericRpcHandler[Any, Any]:
    """The Admin methods, named from the proto descriptor, typed (the generated module is not)."""
    return grpc.method_handlers_generic_handler(
        ADMIN_SERVICE_NAME,
        {
            "Relearn": grpc.unary_unary_rpc_method_handler(
                admin.relearn,
                request_deserializer=ingest_pb2.RelearnRequest.FromString,
                response_serializer=ingest_pb2.RelearnResponse.SerializeToString,
            ),
            "Status": grpc.unary_unary_rpc_method_handler(
                admin.status,
                request_deserializer=ingest_pb2.StatusRequest.FromString,
                response_serializer=ingest_pb2.StatusResponse.SerializeToString,
            ),
            "ImportBaseline": grpc.unary_unary_rpc_method_handler(
                admin.import_baseline,
                request_deserializer=ingest_pb2.ImportBaselineRequest.FromString,
                response_serializer=ingest_pb2.ImportBaselineResponse.SerializeToString,
            ),
            "Evidence": grpc.unary_unary_rpc_method_handler(
                admin.evidence,
                request_deserializer=ingest_pb2.EvidenceRequest.FromString,
                response_serializer=ingest_pb2.EvidenceResponse.SerializeToString,
            ),
            "UndoRelearn": grpc.unary_unary_rpc_method_handler(
                admin.undo_relearn,
                request_deserializer=ingest_pb2.UndoRelearnRequest.FromString,
                response_serializer=ingest_pb2.UndoRelearnResponse.SerializeToString,
            ),
            "History": grpc.unary_unary_rpc_method_handler(
                admin.history,
                request_deserializer=ingest_pb2.HistoryRequest.FromString,
                response_serializer=ingest_pb2.HistoryResponse.SerializeToString,
            ),
            "ResetNumbering": grpc.unary_unary_rpc_method_handler(
                admin.reset_numbering,
                request_deserializer=ingest_pb2.ResetNumberingRequest.FromString,
                response_serializer=ingest_pb2.ResetNumberingResponse.SerializeToString,
            ),
        },
    )

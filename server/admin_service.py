"""The Admin service: operator calls (relearn, status, baseline import, evidence) over gRPC.

The servicer checks the request and turns the `AdminHandler`'s answers and
errors into messages and status codes; the work itself is the handler's
(``gearwatch.server.ingest``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import grpc

from gearwatch.common.ids import check_asset_id
from gearwatch.server.frames import ProtocolError
from gearwatch.server.grpc_errors import AssetNotFoundError, abort_with
from gearwatch.v1 import ingest_pb2

__all__ = [
    "ADMIN_SERVICE_NAME",
    "AdminHandler",
    "AdminServicer",
    "AssetStatusData",
    "DetectorStatusData",
    "admin_rpc_handler",
]

log = logging.getLogger("gearwatch.server.grpc_service")

_ADMIN_SERVICE = ingest_pb2.DESCRIPTOR.services_by_name["Admin"]
ADMIN_SERVICE_NAME: str = _ADMIN_SERVICE.full_name
"""``gearwatch.v1.Admin``, as health and the auth interceptor name it."""


@dataclass(frozen=True)
class DetectorStatusData:
    """One detector of an asset, as `AdminHandler.status` reports it.

    ``threshold`` is NaN while not learned; ``cdd`` is the last revolution's decision.
    """

    name: str
    phase: str
    learning_progress: float
    threshold: float
    cdd: int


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
        },
    )

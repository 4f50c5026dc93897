"""The server's gRPC errors and the one place that turns an exception into a status code.

Handlers raise these (or `ProtocolError`, `BaselineError`); `status_for` decides
what the client sees: a code and a short message, never a traceback (that goes
to the server log under an incident id).
"""

from __future__ import annotations

import logging
import uuid
from typing import Any, NoReturn

import grpc

from gearwatch.server.baseline import BaselineError
from gearwatch.server.frames import ProtocolError, Rejection
from gearwatch.server.store_file import StoreFullError
from gearwatch.server.store_postgres_fence import OwnershipLostError

__all__ = [
    "AssetNotFoundError",
    "AssetStreamingError",
    "DataLossError",
    "DatabaseUnavailableError",
    "FailedPreconditionError",
    "FramesRefusedError",
    "LengthConflictError",
    "NoHelloError",
    "OverBudgetError",
    "PermissionDeniedError",
    "ShuttingDownError",
    "TooManyAssetsError",
    "TooManyStreamsError",
    "UnauthenticatedError",
    "abort_with",
    "abort_with_async",
    "status_for",
]

log = logging.getLogger("gearwatch.server.grpc_service")


class ShuttingDownError(Exception):
    """The server is draining: the agent should reconnect (to this server or another)."""


class TooManyStreamsError(Exception):
    """The server holds its configured number of streams (``grpc.max_streams``): backpressure."""


class NoHelloError(Exception):
    """A new stream sent no Hello within the server's Hello timeout (it held a slot meanwhile)."""


class TooManyAssetsError(Exception):
    """A Hello would create an asset beyond the server's or its identity's asset cap."""


class AssetStreamingError(Exception):
    """A Hello names an asset that already has a live stream (one stream per asset)."""


class AssetNotFoundError(LookupError):
    """An admin call names an asset the server does not know."""


class FailedPreconditionError(Exception):
    """An admin call the asset is not ready for (the message says why and what to do)."""


class DataLossError(Exception):
    """Kept data (the audit trail, ``gearwatch.server.audit``) is damaged; the message names it."""


class DatabaseUnavailableError(Exception):
    """A shared state store could not acquire or load an asset at its stream's open.

    The database is down or slow, or a frozen former owner still holds the
    asset: the agent retries (``UNAVAILABLE``); the details stay in the
    server's log.
    """


class UnauthenticatedError(Exception):
    """The caller presented no credential the server accepts (``gearwatch.server.auth``)."""


class PermissionDeniedError(Exception):
    """The caller lacks the right: another asset, or admin (``gearwatch.server.auth``)."""


class FramesRefusedError(Exception):
    """Frames of one asset the sink refused whole, before any of them touched its state.

    ``rejections`` says why, frame by frame: the servicer puts them in the
    batch's Ack (and counts them) like the validator's own, and the stream
    goes on. Where it does not catch this, `status_for` ends the stream
    with the subclass's code, so nothing of them is ever acknowledged.
    """

    def __init__(self, message: str, rejections: tuple[Rejection, ...]) -> None:
        super().__init__(message)
        self.rejections = rejections


class LengthConflictError(FramesRefusedError):
    """Another stream fixed the new asset's revolution length first (``wrong_length``).

    Retryable: on its next stream the agent is told the established length
    and these frames are rejected ``wrong_length`` in an Ack.
    """


class OverBudgetError(FramesRefusedError):
    """The frames' revolution length is above what the asset's resource budget allows."""


def status_for(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The status code and client-facing message for an exception raised by a handler.

    The single place that decides what a client sees: malformed input is
    ``INVALID_ARGUMENT`` with its reason, a draining server, a full state disk
    or a lost race for a new asset's length ``UNAVAILABLE`` with the reason (the
    agent retries), no room ``RESOURCE_EXHAUSTED`` (retried with backoff), and
    anything unexpected ``INTERNAL`` with only an id to find the logged traceback.
    """
    if isinstance(exc, ProtocolError | BaselineError | OverBudgetError):
        return grpc.StatusCode.INVALID_ARGUMENT, str(exc)
    if isinstance(exc, LengthConflictError):
        return grpc.StatusCode.UNAVAILABLE, str(exc)
    if isinstance(exc, OwnershipLostError):  # a shared store: another replica has the asset
        return grpc.StatusCode.UNAVAILABLE, (
            f"ownership_lost: asset {exc.asset!r} was taken over by another server or an "
            "operator; nothing of this batch was stored here: reconnect (the asset's owner "
            "continues from its last committed state)"
        )
    if isinstance(exc, StoreFullError):  # the server's own paths stay in its log
        return grpc.StatusCode.UNAVAILABLE, (
            "the server's state store disk is full: nothing of this batch was stored; "
            "retrying (the server's operator must free space)"
        )
    if isinstance(exc, DatabaseUnavailableError):
        return grpc.StatusCode.UNAVAILABLE, (
            "the shared state store could not hand this asset over now: retrying"
        )
    if isinstance(exc, FailedPreconditionError):
        return grpc.StatusCode.FAILED_PRECONDITION, str(exc)
    if isinstance(exc, NoHelloError):
        return grpc.StatusCode.DEADLINE_EXCEEDED, str(exc)
    if isinstance(exc, ShuttingDownError):
        return grpc.StatusCode.UNAVAILABLE, "server is shutting down"
    if isinstance(exc, TooManyStreamsError | TooManyAssetsError | AssetStreamingError):
        return grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc)
    if isinstance(exc, AssetNotFoundError):
        return grpc.StatusCode.NOT_FOUND, str(exc)
    if isinstance(exc, UnauthenticatedError):
        return grpc.StatusCode.UNAUTHENTICATED, str(exc)
    if isinstance(exc, PermissionDeniedError):
        return grpc.StatusCode.PERMISSION_DENIED, str(exc)
    if isinstance(exc, DataLossError):
        return grpc.StatusCode.DATA_LOSS, str(exc)
    return grpc.StatusCode.INTERNAL, "internal server error"


def _logged_status(exc: Exception, what: str) -> tuple[grpc.StatusCode, str]:
    """`status_for`'s answer, logged; an INTERNAL one with an incident id in log and message."""
    code, message = status_for(exc)
    if code is grpc.StatusCode.INTERNAL:
        incident = uuid.uuid4().hex[:12]
        log.error("%s failed (incident %s)", what, incident, exc_info=exc)
        message = f"{message} (incident {incident})"
    else:
        log.info("%s ended %s: %s", what, code.name, message)
    return code, message


def abort_with(context: grpc.ServicerContext, exc: Exception, what: str) -> NoReturn:
    """End the call with `status_for`'s code; an INTERNAL one is logged with an incident id."""
    context.abort(*_logged_status(exc, what))


async def abort_with_async(
    context: grpc.aio.ServicerContext[Any, Any], exc: Exception, what: str
) -> NoReturn:
    """`abort_with` for a handler running on the ``grpc.aio`` event loop."""
    await context.abort(*_logged_status(exc, what))

"""The server's ``grpc.health.v1`` service: the names it serves, and no other.

Health answers without a credential (load balancers and probes carry none),
so nothing a caller names may be kept: the stock ``HealthServicer`` records
every name a ``Watch`` asks about, for good, and 120 calls with 8 MiB names
grew a server by 1 GB (issue 13, item 1). `ServedHealth` answers the served
names as the stock one does and refuses the rest without keeping them.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import grpc
from grpc_health.v1 import health_pb2
from grpc_health.v1.health import HealthServicer

__all__ = ["ServedHealth"]


class ServedHealth(HealthServicer):
    """``grpc.health.v1`` for the services this server serves, and no other name.

    The stock servicer keeps every name a ``Watch`` asks about, for good, and
    health answers without a credential: new names alone would grow the
    server's memory without bound. A name outside ``services`` is answered
    as the health protocol says (``Check``: NOT_FOUND; ``Watch``: one
    SERVICE_UNKNOWN), but a Watch on it then ends instead of staying open,
    so it is never recorded and holds no thread; `set` refuses new names.
    """

    def __init__(self, services: Iterable[str]) -> None:
        super().__init__()
        self._served = frozenset(services)

    @property
    def watched(self) -> frozenset[str]:
        """The names that have ever had a watcher (bounded by the served names)."""
        with self._lock:
            return frozenset(self._send_response_callbacks)

    def set(self, service: str, status: int) -> None:
        """Set a served name's status; a name this server does not serve is a bug here."""
        if service not in self._served:
            raise ValueError(f"health: {service!r} is not a service of this server")
        super().set(service, status)

    def Check(  # noqa: N802  # the generated servicer's name
        self, request: health_pb2.HealthCheckRequest, context: grpc.ServicerContext
    ) -> health_pb2.HealthCheckResponse:
        """The status of a served name; NOT_FOUND (and nothing kept) for any other."""
        with self._lock:
            status = self._server_status.get(request.service)
        if request.service not in self._served or status is None:
            context.abort(grpc.StatusCode.NOT_FOUND, "unknown service")
        return health_pb2.HealthCheckResponse(status=status)

    def Watch(  # noqa: N802  # the generated servicer's name
        self,
        request: health_pb2.HealthCheckRequest,
        context: grpc.ServicerContext,
        send_response_callback: Any = None,
    ) -> Any:
        """Watch a served name; for any other, one SERVICE_UNKNOWN and the call ends."""
        if request.service in self._served:
            return super().Watch(request, context, send_response_callback)
        unknown = health_pb2.HealthCheckResponse(
            status=health_pb2.HealthCheckResponse.SERVICE_UNKNOWN
        )
        if send_response_callback is None:  # a server without non-blocking streams
            return iter((unknown,))
        send_response_callback(unknown)
        send_response_callback(None)  # ends the call, as the stock servicer's close does
        return None

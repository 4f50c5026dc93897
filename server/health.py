"""The server's ``grpc.health.v1`` service on ``grpc.aio``: the names it serves, and no other.

Health answers without a credential (load balancers and probes carry none),
so nothing a caller names may be kept: the stock ``HealthServicer`` records
every name a ``Watch`` asks about, for good, and 120 calls with 8 MiB names
grew a server by 1 GB (issue 13, item 1). `ServedHealth` answers the served
names as the stock one does and refuses the rest without keeping them.

Its handlers are coroutines on the server's event loop: an open ``Watch``
costs no thread (a thread-pool Watch would hold one of the few unary threads
for as long as the probe watches). Its status is set from sync code (start,
`shutdown`), from any thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterable
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

__all__ = ["ServedHealth"]

_Context = grpc.aio.ServicerContext[Any, Any]


class ServedHealth(health_pb2_grpc.HealthServicer):  # type: ignore[misc]  # untyped base
    """``grpc.health.v1`` for the services this server serves, and no other name.

    A name outside ``services`` is answered as the health protocol says
    (``Check``: NOT_FOUND; ``Watch``: one SERVICE_UNKNOWN), but a Watch on
    it then ends instead of staying open, so it is never recorded and holds
    nothing; `set` refuses new names. After `enter_graceful_shutdown` every
    served name is NOT_SERVING for good, as with the stock servicer.
    """

    def __init__(self, services: Iterable[str]) -> None:
        super().__init__()
        self._served = frozenset(services)
        self._lock = threading.Lock()
        self._status: dict[str, int] = {}
        self._watched: set[str] = set()
        self._watchers = 0
        self._shutting_down = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed = asyncio.Event()  # replaced on the loop at every change

    @property
    def watched(self) -> frozenset[str]:
        """The names that have ever had a watcher (bounded by the served names)."""
        with self._lock:
            return frozenset(self._watched)

    @property
    def watchers(self) -> int:
        """Watch calls open now."""
        with self._lock:
            return self._watchers

    def set(self, service: str, status: int) -> None:
        """Set a served name's status (from any thread); a name not served here is a bug."""
        if service not in self._served:
            raise ValueError(f"health: {service!r} is not a service of this server")
        with self._lock:
            if self._shutting_down:
                return
            self._status[service] = status
        self._notify()

    def enter_graceful_shutdown(self) -> None:
        """Every served name NOT_SERVING, for good: load balancers stop sending agents here."""
        with self._lock:
            self._shutting_down = True
            for service in self._status:
                self._status[service] = health_pb2.HealthCheckResponse.NOT_SERVING
        self._notify()

    def status(self, service: str) -> int | None:
        """The status of ``service`` now, None if it has none."""
        with self._lock:
            return self._status.get(service)

    def _notify(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # closed meanwhile: nobody is watching
                loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        woken, self._changed = self._changed, asyncio.Event()
        woken.set()

    async def Check(  # noqa: N802  # the generated servicer's name
        self, request: health_pb2.HealthCheckRequest, context: _Context
    ) -> health_pb2.HealthCheckResponse:
        """The status of a served name; NOT_FOUND (and nothing kept) for any other."""
        status = self.status(request.service) if request.service in self._served else None
        if status is None:
            await context.abort(grpc.StatusCode.NOT_FOUND, "unknown service")
        return health_pb2.HealthCheckResponse(status=status)

    async def Watch(  # noqa: N802  # the generated servicer's name
        self, request: health_pb2.HealthCheckRequest, context: _Context
    ) -> None:
        """Watch a served name (one answer per change); any other: one SERVICE_UNKNOWN, ended."""
        service = request.service
        if service not in self._served:
            unknown = health_pb2.HealthCheckResponse.SERVICE_UNKNOWN
            await context.write(health_pb2.HealthCheckResponse(status=unknown))
            return
        self._loop = asyncio.get_running_loop()
        with self._lock:
            self._watched.add(service)
            self._watchers += 1
        try:
            last: int | None = None
            while True:
                changed = self._changed
                status = self.status(service)
                if status is None:
                    status = health_pb2.HealthCheckResponse.SERVICE_UNKNOWN
                if status != last:
                    await context.write(health_pb2.HealthCheckResponse(status=status))
                    last = status
                await changed.wait()
        finally:
            with self._lock:
                self._watchers -= 1

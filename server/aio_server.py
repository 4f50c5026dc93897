"""A ``grpc.aio`` server on its own event-loop thread, started and stopped from sync code.

The server process (`gearwatch.server.app`), the CLI and the tests are sync
code; the Ingest stream is a coroutine (`gearwatch.server.ingest_stream`).
`AioServer` runs one event loop in one thread for the server's whole life
and offers the calls a ``grpc.Server`` offers (``start``, ``stop(grace)``
returning an event to wait on, ``wait_for_termination``), so its users need
not know there is a loop. The thread pools the server uses (the batch pool
and the small pool running the sync Admin and interceptor code) belong to it
and end with it.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import grpc

__all__ = ["AioServer"]

log = logging.getLogger(__name__)

T = TypeVar("T")


class AioServer:
    """One ``grpc.aio.Server``, built and served on a private event-loop thread.

    Parameters
    ----------
    build : callable
        Builds the server (and binds its ports) on the loop: a ``grpc.aio``
        server must be made where it runs. An exception it raises is raised
        here, after the loop thread has ended.
    pools : sequence of ThreadPoolExecutor
        Pools the server's handlers use; shut down when the server stops.
    """

    def __init__(
        self,
        build: Callable[[], grpc.aio.Server],
        pools: tuple[ThreadPoolExecutor, ...] = (),
    ) -> None:
        self._pools = pools
        self._loop = asyncio.new_event_loop()
        self._stopped = threading.Event()
        self._stopping = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="gearwatch-grpc-loop", daemon=True)
        self._thread.start()
        try:
            self._server = self.call(self._build(build))
        except BaseException:
            self._end_loop()
            raise

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        """The event loop the server runs on."""
        return self._loop

    @staticmethod
    async def _build(build: Callable[[], grpc.aio.Server]) -> grpc.aio.Server:
        return build()

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_forever()
            self._loop.run_until_complete(self._loop.shutdown_asyncgens())
        finally:
            self._loop.close()
            for pool in self._pools:
                # Queued work still runs (a stream's lease release must not be
                # lost); the threads end once it is done, without being waited for.
                pool.shutdown(wait=False)
            self._stopped.set()

    def call(self, coroutine: Coroutine[Any, Any, T]) -> T:
        """Run ``coroutine`` on the server's loop and return its result (from another thread)."""
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result()

    def start(self) -> None:
        """Start serving on the bound ports."""
        self.call(self._server.start())

    def stop(self, grace: float | None) -> threading.Event:
        """Stop: refuse new calls, cancel those still open after ``grace`` seconds.

        Returns an event set once the server, its loop and its pools have
        ended (``stop(g).wait()`` as with ``grpc.Server``); a second call
        returns the same event.
        """
        with self._lock:
            if self._stopping:
                return self._stopped
            self._stopping = True
        future = asyncio.run_coroutine_threadsafe(self._server.stop(grace), self._loop)
        future.add_done_callback(lambda done: self._end_loop())
        return self._stopped

    def wait_for_termination(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped or ``timeout`` passed; True if it stopped."""
        return self._stopped.wait(timeout)

    def _end_loop(self) -> None:
        try:
            self._loop.call_soon_threadsafe(self._loop.stop)
        except RuntimeError:  # already closed
            return
        if threading.current_thread() is not self._thread:
            self._thread.join()

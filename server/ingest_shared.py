"""Which assets this replica holds on a shared store, acquired per stream and let go after.

On a store replicas share (PostgreSQL, docs/scale-out.md) an asset is served
here only while a stream of it is open here: another replica may own it
otherwise, and its series would go stale. `StreamHolds` is that bookkeeping
for `gearwatch.server.ingest.Ingest`: an asset is acquired and loaded fresh
from the store when a stream opens (its epoch bumped, so a former owner's
later commits are refused), counted as held by each open stream (one, or two
while one hands over), and dropped from memory and from the metrics (its
flat life revolutions kept, `ResultsBoard.retire`) when its last stream ends,
when an admin action loaded it without a stream, or at once when a commit
finds its ownership lost. On an SQLite store nothing is ever let go: its
assets stay served for the server's life.
"""

from __future__ import annotations

import logging
import threading

from gearwatch.server.config import ServerConfig
from gearwatch.server.grpc_errors import DatabaseUnavailableError
from gearwatch.server.metrics_board import ResultsBoard
from gearwatch.server.served_assets import ServedAsset, ServedAssets
from gearwatch.server.store_file import StoreError

__all__ = ["StreamHolds"]

log = logging.getLogger("gearwatch.server.ingest")  # one logger for the ingest path


class StreamHolds:
    """The open streams holding each asset of a shared store, and letting assets go.

    Parameters
    ----------
    config : ServerConfig
        Which assets are served (an unconfigured one is never acquired).
    served : ServedAssets
        The assets in memory, acquired into and dropped from.
    board : ResultsBoard
        The metrics a dropped asset's channels are retired from.
    shared : bool
        Whether the store is shared; if not, nothing is ever let go.
    """

    def __init__(
        self, config: ServerConfig, served: ServedAssets, board: ResultsBoard, *, shared: bool
    ) -> None:
        self._config = config
        self._served = served
        self._board = board
        self._shared = shared
        self._streams: dict[str, int] = {}
        """Open streams holding each asset (one, or two while one hands over)."""
        self._lock = threading.Lock()

    def take_over(self, name: str) -> ServedAsset | None:
        """``name`` acquired and loaded fresh for a new stream, counted as held.

        None if ``name`` is not configured. A store failure ends the stream
        UNAVAILABLE (`DatabaseUnavailableError`); its `release` undoes the count.
        """
        if self._config.pipeline_for(name) is None:
            return None
        with self._lock:
            self._streams[name] = self._streams.get(name, 0) + 1
        self._retire(self._served.drop(name))
        try:
            return self._served.take_over(name)
        except StoreError as exc:
            log.error("asset %s: not acquired from the shared state store: %s", name, exc)
            raise DatabaseUnavailableError(str(exc)) from exc

    def release(self, asset: str) -> None:
        """A stream of ``asset`` ended: on a shared store, drop it once no stream holds it."""
        if not self._shared:
            return
        with self._lock:
            held = self._streams.get(asset, 0) - 1
            if held > 0:
                self._streams[asset] = held
                return
            self._streams.pop(asset, None)
        self._retire(self._served.drop(asset))

    def drop_unheld(self, asset: str) -> None:
        """On a shared store, drop ``asset`` if no stream holds it here.

        After an admin action, which loads an asset that is not in memory:
        one no stream holds here must not stay.
        """
        if not self._shared:
            return
        with self._lock:
            if self._streams.get(asset, 0) > 0:
                return
        self._retire(self._served.drop(asset))

    def lost(self, asset: str) -> None:
        """``asset``'s ownership was lost at a commit: drop it at once (its stream ends)."""
        self._retire(self._served.drop(asset))
        log.warning("asset %s: dropped from memory and metrics (ownership lost)", asset)

    def _retire(self, dropped: ServedAsset | None) -> None:
        """Take a dropped asset's channels off the board, their life revolutions kept flat."""
        if dropped is None:
            return
        with dropped.lock:  # a batch being applied finishes first
            keys = [unit.key for unit in dropped.every_channel()]
        for key in keys:
            self._board.retire(key)

"""The ownership fence's vocabulary: an asset's epoch, and the error of a superseded owner.

Apart from `gearwatch.server.store_postgres` (which needs psycopg, an
optional extra), so the gRPC error mapping and the ingest can name
`OwnershipLostError` on a server that runs SQLite only.
"""

from __future__ import annotations

from typing import NewType

from gearwatch.server.store_file import StoreError

__all__ = ["Epoch", "OwnershipLostError"]

Epoch = NewType("Epoch", int)
"""An asset's ownership generation: every `PostgresStateStore.acquire` makes a higher one."""


class OwnershipLostError(StoreError):
    """Another store acquired the asset since this one did: the commit was refused, nothing written.

    The stream that committed must end (``UNAVAILABLE``: the agent reconnects
    and reaches the asset's owner); the stored record is the newer owner's.
    ``reason`` is its label of ``gearwatch_store_errors_total``.
    """

    reason = "ownership_lost"

    def __init__(self, message: str, asset: str) -> None:
        super().__init__(message)
        self.asset = asset

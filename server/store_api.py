"""What the server needs of a state store (`StateStore`), and what it reads back from one.

Kept apart from the SQLite store (`gearwatch.server.store`) so another
database can implement the same small interface.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from gearwatch.server.state import AssetState, RecordSummary

__all__ = ["AssetRecord", "StateStore", "WriteStats"]


@dataclass(frozen=True)
class AssetRecord:
    """What the store holds for one asset.

    Attributes
    ----------
    asset : str
        The asset id.
    last_sequence : int or None
        Highest committed frame sequence number; None if the state was reset
        while keeping the record.
    state : AssetState or None
        The asset's detectors and latest results (checksum verified); None
        after `forget_state`.
    revolutions : int
        Revolutions applied over the asset's life.
    updated_at : float
        Unix time of the last write.
    """

    asset: str
    last_sequence: int | None
    state: AssetState | None
    revolutions: int
    updated_at: float

    @property
    def pipeline_state(self) -> dict[str, Any] | None:
        """The detectors' state in the form `AssetPipeline.save_state` gives (None if forgotten)."""
        return None if self.state is None else self.state.pipeline_state()


@dataclass(frozen=True)
class WriteStats:
    """What `SqliteStateStore.commit` has written since the store was opened.

    The benchmarks read it to report bytes per asset and batch and records
    per fsync.
    """

    transactions: int
    """Transactions (each one fsync of the WAL)."""
    records: int
    """Records committed in them."""
    state_bytes: int
    """Bytes of state written in them: rows' text and the parts that changed."""


class StateStore(Protocol):
    """What the server needs from a state store; kept small so other databases fit."""

    def acquire(self, asset: str) -> int:
        """Become the owner of ``asset`` (at every stream open, before loading it); its epoch.

        A shared store (PostgreSQL) bumps the asset's epoch, so the previous
        owner's later commits are refused (`OwnershipLostError`); a store
        with one owner by construction (an SQLite file under its lock)
        returns 0. Raises `StoreError` if the store cannot.
        """
        ...

    def load(self, asset: str) -> AssetRecord | None:
        """The record of ``asset``, or None if it has none."""
        ...

    def load_summaries(self) -> dict[str, RecordSummary]:
        """Every row's summary by key (checksum verified, parts not read): what a start needs."""
        ...

    def load_all(self) -> dict[str, AssetRecord]:
        """Every record, by asset id."""
        ...

    def commit(
        self,
        asset: str,
        last_sequence: int,
        state: AssetState,
        revolutions: int,
    ) -> None:
        """Store state and sequence number in one transaction, durably, before returning.

        Raises `StoreError` (and keeps the previous record) if it cannot.
        """
        ...

    def commit_rows(self, records: Sequence[tuple[str, int, AssetState, int]]) -> None:
        """Store ``(key, last_sequence, state, revolutions)`` records in one transaction.

        All or none, durably, before returning: the rows of one asset's
        channels. Raises `StoreError` (and keeps every previous record) if it
        cannot.
        """
        ...

    def delete(self, asset: str) -> bool:
        """Remove the record of ``asset``; False if it had none."""
        ...

    def forget_sequence(self, asset: str) -> bool:
        """Forget the committed sequence number; keep the state and life revolutions.

        An operator's remedy for an agent whose numbering restarted (a new
        agent box, a fresh buffer) or was pushed near the top of the range:
        its next frame is the asset's first position again. False if the
        asset has no record.
        """
        ...

    def forget_state(self, asset: str) -> bool:
        """Drop the pipeline state but keep sequence number and life revolutions.

        This is what a re-learn after a repair wants: the detectors start
        learning anew, while frames already committed are still recognised as
        such. False if the asset has no record.
        """
        ...

    def assets(self) -> list[str]:
        """Asset ids with a record, sorted."""
        ...

    def close(self) -> None:
        """Release the store; further calls raise `StoreError`."""
        ...

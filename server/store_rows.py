"""One record as the state store writes it: checked, encoded, checksummed, weighed.

`gearwatch.server.store` takes a commit's arguments to a `StoreRow` here,
before it takes any lock, so the costly part of a commit (encoding the state)
runs beside other assets' writes rather than behind them.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from gearwatch.server.record_codec import EncodedRecord, encode_record
from gearwatch.server.state import AssetState, RecordSummary, StateRecordError, StateSummary
from gearwatch.server.store_file import StoreError

__all__ = ["StoreRow", "make_row", "record_checksum", "summarise_row"]


def record_checksum(
    asset: str, last_sequence: int | None, revolutions: int, text: str | None
) -> str:
    """sha256 (hex) of one record: asset, sequence, life revolutions and the state's exact bytes."""
    head = f"{asset}\x00{last_sequence}\x00{revolutions}\x00".encode()
    body = b"\x00" if text is None else b"\x01" + text.encode()
    return hashlib.sha256(head + body).hexdigest()


def summarise_row(
    where: str, row: tuple[object, ...], checksum_error: Callable[[str], StoreError]
) -> RecordSummary:
    """The summary of one ``asset_state`` row (`COLUMNS` order), its checksum verified.

    Its parts are not read: they are verified when the record is loaded whole.
    ``where`` names the store in errors; ``checksum_error(asset)`` is the
    store's error for a row that fails its checksum.
    """
    asset, last_sequence, text, checksum, revolutions, _ = row
    if (
        not isinstance(asset, str)
        or not isinstance(text, str | None)
        or not isinstance(revolutions, int)
        or not isinstance(last_sequence, int | None)
    ):
        raise StoreError(f"{where}: asset {asset!r}: stored record is damaged (types)")
    if record_checksum(asset, last_sequence, revolutions, text) != checksum:
        raise checksum_error(asset)
    try:
        state = None if text is None else StateSummary.from_row_text(asset, text)
    except StateRecordError as exc:
        raise StoreError(f"{where}: {exc}") from exc
    return RecordSummary(asset, last_sequence, revolutions, state)


@dataclass(frozen=True)
class StoreRow:
    """One record as written: the row (asset, sequence, text, sha256, revolutions, time), parts."""

    values: tuple[str, int, str, str, int, float]
    parts: dict[str, tuple[str, str]]

    @property
    def asset(self) -> str:
        """The asset the row is of."""
        return self.values[0]

    def weight(self, stored: Mapping[str, str] | None) -> int:
        """Bytes the row will write, given the sha256 by path of its parts on disk (if known).

        What the group commit bounds a transaction by
        (`gearwatch.server.group_commit`): parts already stored are not
        written again, so only the others count.
        """
        known = stored or {}
        changed = sum(len(b) for p, (b, d) in self.parts.items() if known.get(p) != d)
        return len(self.values[2]) + changed


def _encode_state(asset: str, state: AssetState) -> EncodedRecord:
    """Compact JSON text of ``state`` (NaN as ``NaN``: learning-phase scores may hold it)."""
    if not isinstance(state, AssetState):
        raise StoreError(f"asset {asset!r}: state must be an AssetState, got {type(state)}")
    if state.asset != asset:
        raise StoreError(f"asset {asset!r}: the state given is of asset {state.asset!r}")
    try:
        return encode_record(state)
    except StateRecordError as exc:
        raise StoreError(str(exc)) from exc


def make_row(asset: str, last_sequence: int, state: AssetState, revolutions: int) -> StoreRow:
    """The checked, encoded and checksummed row (done before any lock is taken)."""
    _check_commit_args(asset, last_sequence, revolutions)
    encoded = _encode_state(asset, state)
    checksum = record_checksum(asset, last_sequence, revolutions, encoded.text)
    values = (asset, last_sequence, encoded.text, checksum, revolutions, time.time())
    return StoreRow(values, encoded.parts)


def _check_commit_args(asset: str, last_sequence: int, revolutions: int) -> None:
    if not isinstance(asset, str) or not asset:
        raise StoreError(f"asset id must be a non-empty string, got {asset!r}")
    for name, value in (("last_sequence", last_sequence), ("revolutions", revolutions)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise StoreError(f"asset {asset!r}: {name} must be an integer ≥ 0, got {value!r}")

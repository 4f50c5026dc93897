"""A stored asset's row, read for its own fields: what a start needs without the detectors.

A server with thousands of stored assets cannot build and restore every
pipeline before it answers its first stream: the detectors' own state is most
of a record, and much of it lives in parts (`gearwatch.server.record_codec`).
What it needs of an asset until that asset is first used is small: position,
life count, each slot's fingerprint, phase and latest results.
`StateSummary` is that, read from the record's row alone
(`StateSummary.from_row_text`), without its parts or the detectors' own
state; `RecordSummary` is a store row so summarised (what a store's
``load_summaries`` gives). A server restores an asset's detectors from the
whole record when it is first used (`gearwatch.server.served_assets`), so a
start with thousands of assets reads a few kilobytes of each.

The row's own fields are checked here (`RecordReader`), and the whole record
(`gearwatch.server.state.AssetState.from_json`) is read with the same
checks, adding its slots' parameters and detector state: a row a start
accepts is one the restore accepts, and a row that is not this version
(`STATE_VERSION`) raises `StateRecordError` naming the asset.
`gearwatch.server.state` re-exports the names its importers know it by.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from gearwatch.plugins.detector import Phase

if TYPE_CHECKING:
    from gearwatch.server.state import AssetState, SlotState

__all__ = [
    "STATE_VERSION",
    "LatestResult",
    "RecordReader",
    "RecordSummary",
    "SlotSummary",
    "StateRecordError",
    "StateSummary",
]

STATE_VERSION = 2
"""Version of the `AssetState` layout (1 was the untyped, unfingerprinted dict)."""


class StateRecordError(ValueError):
    """A stored record is not a valid `AssetState` of this version; the message names the asset."""


@dataclass(frozen=True)
class LatestResult:
    """A monitoring detector's last row: C_dd, score, S_d, σ_r² (None where it has none)."""

    cdd: int
    score: float | None
    threshold: float | None
    residual_variance: float | None = None

    def values(self) -> dict[str, float | None]:
        """As a mapping of the field names (what the metrics board restores from)."""
        return {
            "cdd": self.cdd,
            "score": self.score,
            "threshold": self.threshold,
            "residual_variance": self.residual_variance,
        }


_ASSET_KEYS = frozenset(
    {
        "version",
        "asset",
        "learn_revolutions",
        "revolutions",
        "samples_per_rev",
        "last_timestamp",
        "slots",
        "sensor_faults",
    }
)
_SLOT_KEYS = frozenset(
    {
        "name",
        "plugin",
        "plugin_version",
        "params",
        "fingerprint",
        "phase",
        "learned",
        "state",
        "latest",
    }
)
_LATEST_KEYS = frozenset({"cdd", "score", "threshold", "residual_variance"})
_HEX = frozenset("0123456789abcdef")


class RecordReader:
    """Strict field checks for one asset's record; every error names the asset and the field.

    A summary reads a row's fields with it, the whole record
    (`gearwatch.server.state.AssetState.from_plain`) those and its slots'
    parameters and state: one set of checks for both.
    """

    def __init__(self, asset: str) -> None:
        self.asset = asset

    def fail(self, where: str, expected: str, value: Any) -> StateRecordError:
        """The error for ``where`` holding ``value`` instead of ``expected``."""
        return StateRecordError(
            f"asset {self.asset!r}: stored state: {where}: expected {expected}, got {value!r}"
        )

    def keys(self, data: Any, where: str, keys: frozenset[str]) -> None:
        """Check ``data`` is a mapping of exactly ``keys``: a missing or unknown one is named."""
        if not isinstance(data, dict):
            raise self.fail(where or "record", "a mapping", type(data).__name__)
        if set(data) != keys:
            missing, unknown = sorted(keys - set(data)), sorted(set(data) - keys, key=str)
            raise StateRecordError(
                f"asset {self.asset!r}: stored state{' ' + where if where else ''}: "
                f"missing keys {missing}, unknown keys {unknown}"
            )

    def count(self, value: Any, where: str, least: int = 0) -> int:
        """An integer ≥ ``least`` (a bool is not one)."""
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise self.fail(where, f"an integer ≥ {least}", value)
        return value

    def optional_count(self, value: Any, where: str) -> int | None:
        """None, or an integer ≥ 1."""
        return None if value is None else self.count(value, where, least=1)

    def optional_float(self, value: Any, where: str) -> float | None:
        """None, or a number (any: `finite` is the check that excludes NaN and infinity)."""
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(where, "a number or null", value)
        return float(value)

    def finite(self, value: Any, where: str) -> float | None:
        """None, or a finite number."""
        number = self.optional_float(value, where)
        if number is not None and not math.isfinite(number):
            raise self.fail(where, "a finite number or null", value)
        return number

    def text(self, value: Any, where: str) -> str:
        """A non-empty string."""
        if not isinstance(value, str) or not value:
            raise self.fail(where, "a non-empty string", value)
        return value

    def optional_mapping(self, value: Any, where: str) -> dict[str, Any] | None:
        """None, or a mapping (left as it is: a detector's own state is its to check)."""
        if value is not None and not isinstance(value, dict):
            raise self.fail(where, "a mapping or null", value)
        return value

    def slot_head(self, data: Any, where: str) -> dict[str, Any]:
        """The slot's fields, checked, but its parameters and state (a row may hold them as parts).

        The keys are those `SlotSummary` and `gearwatch.server.state.SlotState` share.
        """
        self.keys(data, where, _SLOT_KEYS)
        name = self.text(data["name"], f"{where}.name")
        fingerprint = self.text(data["fingerprint"], f"{where}.fingerprint")
        if len(fingerprint) != 64 or not _HEX.issuperset(fingerprint):
            raise self.fail(f"{where}.fingerprint", "a sha256 in hex", fingerprint)
        try:
            phase = Phase(data["phase"])
        except ValueError:
            raise self.fail(f"{where}.phase", "'learning' or 'monitoring'", data["phase"]) from None
        version = data["plugin_version"]
        if version is not None and not isinstance(version, str):
            raise self.fail(f"{where}.plugin_version", "a string or null", version)
        latest = None
        if data["latest"] is not None:
            if phase is not Phase.MONITORING:
                raise self.fail(f"{where}.latest", "null while learning", data["latest"])
            latest = self.latest(data["latest"], f"{where}.latest")
        return {
            "name": name,
            "plugin": self.text(data["plugin"], f"{where}.plugin"),
            "plugin_version": version,
            "fingerprint": fingerprint,
            "phase": phase,
            "learned": self.count(data["learned"], f"{where}.learned"),
            "latest": latest,
        }

    def latest(self, item: Any, where: str) -> LatestResult:
        """A monitoring slot's latest results: C_dd 0 or 1, finite numbers or null."""
        self.keys(item, where, _LATEST_KEYS)
        cdd = item["cdd"]
        if cdd not in (0, 1) or isinstance(cdd, bool):
            raise self.fail(f"{where}.cdd", "0 or 1", cdd)
        return LatestResult(
            cdd=int(cdd),
            score=self.finite(item["score"], f"{where}.score"),
            threshold=self.finite(item["threshold"], f"{where}.threshold"),
            residual_variance=self.finite(item["residual_variance"], f"{where}.residual_variance"),
        )

    def head(self, data: Any) -> dict[str, Any]:
        """The record's own fields, checked (version and asset included), and its slot list."""
        self.keys(data, "", _ASSET_KEYS)
        version = data["version"]
        if version != STATE_VERSION:
            raise StateRecordError(
                f"asset {self.asset!r}: stored state version {version!r}, this gearwatch reads "
                f"{STATE_VERSION}"
            )
        if data["asset"] != self.asset:
            raise StateRecordError(
                f"asset {self.asset!r}: the stored state is of asset {data['asset']!r}"
            )
        if not isinstance(data["slots"], list):
            raise StateRecordError(f"asset {self.asset!r}: slots: expected a list")
        return {
            "learn_revolutions": self.count(
                data["learn_revolutions"], "learn_revolutions", least=1
            ),
            "revolutions": self.count(data["revolutions"], "revolutions"),
            "samples_per_rev": self.optional_count(data["samples_per_rev"], "samples_per_rev"),
            "last_timestamp": self.optional_float(data["last_timestamp"], "last_timestamp"),
        }


@dataclass(frozen=True, slots=True)
class SlotSummary:
    """A stored slot without its parameters and detector state: `SlotState` less its bulk."""

    name: str
    plugin: str
    plugin_version: str | None
    fingerprint: str
    phase: Phase
    learned: int
    latest: LatestResult | None = None

    @classmethod
    def of(cls, slot: SlotState) -> SlotSummary:
        """The summary of a whole stored slot."""
        return cls(
            slot.name,
            slot.plugin,
            slot.plugin_version,
            slot.fingerprint,
            slot.phase,
            slot.learned,
            slot.latest,
        )


@dataclass(frozen=True, slots=True)
class StateSummary:
    """What a stored `AssetState` says before its detectors are restored.

    Examples
    --------
    >>> from gearwatch.server.state import AssetState
    >>> state = AssetState("gb", learn_revolutions=50, revolutions=7, last_timestamp=1.5)
    >>> StateSummary.from_row_text("gb", state.to_json()) == StateSummary.of(state)
    True
    """

    asset: str
    learn_revolutions: int
    revolutions: int
    samples_per_rev: int | None
    last_timestamp: float | None
    slots: tuple[SlotSummary, ...]

    @classmethod
    def of(cls, state: AssetState) -> StateSummary:
        """The summary of a whole record."""
        return cls(
            state.asset,
            state.learn_revolutions,
            state.revolutions,
            state.samples_per_rev,
            state.last_timestamp,
            tuple(SlotSummary.of(s) for s in state.slots),
        )

    @classmethod
    def from_row_text(cls, asset: str, text: str) -> StateSummary:
        """The summary of a record from its row's JSON text alone, parts left unread.

        The row is `AssetState.to_json` or what `gearwatch.server.record_codec`
        writes (the same keys; a large value replaced by a reference to its
        part): every field read here is checked as `AssetState.from_plain`
        checks it, and a record that is not this version raises
        `StateRecordError` naming the asset. Slots' parameters and detector
        state are not read (they may be parts): the whole record is checked
        when the asset's detectors are restored from it.
        """
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise StateRecordError(f"asset {asset!r}: stored state is not JSON: {exc}") from None
        r = RecordReader(asset)
        head = r.head(data)
        slots = tuple(
            SlotSummary(**r.slot_head(item, f"slots[{i}]")) for i, item in enumerate(data["slots"])
        )
        return cls(asset=asset, slots=slots, **head)

    def latest(self) -> dict[str, LatestResult]:
        """Each monitoring slot's latest results, by detector."""
        return {s.name: s.latest for s in self.slots if s.latest is not None}


@dataclass(frozen=True, slots=True)
class RecordSummary:
    """A store row without its parts: an `AssetRecord` whose state is summarised.

    What a store's ``load_summaries`` gives per key (the record's checksum
    verified; its parts are verified when the record is loaded whole).
    """

    key: str
    """The store key: an asset id, or ``ASSET#CHANNEL``."""
    last_sequence: int | None
    revolutions: int
    state: StateSummary | None
    """None after the state was forgotten (relearn)."""

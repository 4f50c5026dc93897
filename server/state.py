"""The stored state of one asset: one typed, versioned record, and the identity of its detectors.

`AssetState` is what the server commits for an asset after every block, what
it restores on start, what ``gearwatch status --state`` prints and what the
soak checks compare with a replay. Per detector slot (`SlotState`) it holds the
plugin's name and version, the detector's resolved parameters and their
**fingerprint**, the learned count and phase, the detector's own saved state,
and its latest results (monitoring slots only: a learning slot has none, so
nothing learned before a re-learn survives it).

The fingerprint (`SlotIdentity.fingerprint`) is the sha256 of the canonical
JSON (sorted keys, no whitespace) of the slot's name, plugin, resolved
parameters (what the detector's ``params()`` reports, defaults filled in; for
a detector without it, the factory's keyword defaults overlaid with the
configured ``params``) and the pipeline's ``learn_revolutions``. A baseline learned under
other parameters is never applied: `mismatches` lists, per detector, the keys
that differ with their old and new values, and the server refuses to start
(`StateMismatchError`). The plugin version is recorded but not fingerprinted:
an upgrade keeps baselines unless it changes a default, and the detector's
own ``restore_state`` refuses a state format it cannot read.

`AssetState.to_json` and `AssetState.from_json` validate strictly; a record
that does not parse as this version raises `StateRecordError` naming the asset.

What a start reads of a record without restoring its detectors is
`gearwatch.server.state_summary` (`StateSummary`, `RecordSummary`). It also
holds the checks of a row's own fields (`RecordReader`, with
`StateRecordError`, `LatestResult` and `STATE_VERSION`, all importable from
here as before): a whole record is read with the same checks plus its slots'
parameters and detector state, so a summary and a record reject the same rows.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from importlib import metadata
from typing import Any

from gearwatch.common.config_file import ConfigError
from gearwatch.plugins.detector import Phase
from gearwatch.plugins.registry import Registration
from gearwatch.server.pipeline import PIPELINE_STATE_VERSION, AssetPipeline
from gearwatch.server.pipeline_config import DetectorSpec
from gearwatch.server.state_summary import (
    STATE_VERSION,
    LatestResult,
    RecordReader,
    RecordSummary,
    SlotSummary,
    StateRecordError,
    StateSummary,
)

__all__ = [
    "STATE_VERSION",
    "AssetState",
    "LatestResult",
    "ParameterMismatch",
    "RecordSummary",
    "SlotIdentity",
    "SlotState",
    "SlotSummary",
    "StateMismatchError",
    "StateRecordError",
    "StateSummary",
    "canonical_json",
    "capture",
    "identify",
    "identify_pipeline",
    "mismatches",
]

_JSON_SCALARS = (type(None), bool, int, float, str)


def canonical_json(value: Any) -> str:
    """Sorted keys, no whitespace, strict numbers: the text a fingerprint is taken of.

    >>> canonical_json({"b": 1, "a": [True, None]})
    '{"a":[true,null],"b":1}'
    """
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False, default=str)


# -- identity of a configured detector ----------------------------------------------


@dataclass(frozen=True)
class SlotIdentity:
    """What a detector slot is configured as; its `fingerprint` is what a baseline is bound to."""

    name: str
    plugin: str
    plugin_version: str | None
    params: Mapping[str, Any]
    """The factory's keyword defaults overlaid with the configured parameters."""
    learn_revolutions: int

    @cached_property
    def fingerprint(self) -> str:
        """sha256 (hex) of the canonical JSON of name, plugin, params and learn_revolutions."""
        text = canonical_json(
            {
                "name": self.name,
                "plugin": self.plugin,
                "params": dict(self.params),
                "learn_revolutions": self.learn_revolutions,
            }
        )
        return hashlib.sha256(text.encode()).hexdigest()


def _defaults(registration: Registration | None) -> dict[str, Any]:
    """The factory's keyword parameters with a plain default (None, bool, number, str)."""
    if registration is None:
        return {}
    try:
        signature = inspect.signature(registration.factory)
    except (TypeError, ValueError):
        return {}
    kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return {
        p.name: p.default
        for p in signature.parameters.values()
        if p.kind in kinds
        and p.default is not inspect.Parameter.empty
        and isinstance(p.default, _JSON_SCALARS)
    }


def _plugin_version(registration: Registration | None) -> str | None:
    """``1.2`` of ``entry point dist==1.2``; gearwatch's own version for a built-in."""
    if registration is None:
        return None
    if "==" in registration.source:
        return registration.source.rsplit("==", 1)[1]
    if registration.source == "built-in":
        return _gearwatch_version()
    return None


@functools.cache
def _gearwatch_version() -> str | None:
    """The installed gearwatch's version, read once.

    The metadata lookup parses files (≈ 3 ms), and every detector of every
    asset asks at start: 40 % of a 5,000-asset start.
    """
    try:
        return metadata.version("gearwatch")
    except metadata.PackageNotFoundError:
        return None


def _resolved(
    spec: DetectorSpec, registration: Registration | None, detector: object | None
) -> dict[str, Any]:
    """The detector's own ``params()`` if it has them, else factory defaults + configured."""
    params = getattr(detector, "params", None)
    if callable(params):
        reported = params()
        if isinstance(reported, Mapping):
            return {**dict(spec.params), **dict(reported)}
    return {**_defaults(registration), **dict(spec.params)}


def identify(
    spec: DetectorSpec,
    learn_revolutions: int,
    registration: Registration | None,
    detector: object | None = None,
) -> SlotIdentity:
    """The identity of the detector ``spec`` builds.

    ``registration`` is its plugin's, if known; ``detector`` an instance built
    from ``spec``, whose ``params()`` (if it has that method) are the resolved
    parameters.
    """
    params = _resolved(spec, registration, detector)
    return SlotIdentity(
        spec.name, spec.plugin, _plugin_version(registration), params, learn_revolutions
    )


def identify_pipeline(
    pipeline: AssetPipeline, registrations: Sequence[Registration]
) -> tuple[SlotIdentity, ...]:
    """The identity of every detector of ``pipeline``, in its order."""
    by_name = {r.name: r for r in registrations}
    detectors = {slot.name: slot.detector for slot in pipeline.slots}
    config = pipeline.config
    return tuple(
        identify(spec, config.learn_revolutions, by_name.get(spec.plugin), detectors.get(spec.name))
        for spec in config.detectors
    )


# -- the record ------------------------------------------------------------------------


@dataclass(frozen=True)
class SlotState:
    """One detector slot of an asset, as stored."""

    name: str
    plugin: str
    plugin_version: str | None
    params: Mapping[str, Any]
    fingerprint: str
    phase: Phase
    learned: int
    detector_state: Mapping[str, Any]
    """What the detector's own ``save_state`` returned."""
    latest: LatestResult | None = None
    """The last results; None while learning."""


@dataclass(frozen=True)
class AssetState:
    """Everything the server keeps about one asset between blocks and across restarts.

    Examples
    --------
    >>> state = AssetState("gb", learn_revolutions=50, revolutions=0)
    >>> AssetState.from_json("gb", state.to_json()) == state
    True
    """

    asset: str
    learn_revolutions: int
    revolutions: int
    samples_per_rev: int | None = None
    last_timestamp: float | None = None
    slots: tuple[SlotState, ...] = ()
    sensor_faults: Mapping[str, Any] | None = None
    version: int = field(default=STATE_VERSION)

    def slot(self, name: str) -> SlotState | None:
        """The slot ``name``, or None."""
        return next((s for s in self.slots if s.name == name), None)

    def pipeline_state(self) -> dict[str, Any]:
        """The slots in the form `AssetPipeline.restore_state` takes."""
        return {
            "version": PIPELINE_STATE_VERSION,
            "revolutions": self.revolutions,
            "detectors": {
                s.name: {"plugin": s.plugin, "learned": s.learned, "state": dict(s.detector_state)}
                for s in self.slots
            },
            "sensor_faults": None if self.sensor_faults is None else dict(self.sensor_faults),
        }

    def latest(self) -> dict[str, LatestResult]:
        """Each monitoring slot's latest results, by detector."""
        return {s.name: s.latest for s in self.slots if s.latest is not None}

    def to_plain(self) -> dict[str, Any]:
        """JSON-ready data (NaN stays NaN: a learning detector's state may hold it)."""
        return {
            "version": self.version,
            "asset": self.asset,
            "learn_revolutions": self.learn_revolutions,
            "revolutions": self.revolutions,
            "samples_per_rev": self.samples_per_rev,
            "last_timestamp": self.last_timestamp,
            "slots": [_slot_plain(s) for s in self.slots],
            "sensor_faults": None if self.sensor_faults is None else dict(self.sensor_faults),
        }

    def to_json(self) -> str:
        """Compact JSON text (``NaN`` as Python's JSON extension, read back exactly)."""
        try:
            return json.dumps(self.to_plain(), separators=(",", ":"), allow_nan=True)
        except (TypeError, ValueError) as exc:
            raise StateRecordError(
                f"asset {self.asset!r}: state is not JSON-serialisable: {exc}"
            ) from exc

    @classmethod
    def from_json(cls, asset: str, text: str) -> AssetState:
        """Parse and validate the record of ``asset``; `StateRecordError` names what is wrong."""
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise StateRecordError(f"asset {asset!r}: stored state is not JSON: {exc}") from None
        return cls.from_plain(asset, data)

    @classmethod
    def from_plain(cls, asset: str, data: Any) -> AssetState:
        """Validate ``data`` (what `to_plain` returned) as the record of ``asset``."""
        r = RecordReader(asset)
        head = r.head(data)
        slots = tuple(_slot(r, item, f"slots[{i}]") for i, item in enumerate(data["slots"]))
        return cls(
            asset=asset,
            slots=slots,
            sensor_faults=r.optional_mapping(data["sensor_faults"], "sensor_faults"),
            **head,
        )


def _slot(r: RecordReader, data: Any, where: str) -> SlotState:
    """A whole stored slot: the fields its summary holds, and its parameters and detector state."""
    head = r.slot_head(data, where)
    params = r.optional_mapping(data["params"], f"{where}.params")
    state = r.optional_mapping(data["state"], f"{where}.state")
    if params is None or state is None:
        raise r.fail(where, "params and state mappings", None)
    return SlotState(params=params, detector_state=state, **head)


def _slot_plain(s: SlotState) -> dict[str, Any]:
    latest = s.latest
    return {
        "name": s.name,
        "plugin": s.plugin,
        "plugin_version": s.plugin_version,
        "params": dict(s.params),
        "fingerprint": s.fingerprint,
        "phase": s.phase.value,
        "learned": s.learned,
        "state": dict(s.detector_state),
        "latest": None
        if latest is None
        else {
            "cdd": latest.cdd,
            "score": latest.score,
            "threshold": latest.threshold,
            "residual_variance": latest.residual_variance,
        },
    }


# -- from a pipeline, and against a configuration ------------------------------------


def capture(
    pipeline: AssetPipeline,
    identities: Sequence[SlotIdentity],
    *,
    latest: Mapping[str, LatestResult],
    samples_per_rev: int | None,
    last_timestamp: float | None,
) -> AssetState:
    """The record of ``pipeline`` now; ``latest`` is kept for monitoring slots only."""
    saved = pipeline.save_state()
    by_name = {i.name: i for i in identities}
    slots = []
    for slot in pipeline.slots:
        identity = by_name[slot.name]
        phase = slot.detector.phase
        slots.append(
            SlotState(
                name=slot.name,
                plugin=slot.plugin,
                plugin_version=identity.plugin_version,
                params=identity.params,
                fingerprint=identity.fingerprint,
                phase=phase,
                learned=slot.learned,
                detector_state=saved["detectors"][slot.name]["state"],
                latest=latest.get(slot.name) if phase is Phase.MONITORING else None,
            )
        )
    return AssetState(
        asset=pipeline.asset,
        learn_revolutions=pipeline.config.learn_revolutions,
        revolutions=pipeline.revolutions,
        samples_per_rev=samples_per_rev,
        last_timestamp=last_timestamp,
        slots=tuple(slots),
        sensor_faults=saved["sensor_faults"],
    )


@dataclass(frozen=True)
class ParameterMismatch:
    """A stored slot learned under other parameters than the configured ones."""

    asset: str
    detector: str
    differences: tuple[tuple[str, Any, Any], ...]
    """(key, stored value, configured value); empty if only the fingerprint tells."""

    def __str__(self) -> str:
        changes = ", ".join(
            f"{key} {canonical_json(old)} → {canonical_json(new)}"
            for key, old, new in self.differences
        )
        return (
            f"asset {self.asset!r}, detector {self.detector!r}: "
            f"{changes or 'the parameter fingerprint differs'}"
        )


def mismatches(state: AssetState, identities: Sequence[SlotIdentity]) -> list[ParameterMismatch]:
    """The configured slots whose stored baseline was learned under other parameters."""
    out = []
    for identity in identities:
        stored = state.slot(identity.name)
        if stored is None or stored.fingerprint == identity.fingerprint:
            continue
        differences: list[tuple[str, Any, Any]] = []
        if stored.plugin != identity.plugin:
            differences.append(("plugin", stored.plugin, identity.plugin))
        if state.learn_revolutions != identity.learn_revolutions:
            differences.append(
                ("learn_revolutions", state.learn_revolutions, identity.learn_revolutions)
            )
        for key in sorted(set(stored.params) | set(identity.params)):
            old, new = stored.params.get(key), identity.params.get(key)
            if canonical_json(old) != canonical_json(new):
                differences.append((f"params.{key}", old, new))
        out.append(ParameterMismatch(state.asset, identity.name, tuple(differences)))
    return out


class StateMismatchError(ConfigError):
    """Stored baselines were learned under other detector parameters than configured.

    The server does not start: a baseline must not be applied to a detector it
    was not learned for, and re-learning silently could learn on a machine
    that is already damaged. Either put the previous parameters back, or, with
    the machine known healthy, forget the asset's baseline with
    ``gearwatch relearn ASSET --state PATH`` and start the server.
    """

    def __init__(self, path: object, problems: Sequence[ParameterMismatch]) -> None:
        self.problems = tuple(problems)
        assets = sorted({p.asset for p in self.problems})
        lines = "; ".join(str(p) for p in self.problems)
        remedy = " and ".join(f"`gearwatch relearn {a} --state {path}`" for a in assets)
        super().__init__(
            f"{path}: stored baselines were learned with other detector parameters than "
            f"configured ({lines}). They are not used and the server does not start: put the "
            f"previous parameters back, or, if the machine is known healthy, {remedy} to "
            "learn anew"
        )

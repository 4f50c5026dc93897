"""A learned baseline as a file: learn on one recording, monitor others, commission an asset.

A *baseline* is a pipeline's learned state taken out of its asset: what
``gearwatch replay --baseline-out`` writes, ``--baseline`` reads back instead
of learning, and the server's ``Admin.ImportBaseline`` puts under an asset.
It lives here, not in ``offline/``, because the server must read it; writing
the file (atomically) is `gearwatch.offline.baseline_file`'s job.

The format is the state file's record (`gearwatch.server.state.AssetState`,
with the fingerprint of every detector's plugin, resolved parameters,
threshold policy and learning length) wrapped in a small header, as one JSON
document, ASCII, one top-level key a line so ``head`` shows what it is::

    {
     "format": "gearwatch-baseline",
     "version": 1,
     "created": "2025-03-01T09:12:44Z",
     "gearwatch_version": "0.1.0",
     "learned_on": [{"file":"day01.npy","revolutions":300}],
     "state": {"version":2,"asset":"replay","learn_revolutions":50,...},
     "sha256": "<64 hex digits>"
    }

*Checksum.* ``sha256`` is the digest of the file's exact bytes up to and
including ``"sha256": "``, and the file ends right after the digest (a quote,
a newline, ``}``, a newline): any changed, added or removed byte (a flipped
bit, an edit, a file cut short) is refused whole, before a value of it is
used. Numbers are written as Python's JSON does (``NaN`` allowed, as in the
state file) and read back exactly.

*What a baseline holds.* Only finished baselines: `capture_baseline` refuses
while a detector, or the missed-pulse check, is still learning, naming them.
No latest results (C_dd, S_d of the last revolution): the monitored asset
starts its own.

*What it fits* (`restore_baseline`, checked in full before anything changes):

* the revolution length, where the target knows one;
* every detector of the target pipeline must be in the baseline, with the
  same fingerprint: a detector learned under another plugin, parameter,
  threshold policy or learning length is refused naming the keys with their
  baseline and configured values. A detector the baseline lacks is refused
  too, rather than left learning beside monitoring ones (a pipeline half
  learnt on the monitored machine is what a baseline is meant to avoid):
  learn a baseline with it, or leave it out of the pipeline;
* a detector in the baseline that the pipeline does not run is ignored and
  reported (`Restored.ignored`);
* the missed-pulse check: a pipeline that runs it needs the baseline's
  template (else it would learn one on the monitored machine);
* another plugin version with the same parameters is kept and reported
  (`Restored.notes`), as the state file does; the detector's own
  ``restore_state`` refuses a state format it cannot read.

The sensor-fault thresholds are not part of a baseline's identity, as they
are not of the state file's.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from importlib import metadata
from typing import Any

from gearwatch.plugins.detector import Phase
from gearwatch.plugins.registry import Registration
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.state import (
    AssetState,
    StateRecordError,
    canonical_json,
    capture,
    identify_pipeline,
    mismatches,
)

__all__ = [
    "BASELINE_FORMAT",
    "BASELINE_VERSION",
    "Baseline",
    "BaselineError",
    "LearnedOn",
    "Restored",
    "capture_baseline",
    "decode_baseline",
    "encode_baseline",
    "restore_baseline",
]

BASELINE_FORMAT = "gearwatch-baseline"
"""The ``format`` value: tells a baseline from any other JSON file."""

BASELINE_VERSION = 1
"""Version of the baseline layout this code writes and reads."""

_KEYS = ("format", "version", "created", "gearwatch_version", "learned_on", "state")
_CHECKSUM_KEY = b'"sha256": "'
_TAIL = re.compile(rb'"sha256": "([0-9a-f]{64})"\n}\n\Z')


class BaselineError(ValueError):
    """A baseline cannot be written, read or applied; the message names the file and the reason."""


@dataclass(frozen=True)
class LearnedOn:
    """A recording the baseline's state has seen, and how many of its revolutions."""

    file: str
    revolutions: int


@dataclass(frozen=True)
class Baseline:
    """A pipeline's finished baselines, with where and when they were learned.

    ``state`` is an `AssetState` whose slots all monitor and carry no latest
    results; its ``asset`` is the asset it was learned as (``replay`` for an
    offline replay), its ``revolutions`` the revolutions it has seen.
    """

    state: AssetState
    learned_on: tuple[LearnedOn, ...] = ()
    created: str = ""
    """UTC time of writing, ISO 8601 (``2025-03-01T09:12:44Z``)."""
    gearwatch_version: str | None = None

    @property
    def detectors(self) -> tuple[str, ...]:
        """The detectors it holds a baseline for, in its pipeline's order."""
        return tuple(s.name for s in self.state.slots)

    @property
    def samples_per_rev(self) -> int:
        """The revolution length it was learned on."""
        assert self.state.samples_per_rev is not None  # checked when made or read
        return self.state.samples_per_rev

    def describe(self) -> str:
        """One line for logs and messages: detectors, revolutions, files, version, time."""
        files = ", ".join(f"{o.file} ({o.revolutions})" for o in self.learned_on) or "no file"
        return (
            f"detectors {', '.join(self.detectors)}; {self.state.revolutions} revolutions of "
            f"{self.samples_per_rev} samples from {files}; gearwatch "
            f"{self.gearwatch_version or 'unknown'}, {self.created}"
        )


@dataclass(frozen=True)
class Restored:
    """What `restore_baseline` did."""

    detectors: tuple[str, ...]
    """The pipeline's detectors, all given the baseline's state, in pipeline order."""
    ignored: tuple[str, ...] = ()
    """Detectors of the baseline the pipeline does not run."""
    notes: tuple[str, ...] = ()
    """Differences that were kept (another plugin version, same parameters)."""


# -- capture ---------------------------------------------------------------------------


def _gearwatch_version() -> str | None:
    try:
        return metadata.version("gearwatch")
    except metadata.PackageNotFoundError:
        return None


def _still_learning(pipeline: AssetPipeline) -> list[str]:
    """The parts of ``pipeline`` that have not finished learning, as readable items."""
    items = []
    for slot in pipeline.slots:
        if slot.detector.phase is Phase.MONITORING:
            continue
        failed = f", it failed: {slot.last_error}" if slot.last_error else ""
        items.append(
            f"detector {slot.name!r} ({slot.learned} of {slot.learn_revolutions} "
            f"revolutions{failed})"
        )
    pulse = None if pipeline.faults is None else pipeline.faults.pulse
    if pulse is not None and pulse.learning:
        items.append("the missed-pulse check")
    return items


def capture_baseline(
    pipeline: AssetPipeline,
    registrations: Sequence[Registration],
    *,
    samples_per_rev: int,
    learned_on: Sequence[LearnedOn] = (),
    created: datetime | None = None,
) -> Baseline:
    """The baseline of ``pipeline`` as it is now.

    Parameters
    ----------
    pipeline : AssetPipeline
        Every detector must have finished learning.
    registrations : sequence of Registration
        The plugin host's, for the detectors' identities.
    samples_per_rev : int
        The revolution length the pipeline was fed.
    learned_on : sequence of LearnedOn
        The recordings it has seen.
    created : datetime or None
        Time of writing (default now).

    Raises
    ------
    BaselineError
        While a detector or the missed-pulse check is still learning, naming them.
    """
    learning = _still_learning(pipeline)
    if learning:
        raise BaselineError(
            f"still learning: {'; '.join(learning)}. A baseline holds finished baselines "
            "only: give more healthy revolutions, or a shorter learning period"
        )
    if samples_per_rev < 1:
        raise BaselineError(f"samples_per_rev must be positive, got {samples_per_rev}")
    identities = identify_pipeline(pipeline, registrations)
    state = capture(
        pipeline, identities, latest={}, samples_per_rev=samples_per_rev, last_timestamp=None
    )
    when = (created or datetime.now(UTC)).astimezone(UTC).replace(microsecond=0)
    return Baseline(
        state=state,
        learned_on=tuple(learned_on),
        created=when.isoformat().replace("+00:00", "Z"),
        gearwatch_version=_gearwatch_version(),
    )


# -- the file's bytes --------------------------------------------------------------------


def _value_text(value: Any) -> str:
    """Compact JSON of one top-level value (``NaN`` kept, as the state file does)."""
    return json.dumps(value, separators=(",", ":"), allow_nan=True)


def encode_baseline(baseline: Baseline) -> bytes:
    """The file's bytes: the header and state, one key a line, then the sha256 of all before it."""
    values = {
        "format": BASELINE_FORMAT,
        "version": BASELINE_VERSION,
        "created": baseline.created,
        "gearwatch_version": baseline.gearwatch_version,
        "learned_on": [{"file": o.file, "revolutions": o.revolutions} for o in baseline.learned_on],
        "state": baseline.state.to_plain(),
    }
    try:
        lines = [f" {json.dumps(key)}: {_value_text(values[key])},\n" for key in _KEYS]
    except (TypeError, ValueError) as exc:
        raise BaselineError(f"the state is not JSON-serialisable: {exc}") from exc
    head = ("{\n" + "".join(lines)).encode("ascii") + b" " + _CHECKSUM_KEY
    return head + hashlib.sha256(head).hexdigest().encode("ascii") + b'"\n}\n'


def _verified(data: bytes, where: str) -> Any:
    """The parsed document once its checksum holds; `BaselineError` naming what is wrong."""
    match = _TAIL.search(data)
    if match is None:
        if BASELINE_FORMAT.encode() in data[:200]:
            raise BaselineError(
                f"{where}: damaged or cut short: it does not end with its sha256 checksum; "
                "nothing was read from it"
            )
        raise BaselineError(
            f"{where}: not a gearwatch baseline (no {BASELINE_FORMAT!r} header and sha256 "
            "checksum; baselines are written by gearwatch replay --baseline-out)"
        )
    if hashlib.sha256(data[: match.start(1)]).hexdigest() != match.group(1).decode():
        raise BaselineError(
            f"{where}: fails its sha256 checksum: damaged, or changed after it was written; "
            "nothing was read from it (write it again with gearwatch replay --baseline-out)"
        )
    try:
        return json.loads(data.decode("ascii"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise BaselineError(f"{where}: not valid JSON: {exc}") from None


def _header(document: Any, where: str) -> Mapping[str, Any]:
    """The document's top level, checked for keys, format and version."""
    if not isinstance(document, dict):
        raise BaselineError(f"{where}: expected a JSON object at the top level")
    if document.get("format") != BASELINE_FORMAT:
        raise BaselineError(f"{where}: format {document.get('format')!r}, not {BASELINE_FORMAT!r}")
    version = document.get("version")
    if isinstance(version, int) and not isinstance(version, bool) and version > BASELINE_VERSION:
        raise BaselineError(
            f"{where}: baseline version {version}, written by a newer gearwatch (this one "
            f"reads version {BASELINE_VERSION}): upgrade gearwatch"
        )
    if version != BASELINE_VERSION:
        raise BaselineError(
            f"{where}: baseline version {version!r}, this gearwatch reads {BASELINE_VERSION}"
        )
    expected = {*_KEYS, "sha256"}
    if set(document) != expected:
        missing, unknown = sorted(expected - set(document)), sorted(set(document) - expected)
        raise BaselineError(f"{where}: missing keys {missing}, unknown keys {unknown}")
    return document


def _learned_on(value: Any, where: str) -> tuple[LearnedOn, ...]:
    if not isinstance(value, list):
        raise BaselineError(f"{where}: learned_on: expected a list")
    out = []
    for i, item in enumerate(value):
        if (
            not isinstance(item, dict)
            or set(item) != {"file", "revolutions"}
            or not isinstance(item["file"], str)
            or isinstance(item["revolutions"], bool)
            or not isinstance(item["revolutions"], int)
            or item["revolutions"] < 0
        ):
            raise BaselineError(
                f"{where}: learned_on[{i}]: expected {{file: text, revolutions: integer ≥ 0}}"
            )
        out.append(LearnedOn(item["file"], item["revolutions"]))
    return tuple(out)


def _text(value: Any, where: str, key: str, *, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value:
        raise BaselineError(f"{where}: {key}: expected a non-empty string, got {value!r}")
    return value


def _state(value: Any, where: str) -> AssetState:
    """The baseline's state record, every slot monitoring, with a revolution length."""
    asset = value.get("asset") if isinstance(value, dict) else None
    try:
        state = AssetState.from_plain(asset if isinstance(asset, str) else "?", value)
    except StateRecordError as exc:
        raise BaselineError(f"{where}: state: {exc}") from None
    if not state.slots:
        raise BaselineError(f"{where}: state: holds no detector")
    learning = [s.name for s in state.slots if s.phase is not Phase.MONITORING]
    if learning:
        raise BaselineError(f"{where}: state: detectors still learning: {learning}")
    if any(s.latest is not None for s in state.slots):
        raise BaselineError(f"{where}: state: a baseline carries no latest results")
    if state.samples_per_rev is None:
        raise BaselineError(f"{where}: state: samples_per_rev is missing")
    return state


def decode_baseline(data: bytes, where: str) -> Baseline:
    """Read a baseline file's bytes; ``where`` (the file, say) begins every error message.

    Raises
    ------
    BaselineError
        If the checksum fails, or the document is not a valid baseline of this version.
    """
    document = _header(_verified(data, where), where)
    created = _text(document["created"], where, "created")
    assert created is not None
    try:
        datetime.fromisoformat(created)
    except ValueError:
        raise BaselineError(f"{where}: created: not an ISO 8601 time: {created!r}") from None
    return Baseline(
        state=_state(document["state"], where),
        learned_on=_learned_on(document["learned_on"], where),
        created=created,
        gearwatch_version=_text(
            document["gearwatch_version"], where, "gearwatch_version", optional=True
        ),
    )


# -- into a pipeline ---------------------------------------------------------------------


def _change(key: str, old: Any, new: Any) -> str:
    return f"{key} {canonical_json(old)} → {canonical_json(new)}"


def _misfits(
    baseline: Baseline,
    pipeline: AssetPipeline,
    registrations: Sequence[Registration],
    samples_per_rev: int | None,
) -> tuple[list[str], list[str]]:
    """(problems that refuse the baseline, differences that are kept), as readable items."""
    problems: list[str] = []
    if samples_per_rev is not None and samples_per_rev != baseline.samples_per_rev:
        problems.append(
            f"revolutions of {samples_per_rev} samples here, the baseline was learned on "
            f"{baseline.samples_per_rev}"
        )
    identities = identify_pipeline(pipeline, registrations)
    absent = [i.name for i in identities if baseline.state.slot(i.name) is None]
    for name in absent:
        problems.append(
            f"detector {name!r} is not in the baseline (it holds {', '.join(baseline.detectors)})"
        )
    for problem in mismatches(baseline.state, identities):
        changes = ", ".join(_change(*d) for d in problem.differences)
        problems.append(
            f"detector {problem.detector!r}: {changes or 'the parameter fingerprint differs'}"
        )
    notes = []
    for identity in identities:
        stored = baseline.state.slot(identity.name)
        if stored is not None and stored.plugin_version != identity.plugin_version:
            notes.append(
                f"detector {identity.name!r} was learned with {identity.plugin} "
                f"{stored.plugin_version}, runs {identity.plugin_version} (same parameters: kept)"
            )
    return problems, notes


def _pulse_learning(pipeline: AssetPipeline) -> bool:
    pulse = None if pipeline.faults is None else pipeline.faults.pulse
    return pulse is not None and pulse.learning


def restore_baseline(
    baseline: Baseline,
    pipeline: AssetPipeline,
    registrations: Sequence[Registration],
    *,
    where: str,
    samples_per_rev: int | None = None,
) -> Restored:
    """Give ``pipeline``, a new one, the baseline's state: it monitors from its next revolution.

    Everything is checked first (module docstring); on `BaselineError` the
    pipeline may be half restored and must be dropped, which is why it must
    be a new one, never an asset's live pipeline. The pipeline's revolution
    count becomes the baseline's (an offline replay continues its numbering;
    the server puts the asset's own life count back).

    Parameters
    ----------
    baseline : Baseline
        As `decode_baseline` returned it.
    pipeline : AssetPipeline
        A pipeline that has processed nothing.
    registrations : sequence of Registration
        The plugin host's, for the detectors' identities.
    where : str
        Names the baseline (a file) in error messages.
    samples_per_rev : int or None
        The revolution length the pipeline will be fed, if known.

    Raises
    ------
    BaselineError
        Naming every way the baseline does not fit.
    """
    if pipeline.revolutions or any(s.learned for s in pipeline.slots):
        raise ValueError("restore_baseline needs a new pipeline, not one that has processed data")
    problems, notes = _misfits(baseline, pipeline, registrations, samples_per_rev)
    if problems:
        raise BaselineError(f"{where} does not fit (baseline → configured): {'; '.join(problems)}")
    running = {s.name for s in pipeline.slots}
    slots = tuple(s for s in baseline.state.slots if s.name in running)
    state = replace(baseline.state, asset=pipeline.asset, slots=slots)
    try:
        pipeline.restore_state(state.pipeline_state())
    except Exception as exc:  # a plugin's restore_state refusing the data it was given
        raise BaselineError(
            f"{where}: a detector's state does not restore: {type(exc).__name__}: {exc}"
        ) from exc
    learning = [s.name for s in pipeline.slots if s.detector.phase is not Phase.MONITORING]
    if learning:
        raise BaselineError(f"{where}: detectors still learning once restored: {learning}")
    if _pulse_learning(pipeline):
        raise BaselineError(
            f"{where}: the pipeline checks for missed encoder pulses but the baseline holds no "
            "learned template for it (learned with sensor_faults off, or missed_pulse: false)"
        )
    ignored = tuple(name for name in baseline.detectors if name not in running)
    return Restored(tuple(s.name for s in pipeline.slots), ignored, tuple(notes))

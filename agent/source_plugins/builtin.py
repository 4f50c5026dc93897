"""Registers the built-in sources, through the same hook a third-party plugin uses.

``simulator``
    `gearwatch.agent.simulator.GearboxSimulator`, in real or accelerated time:
    ``revolutions_per_day`` sets how fast simulated days pass, ``rate`` how
    many revolutions per second are produced (``max``: as fast as the server
    acknowledges); every `~gearwatch.agent.simulator.GearboxModel` field but
    ``samples_per_rev`` and ``rpm`` (those come from ``framing``) is a key.
``file``
    Recordings replayed with the same loader and framing as ``gearwatch
    replay``; ``rate: realtime`` paces at the recording's own speed.
``tacho``
    A ``file`` source whose ``tacho_channel`` holds a once-per-revolution
    pulse, for time-sampled signals (angular resampling between pulses).
``stdin``, ``pipe``
    Interleaved little-endian float32 from standard input, or from a named
    pipe or UNIX socket (`gearwatch.agent.streams`).
"""

from __future__ import annotations

import dataclasses
import logging
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from gearwatch.agent.config import ConfigError
from gearwatch.agent.source_plugins.hookspec import SourceContext, SourceRegistry, hookimpl
from gearwatch.agent.source_plugins.schema import OptionError, bounds
from gearwatch.agent.sources import FileSource, FramedFile, Pacer, SimulatorSource, Source

__all__ = ["FileOptions", "SimulatorOptions", "TachoOptions", "gearwatch_register_sources"]

log = logging.getLogger(__name__)

Rate = Literal["max", "realtime"] | float
"""``max`` (as fast as acknowledged), ``realtime`` (the machine's own pace) or revolutions/s."""

_RATE_HELP = "revolutions per second: max, realtime, or a number > 0"


def _rate(rate: Rate, realtime: float | None) -> float | None:
    """Revolutions per second for a `Pacer` (``None``: unpaced)."""
    if rate == "max":
        return None
    if rate == "realtime":
        return realtime
    return float(rate)


@dataclass(frozen=True, kw_only=True)
class _SimulatorKeys:
    """The simulator source's own keys (the model's follow, see `SimulatorOptions`)."""

    rate: Rate = field(
        default="max", metadata=bounds(above=0, help=_RATE_HELP + " (realtime: framing.rpm / 60)")
    )
    revolutions_per_day: float | None = field(
        default=None,
        metadata=bounds(above=0, help="simulated days pass with revolutions (default: real days)"),
    )
    start_day: float = field(
        default=0.0, metadata=bounds(minimum=0, help="simulated day of the first revolution")
    )
    seed: int = field(
        default=0, metadata=bounds(minimum=0, help="random seed of the noise and jitter")
    )
    max_revolutions: int | None = field(
        default=None, metadata=bounds(minimum=1, help="stop after this many")
    )


def _simulator_schema() -> type[Any]:
    """`_SimulatorKeys` plus every tunable `GearboxModel` field, with the model's defaults."""
    from gearwatch.agent.simulator import GearboxModel

    hints = typing.get_type_hints(GearboxModel)
    model_keys = [
        (f.name, hints[f.name], dataclasses.field(default=f.default))
        for f in dataclasses.fields(GearboxModel)
        if f.name not in ("samples_per_rev", "rpm")
    ]
    schema: type[Any] = dataclasses.make_dataclass(
        "SimulatorOptions", model_keys, bases=(_SimulatorKeys,), frozen=True, kw_only=True
    )
    schema.__module__ = __name__
    schema.__doc__ = "The ``simulator`` source's keys: its own, then the gearbox model's."
    return schema


SimulatorOptions = _simulator_schema()


def simulator_source(options: Any, context: SourceContext) -> Source:
    """The ``simulator`` source: a `GearboxSimulator` at ``framing.rpm`` (1000 if not given)."""
    from gearwatch.agent.simulator import GearboxModel, GearboxSimulator

    framing = context.framing
    rpm = framing.rpm if framing.rpm is not None else 1000.0
    model_keys = {f.name for f in dataclasses.fields(GearboxModel)} - {"samples_per_rev", "rpm"}
    try:
        model = GearboxModel(
            samples_per_rev=framing.samples_per_rev,
            rpm=rpm,
            **{key: getattr(options, key) for key in model_keys},
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{context.origin}: source: simulator model: {exc}") from None
    per_day = options.revolutions_per_day
    return SimulatorSource(
        GearboxSimulator(model, seed=options.seed),
        samples_per_rev=framing.samples_per_rev,
        speed_rpm=rpm,
        revolutions_per_day=per_day if per_day is not None else rpm * 60.0 * 24.0,
        pacer=Pacer(_rate(options.rate, rpm / 60.0)),
        start_day=options.start_day,
        max_revolutions=options.max_revolutions,
    )


@dataclass(frozen=True, kw_only=True)
class FileOptions:
    """The ``file`` source's keys."""

    paths: tuple[Path, ...] | Path = field(
        metadata=bounds(help="a recording, or a list of them, in order")
    )
    channel: int | None = field(
        default=None, metadata=bounds(minimum=0, help="0-based vibration column or channel")
    )
    variable: str | None = field(default=None, metadata=bounds(help="the array in a .mat file"))
    tacho_channel: int | None = field(
        default=None, metadata=bounds(minimum=0, help="0-based once-per-revolution pulse column")
    )
    rate: Rate = field(
        default="max",
        metadata=bounds(above=0, help=_RATE_HELP + " (realtime: the recording's pace)"),
    )

    def __post_init__(self) -> None:
        if not isinstance(self.paths, Path) and not self.paths:
            raise OptionError("paths", "a file name or a non-empty list of them")

    def files(self) -> list[Path]:
        """The recordings, as a list."""
        return [self.paths] if isinstance(self.paths, Path) else list(self.paths)


@dataclass(frozen=True, kw_only=True)
class TachoOptions(FileOptions):
    """The ``tacho`` source's keys: those of ``file``, with ``tacho_channel`` required."""

    tacho_channel: int = field(
        metadata=bounds(minimum=0, help="0-based once-per-revolution pulse column")
    )


def file_source(options: FileOptions, context: SourceContext) -> Source:
    """The ``file`` and ``tacho`` sources: recordings framed as ``gearwatch replay`` does."""
    from gearwatch.agent.framing import Framing, frame_recording
    from gearwatch.agent.recordings import load_recording

    framing = context.framing
    try:
        cut = Framing(framing.samples_per_rev, fs=framing.fs, rpm=framing.rpm)
    except ValueError as exc:
        raise ConfigError(f"{context.origin}: framing: {exc}") from None

    def frame(path: Path) -> FramedFile:
        recording = load_recording(
            path,
            channel=options.channel,
            variable=options.variable,
            tacho_channel=options.tacho_channel,
        )
        revolutions = frame_recording(recording, cut)
        if revolutions.dropped_samples:
            log.info("%s: %d samples outside whole revolutions", path, revolutions.dropped_samples)
        per_second: float | None = None
        fs = framing.fs if framing.fs is not None else recording.fs
        if framing.rpm is not None and recording.tacho is None:
            per_second = framing.rpm / 60.0
        elif fs is not None and len(revolutions):
            used = recording.samples.shape[0] - revolutions.dropped_samples
            per_second = len(revolutions) * fs / max(used, 1)
        speed = framing.rpm if recording.tacho is None else None
        return FramedFile(revolutions.block, per_second, speed)

    rate = options.rate
    return FileSource(
        options.files(),
        samples_per_rev=framing.samples_per_rev,
        frame=frame,
        rate="realtime" if rate == "realtime" else _rate(rate, None),
    )


@hookimpl
def gearwatch_register_sources(register: SourceRegistry) -> None:
    """Register ``simulator``, ``file``, ``tacho``, ``stdin`` and ``pipe``."""
    # Imported here: the stream module builds on this package's hookspec and schema.
    from gearwatch.agent.streams import PipeOptions, StdinOptions, pipe_source, stdin_source

    register(
        "simulator",
        simulator_source,
        options=SimulatorOptions,
        description="a simulated 20/21-tooth gearbox, in accelerated time",
    )
    register(
        "file",
        file_source,
        options=FileOptions,
        description="recordings (.npy .csv .wav .mat), as gearwatch replay reads them",
    )
    register(
        "tacho",
        file_source,
        options=TachoOptions,
        description="recordings with a once-per-revolution pulse channel",
    )
    register(
        "stdin",
        stdin_source,
        options=StdinOptions,
        description="interleaved little-endian float32 on standard input",
    )
    register(
        "pipe",
        pipe_source,
        options=PipeOptions,
        description="interleaved little-endian float32 from a named pipe or UNIX socket",
    )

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
``soundcard``
    A PortAudio input (USB IEPE interface, audio interface), with a tacho
    channel or at the nominal speed (`gearwatch.agent.soundcard`); needs the
    ``sounddevice`` extra.
``nidaqmx``
    An NI-DAQmx analog input task, clocked by the encoder or with a counter
    tacho (`gearwatch.agent.daqmx`); needs the ``nidaqmx`` extra and NI's driver.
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
    channels: tuple[Any, ...] | None = field(
        default=None,
        metadata=bounds(
            help="several accelerometers: a list of {name: ID, gain: G, spall_gain: S, "
            "noise: N} (the transfer path of each; default: one sensor, the default channel)"
        ),
    )


def _sensor_paths(items: tuple[Any, ...], context: SourceContext) -> tuple[Any, ...]:
    """The simulator's `~gearwatch.agent.simulator.SensorPath` of each ``channels`` item."""
    from gearwatch.agent.channels import CHANNEL_ID_RULE, MAX_CHANNELS, is_channel_id
    from gearwatch.agent.simulator import SensorPath

    keys = {"name", "gain", "spall_gain", "noise"}
    if not items or len(items) > MAX_CHANNELS:
        raise context.error("channels", f"1 to {MAX_CHANNELS} sensors")
    paths = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "name" not in item or not set(item) <= keys:
            raise context.error("channels", f"item {i}: a mapping of name and {sorted(keys)}")
        if not is_channel_id(item["name"]):
            raise context.error("channels", f"item {i}: a name of {CHANNEL_ID_RULE}")
        try:
            paths.append(SensorPath(**item))
        except (TypeError, ValueError) as exc:
            raise context.error("channels", f"item {i}: {exc}") from None
    if len({p.name for p in paths}) != len(paths):
        raise context.error("channels", "sensors of different names")
    return tuple(paths)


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
    sensors = None if options.channels is None else _sensor_paths(options.channels, context)
    return SimulatorSource(
        GearboxSimulator(model, seed=options.seed),
        sensors=sensors,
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
    period: Literal["estimate"] | float | None = field(
        default=None,
        metadata=bounds(
            above=1,
            help="samples per revolution of a recording of unknown rate, or estimate (no fs, rpm)",
        ),
    )
    period_range: tuple[float, ...] | None = field(
        default=None, metadata=bounds(help="[min, max] samples per revolution, for estimate")
    )
    period_teeth: int | None = field(
        default=None,
        metadata=bounds(minimum=1, help="estimate from the mesh line of this many teeth"),
    )

    def __post_init__(self) -> None:
        if not isinstance(self.paths, Path) and not self.paths:
            raise OptionError("paths", "a file name or a non-empty list of them")
        if self.period == "estimate":
            low_high = self.period_range
            if low_high is None or len(low_high) != 2 or not 2 <= low_high[0] < low_high[1]:
                raise OptionError("period_range", "[min, max] samples, 2 <= min < max")
        elif self.period_range is not None or self.period_teeth is not None:
            raise OptionError("period", "estimate, with period_range or period_teeth given")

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
    if options.period is not None and (framing.fs is not None or framing.rpm is not None):
        raise context.error("period", "no period with framing.fs or framing.rpm (they set it)")
    if options.period is not None and options.tacho_channel is not None:
        raise context.error("period", "no period with a tacho_channel (the pulses set it)")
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
        period = _period(path, recording.samples, options)
        each = cut if period is None else Framing(framing.samples_per_rev, fs=period, rpm=60.0)
        revolutions = frame_recording(recording, each)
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


def _period(path: Path, samples: Any, options: FileOptions) -> float | None:
    """The recording's samples per revolution: given, estimated (logged), or None (framing's)."""
    if options.period is None or options.period != "estimate":
        return None if options.period is None else float(options.period)
    from gearwatch.agent.speed import revolution_period

    assert options.period_range is not None
    low, high = options.period_range
    period = revolution_period(
        samples, min_samples=low, max_samples=high, teeth=options.period_teeth
    )
    if period is None:
        raise ConfigError(
            f"{path}: no clear mesh line of {options.period_teeth} teeth between "
            f"{low:g} and {high:g} samples a revolution: give period as a number"
        )
    log.warning("%s: revolution period estimated at %.3f samples", path, period)
    return period


@hookimpl
def gearwatch_register_sources(register: SourceRegistry) -> None:
    """Register the built-in sources (the device ones import their driver only when built)."""
    # Imported here: these modules build on this package's hookspec and schema.
    from gearwatch.agent.daqmx import DaqmxOptions, daqmx_source
    from gearwatch.agent.soundcard import SoundcardOptions, soundcard_source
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
    register(
        "soundcard",
        soundcard_source,
        options=SoundcardOptions,
        description="a sound-card class input through PortAudio (gearwatch[sounddevice])",
    )
    register(
        "nidaqmx",
        daqmx_source,
        options=DaqmxOptions,
        description="an NI-DAQmx analog input task, encoder-clocked or with a counter tacho",
    )

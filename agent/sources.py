"""Where an agent's revolutions come from: the `Source` contract, the built-ins, the registry.

A source yields `RevolutionBlock` objects: a 2-D array (one row per revolution) and
the time each revolution ended. Blocks rather than single revolutions, because
every step after the source (encoding, batching, the detectors) is vectorised.
Built in:

``simulator``
    `gearwatch.agent.simulator.GearboxSimulator`, in real or accelerated time:
    ``revolutions_per_day`` sets how fast simulated days pass (days advance
    with the revolutions produced), ``rate`` how many revolutions per second
    are produced (``max`` for as fast as the server acknowledges).
``file``
    Recordings replayed with the same loader and framing as ``gearwatch
    replay``; ``rate: realtime`` paces at the recording's own speed.
``tacho``
    A ``file`` source whose ``tacho_channel`` holds a once-per-revolution
    pulse, for time-sampled signals (angular resampling between pulses).

Other packages add sources through the ``gearwatch.sources`` entry-point
group: the entry point's name is the ``source.type`` and it loads a
`SourceFactory`. ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD=1`` keeps to the built-ins.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.config import ConfigError, FramingConfig, Options, SourceConfig

__all__ = [
    "AUTOLOAD_ENV",
    "ENTRY_POINT_GROUP",
    "SOURCES",
    "FileSource",
    "FramedFile",
    "Pacer",
    "RevolutionBlock",
    "RevolutionGenerator",
    "SimulatorSource",
    "Source",
    "SourceError",
    "SourceFactory",
    "available_sources",
    "build_source",
]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "gearwatch.sources"
AUTOLOAD_ENV = "GEARWATCH_DISABLE_PLUGIN_AUTOLOAD"
MAX_BLOCK = 64
"""Revolutions per block at most, so backpressure reaches the source in small steps."""


class SourceError(RuntimeError):
    """A source cannot produce revolutions (a plugin fails to load, a file cannot be paced)."""


@dataclass(frozen=True)
class RevolutionBlock:
    """Consecutive revolutions of one asset.

    Attributes
    ----------
    samples : ndarray of float64, shape (n, samples_per_rev)
        One row per revolution, in the sensor's unit.
    timestamps : ndarray of float64, shape (n,)
        When each revolution ended, in Unix seconds.
    speed_rpm : float or None
        Shaft speed over the block, if known.
    """

    samples: NDArray[np.float64]
    timestamps: NDArray[np.float64]
    speed_rpm: float | None = None

    def __post_init__(self) -> None:
        if self.samples.ndim != 2 or self.timestamps.shape != (self.samples.shape[0],):
            raise ValueError(
                f"a block needs samples of shape (n, samples_per_rev) and n timestamps, got "
                f"{self.samples.shape} and {self.timestamps.shape}"
            )

    def __len__(self) -> int:
        return int(self.samples.shape[0])


class Source(Protocol):
    """What the transport reads revolutions from."""

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        ...

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Yield blocks until the source is exhausted (a live source never is)."""
        ...


SourceFactory = Callable[[SourceConfig, FramingConfig], Source]
"""Builds a source from its ``source:`` section and the framing; raises `ConfigError`."""


class Pacer:
    """Holds revolutions back to ``rate`` per second and stamps when each one ended.

    Parameters
    ----------
    rate : float or None
        Revolutions per second; ``None`` runs as fast as the consumer takes them.
    clock, sleep : callable
        Wall clock (Unix seconds) and sleep, injectable for tests.

    Notes
    -----
    A paced source that falls more than a second behind (the transport held it
    back: backpressure) restarts its schedule instead of bursting to catch up.
    """

    def __init__(
        self,
        rate: float | None,
        *,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if rate is not None and not rate > 0:
            raise ValueError(f"rate must be positive revolutions per second, got {rate}")
        self.rate = rate
        self._clock = clock
        self._sleep = sleep
        self._start: float | None = None
        self._emitted = 0
        self._last = 0.0

    @property
    def block_size(self) -> int:
        """Revolutions per block: about a tenth of a second's worth, 1 to `MAX_BLOCK`."""
        if self.rate is None:
            return MAX_BLOCK
        return max(1, min(MAX_BLOCK, int(self.rate / 10)))

    def stamp(self, count: int) -> NDArray[np.float64]:
        """Wait until ``count`` more revolutions are due; return their end times."""
        now = self._clock()
        if self._start is None:
            self._start, self._last = now, now
        if self.rate is None:
            stamps = self._last + (now - self._last) * np.arange(1, count + 1) / count
            self._last = now
            return stamps
        due = self._start + (self._emitted + count) / self.rate
        if now - due > 1.0:
            self._start, self._emitted = now - count / self.rate, 0
            due = now
        if due > now:
            self._sleep(due - now)
        stamps = self._start + (self._emitted + np.arange(1, count + 1)) / self.rate
        self._emitted += count
        return stamps


def _rate(opts: Options, realtime: float | None, what: str) -> float | None:
    """``source.rate``: ``max`` (None), ``realtime`` (the given rate), or revolutions per second."""
    value = opts.raw("rate", "max")
    if value == "max":
        return None
    if value == "realtime":
        if realtime is None:
            raise opts.error("rate", f"'max' or a number: realtime needs {what}", value)
        return realtime
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise opts.error("rate", "'realtime', 'max' or revolutions per second > 0", value)
    return float(value)


class RevolutionGenerator(Protocol):
    """What `SimulatorSource` drives (`gearwatch.agent.simulator.GearboxSimulator`)."""

    def revolutions(self, count: int, day: float) -> NDArray[np.float64]:
        """The next ``count`` revolutions, as the machine runs on ``day`` of its life."""
        ...


class SimulatorSource:
    """Revolutions from a simulator, in accelerated time.

    Parameters
    ----------
    simulator : RevolutionGenerator
        Continues its angle between calls.
    samples_per_rev : int
        Columns the simulator produces.
    speed_rpm : float
        Shaft speed stamped on every block.
    revolutions_per_day : float
        Revolutions per simulated day: the day passed to the simulator is
        ``start_day + produced / revolutions_per_day``.
    pacer : Pacer
        Revolutions per second, and the time stamps.
    start_day : float
        Simulated day of the first revolution.
    max_revolutions : int or None
        Stop after this many (``None``: run until stopped).
    """

    def __init__(
        self,
        simulator: RevolutionGenerator,
        *,
        samples_per_rev: int,
        speed_rpm: float,
        revolutions_per_day: float,
        pacer: Pacer,
        start_day: float = 0.0,
        max_revolutions: int | None = None,
    ) -> None:
        self._simulator = simulator
        self._spr = samples_per_rev
        self._speed = speed_rpm
        self._per_day = revolutions_per_day
        self._pacer = pacer
        self._start_day = start_day
        self._max = max_revolutions

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        return self._spr

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Yield simulated blocks, the day advancing with every revolution."""
        produced = 0
        while self._max is None or produced < self._max:
            count = self._pacer.block_size
            if self._max is not None:
                count = min(count, self._max - produced)
            day = self._start_day + produced / self._per_day
            samples = self._simulator.revolutions(count, day)
            yield RevolutionBlock(samples, self._pacer.stamp(count), self._speed)
            produced += count


@dataclass(frozen=True)
class FramedFile:
    """One recording cut into revolutions, with its real-time pace if it can be known."""

    block: NDArray[np.float64]
    revolutions_per_second: float | None
    speed_rpm: float | None


class FileSource:
    """Recordings replayed one after the other, as revolutions.

    Parameters
    ----------
    paths : sequence of Path
        The recordings, in order.
    samples_per_rev : int
        Columns of every block.
    frame : callable
        Loads and frames one recording (the factory binds the loader options
        and the framing).
    rate : float, ``"realtime"`` or None
        Revolutions per second; ``"realtime"`` takes each recording's own pace;
        ``None`` as fast as acknowledged.
    """

    def __init__(
        self,
        paths: Sequence[Path],
        *,
        samples_per_rev: int,
        frame: Callable[[Path], FramedFile],
        rate: float | str | None,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._paths = tuple(paths)
        self._spr = samples_per_rev
        self._frame = frame
        self._rate = rate
        self._clock = clock
        self._sleep = sleep

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        return self._spr

    def _pacer(self, path: Path, framed: FramedFile) -> Pacer:
        if self._rate != "realtime":
            rate = None if self._rate is None else float(self._rate)
        elif framed.revolutions_per_second is None:
            raise SourceError(
                f"{path}: rate realtime needs the shaft speed: give framing.rpm "
                "(or framing.fs, or use a file that states its sampling rate)"
            )
        else:
            rate = framed.revolutions_per_second
        return Pacer(rate, clock=self._clock, sleep=self._sleep)

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Yield each recording's revolutions in blocks of at most `MAX_BLOCK`."""
        for path in self._paths:
            framed = self._frame(path)
            pacer = self._pacer(path, framed)
            total = framed.block.shape[0]
            log.info("%s: %d revolutions", path, total)
            for first in range(0, total, pacer.block_size):
                rows = framed.block[first : first + pacer.block_size]
                yield RevolutionBlock(rows, pacer.stamp(rows.shape[0]), framed.speed_rpm)


def _simulator_source(config: SourceConfig, framing: FramingConfig) -> Source:
    from gearwatch.agent.simulator import GearboxModel, GearboxSimulator

    opts = config.reader()
    rpm = framing.rpm if framing.rpm is not None else 1000.0
    tunable = {f.name for f in dataclasses.fields(GearboxModel)} - {"samples_per_rev", "rpm"}
    model_args: dict[str, Any] = {}
    for key in config.options:
        if key in tunable:
            value = opts.raw(key, None)
            model_args[key] = tuple(value) if isinstance(value, list) else value
    pacer = Pacer(_rate(opts, rpm / 60.0, "framing.rpm"))
    source = SimulatorSource(
        GearboxSimulator(
            _model(opts, GearboxModel, framing.samples_per_rev, rpm, model_args),
            seed=opts.integer("seed", 0),
        ),
        samples_per_rev=framing.samples_per_rev,
        speed_rpm=rpm,
        revolutions_per_day=opts.number("revolutions_per_day", rpm * 60.0 * 24.0),
        pacer=pacer,
        start_day=opts.number("start_day", 0.0, zero=True),
        max_revolutions=opts.optional_integer("max_revolutions", minimum=1),
    )
    opts.done()
    return source


def _model(
    opts: Options, model: Callable[..., Any], spr: int, rpm: float, args: dict[str, Any]
) -> Any:
    try:
        return model(samples_per_rev=spr, rpm=rpm, **args)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{opts.origin}: source: simulator model: {exc}") from None


def _file_source(config: SourceConfig, framing: FramingConfig, *, tacho: bool) -> Source:
    from gearwatch.agent.framing import Framing, frame_recording
    from gearwatch.agent.recordings import load_recording

    opts = config.reader()
    raw_paths = opts.raw("paths")
    if isinstance(raw_paths, str):
        raw_paths = [raw_paths]
    if (
        not isinstance(raw_paths, list)
        or not raw_paths
        or not all(isinstance(p, str) and p for p in raw_paths)
    ):
        raise opts.error("paths", "a file name or a non-empty list of them", raw_paths)
    channel = opts.optional_integer("channel")
    variable = opts.optional_string("variable")
    tacho_channel = (
        opts.integer("tacho_channel") if tacho else opts.optional_integer("tacho_channel")
    )
    rate: float | str | None = "realtime" if opts.raw("rate", "max") == "realtime" else None
    if rate is None:
        rate = _rate(opts, None, "a known speed")
    opts.done()
    try:
        cut = Framing(framing.samples_per_rev, fs=framing.fs, rpm=framing.rpm)
    except ValueError as exc:
        raise ConfigError(f"{opts.origin}: framing: {exc}") from None

    def frame(path: Path) -> FramedFile:
        recording = load_recording(
            path, channel=channel, variable=variable, tacho_channel=tacho_channel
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

    return FileSource(
        [Path(p) for p in raw_paths],
        samples_per_rev=framing.samples_per_rev,
        frame=frame,
        rate=rate,
    )


def _plain_file_source(config: SourceConfig, framing: FramingConfig) -> Source:
    return _file_source(config, framing, tacho=False)


def _tacho_source(config: SourceConfig, framing: FramingConfig) -> Source:
    return _file_source(config, framing, tacho=True)


SOURCES: dict[str, SourceFactory] = {
    "simulator": _simulator_source,
    "file": _plain_file_source,
    "tacho": _tacho_source,
}
"""The built-in sources by ``source.type``; an application may register more here."""


def _entry_point_factory(entry: importlib.metadata.EntryPoint) -> SourceFactory:
    def factory(config: SourceConfig, framing: FramingConfig) -> Source:
        try:
            loaded = entry.load()
        except Exception as exc:
            raise SourceError(f"source plugin {entry.name} ({entry.value}): {exc}") from exc
        if not callable(loaded):
            raise SourceError(f"source plugin {entry.name} ({entry.value}) is not callable")
        source: Source = loaded(config, framing)
        return source

    return factory


def available_sources() -> dict[str, SourceFactory]:
    """The built-in sources and, unless disabled, those of the ``gearwatch.sources`` group.

    A plugin is imported only when its source is built, so a broken plugin
    breaks only the agents that use it. A plugin cannot replace a built-in.
    """
    found = dict(SOURCES)
    if os.environ.get(AUTOLOAD_ENV):
        return found
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if entry.name in found:
            log.warning("source plugin %s (%s) ignored: the name is taken", entry.name, entry.value)
            continue
        found[entry.name] = _entry_point_factory(entry)
    return found


def build_source(config: SourceConfig, framing: FramingConfig) -> Source:
    """Build the configured source; `ConfigError` names the file and key if it cannot be."""
    factories = available_sources()
    factory = factories.get(config.type)
    if factory is None:
        raise ConfigError(
            f"{config.origin}: source.type: expected one of {', '.join(sorted(factories))}, "
            f"got {config.type!r}"
        )
    source = factory(config, framing)
    if source.samples_per_rev != framing.samples_per_rev:
        raise ConfigError(
            f"{config.origin}: source {config.type} gives {source.samples_per_rev} samples per "
            f"revolution, framing.samples_per_rev is {framing.samples_per_rev}"
        )
    return source

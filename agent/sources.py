"""What an agent's revolutions come from: the `Source` contract, and the simulator and file sources.

A source yields `RevolutionBlock` objects: a 2-D array (one row per revolution),
the time each revolution ended, and the operating state when known (shaft
speed, load). Blocks rather than single revolutions, because every step after
the source (encoding, batching, the detectors) is vectorised.

Sources are plugins (`gearwatch.agent.source_plugins`): the built-in
``simulator``, ``file``, ``tacho``, ``stdin`` and ``pipe`` are registered
through the same hook as a third-party package's, and `build_source` builds
whichever the configuration names. This module holds the contract and the
classes behind ``simulator`` and ``file``/``tacho``; the byte-stream sources
are in `gearwatch.agent.streams`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.config import FramingConfig, SourceConfig
from gearwatch.agent.simulator import SensorPath

__all__ = [
    "MAX_BLOCK",
    "FileSource",
    "FramedFile",
    "Pacer",
    "PerRevolution",
    "ReportingSource",
    "RevolutionBlock",
    "RevolutionGenerator",
    "SimulatorSource",
    "Source",
    "SourceError",
    "build_source",
]

log = logging.getLogger(__name__)

MAX_BLOCK = 64
"""Revolutions per block at most, so backpressure reaches the source in small steps."""


class SourceError(RuntimeError):
    """A source cannot produce revolutions (a plugin fails to load, a file cannot be paced)."""


PerRevolution = float | NDArray[np.float64] | None
"""One value for the whole block, one per revolution (shape ``(n,)``), or unknown."""


@dataclass(frozen=True)
class RevolutionBlock:
    """Consecutive revolutions of one asset, with the operating state when it is known.

    Attributes
    ----------
    samples : ndarray of float64, shape (n, samples_per_rev)
        One row per revolution, in the sensor's unit.
    timestamps : ndarray of float64, shape (n,)
        When each revolution ended, in Unix seconds.
    speed_rpm : float, ndarray of shape (n,), or None
        Shaft speed (rpm) over the block or of each revolution (from a tacho),
        ``None`` if unknown. Sent as each frame's ``speed_rpm``.
    load : float, ndarray of shape (n,), or None
        Operating load in the plant's unit, for the block or per revolution;
        sent as each frame's ``load``.
    lost_before : int
        Revolutions lost just before this block (an acquisition overrun,
        `gearwatch.agent.acquisition`); the streaming client gives them
        sequence numbers and reports them to the server as a ``Gap``.
    channel : str
        The vibration channel ``samples`` is of (``Frame.channel``): "" for the
        asset's default one, what a source of one sensor sends.
    more_channels : tuple of (str, ndarray of shape (n, p_k))
        The asset's other vibration channels over the same n revolutions, cut
        at the same boundaries (the same tacho or encoder cut), by channel id.
        The client sends one frame per channel per revolution, the revolution's
        channels in this order (``channel`` first) with consecutive sequence
        numbers; an overrun's ``lost_before`` revolutions are lost on every
        channel.
    """

    samples: NDArray[np.float64]
    timestamps: NDArray[np.float64]
    speed_rpm: PerRevolution = None
    load: PerRevolution = None
    lost_before: int = 0
    channel: str = ""
    more_channels: tuple[tuple[str, NDArray[np.float64]], ...] = ()

    def __post_init__(self) -> None:
        if self.samples.ndim != 2 or self.timestamps.shape != (self.samples.shape[0],):
            raise ValueError(
                f"a block needs samples of shape (n, samples_per_rev) and n timestamps, got "
                f"{self.samples.shape} and {self.timestamps.shape}"
            )
        if self.lost_before < 0:
            raise ValueError(f"lost_before must be >= 0, got {self.lost_before}")
        names = [self.channel, *(name for name, _ in self.more_channels)]
        if len(set(names)) != len(names):
            raise ValueError(f"a block's channels must differ, got {names}")
        for name, rows in self.more_channels:
            if not name or rows.ndim != 2 or rows.shape[0] != self.samples.shape[0]:
                raise ValueError(
                    f"channel {name!r}: a named channel of {self.samples.shape[0]} revolutions "
                    f"(shape (n, samples_per_rev)) is needed, got shape {rows.shape}"
                )
        for name in ("speed_rpm", "load"):
            value = getattr(self, name)
            if isinstance(value, np.ndarray) and value.shape != self.timestamps.shape:
                raise ValueError(
                    f"{name} per revolution needs shape {self.timestamps.shape}, got {value.shape}"
                )

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    def speeds(self) -> list[float | None]:
        """The speed of each revolution (``None`` where unknown)."""
        return _each(self.speed_rpm, len(self))

    def loads(self) -> list[float | None]:
        """The load of each revolution (``None`` where unknown)."""
        return _each(self.load, len(self))

    def channel_rows(self) -> list[tuple[str, NDArray[np.float64]]]:
        """Every channel's revolutions, in sending order: ``channel`` first."""
        return [(self.channel, self.samples), *self.more_channels]


def _each(value: PerRevolution, count: int) -> list[float | None]:
    if value is None:
        return [None] * count
    if isinstance(value, np.ndarray):
        return [float(v) for v in value]
    return [float(value)] * count


class Source(Protocol):
    """What the transport reads revolutions from."""

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        ...

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Yield blocks until the source is exhausted (a live source never is)."""
        ...


@runtime_checkable
class ReportingSource(Protocol):
    """A source that has something to tell once it ends (input it could not use)."""

    def problems(self) -> list[str]:
        """One line per kind of input left out, with its count; empty if none."""
        ...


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


class RevolutionGenerator(Protocol):
    """What `SimulatorSource` drives (`gearwatch.agent.simulator.GearboxSimulator`)."""

    def revolutions(self, count: int, day: float) -> NDArray[np.float64]:
        """The next ``count`` revolutions, as the machine runs on ``day`` of its life."""
        ...


@runtime_checkable
class SensorGenerator(Protocol):
    """A `RevolutionGenerator` of several sensors (`gearwatch.agent.simulator.GearboxSimulator`)."""

    def sensor_revolutions(
        self, count: int, day: float, sensors: tuple[SensorPath, ...]
    ) -> list[NDArray[np.float64]]:
        """The next ``count`` revolutions as each sensor measures them."""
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
    sensors : tuple of SensorPath or None
        Several accelerometers, one channel each
        (`gearwatch.agent.simulator.GearboxSimulator.sensor_revolutions`);
        None: one, the default channel.
    """

    def __init__(
        self,
        simulator: RevolutionGenerator,
        *,
        sensors: tuple[SensorPath, ...] | None = None,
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
        if sensors is not None and not isinstance(simulator, SensorGenerator):
            raise TypeError(f"{type(simulator).__name__} cannot simulate several sensors")
        self._sensors = sensors

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        return self._spr

    def _block(self, count: int, day: float) -> RevolutionBlock:
        stamps = self._pacer.stamp(count)
        if self._sensors is None:
            return RevolutionBlock(self._simulator.revolutions(count, day), stamps, self._speed)
        assert isinstance(self._simulator, SensorGenerator)
        seen = self._simulator.sensor_revolutions(count, day, self._sensors)
        names = [s.name for s in self._sensors]
        return RevolutionBlock(
            seen[0],
            stamps,
            self._speed,
            channel=names[0],
            more_channels=tuple(zip(names[1:], seen[1:], strict=True)),
        )

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Yield simulated blocks, the day advancing with every revolution."""
        produced = 0
        while self._max is None or produced < self._max:
            count = self._pacer.block_size
            if self._max is not None:
                count = min(count, self._max - produced)
            day = self._start_day + produced / self._per_day
            yield self._block(count, day)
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


def build_source(config: SourceConfig, framing: FramingConfig) -> Source:
    """Build the configured source from the installed source plugins (built-ins included).

    `ConfigError` names the file and the key if it cannot be built; see
    `gearwatch.agent.source_plugins.SourceHost` for the plugins.
    """
    from gearwatch.agent.source_plugins.host import build_source as build

    return build(config, framing)

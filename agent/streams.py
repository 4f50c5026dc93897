"""Any program's stream: interleaved little-endian float32 from stdin, a named pipe or a socket.

So that any acquisition tool can feed the agent, the ``stdin`` and ``pipe``
sources read the plainest format there is: frames of ``channels`` float32
values (little-endian IEEE-754), one frame per sampling instant, channel 0
first, nothing else (no header). Where the bytes come from:

``stdin``
    The agent's standard input (``daq-tool | gearwatch agent --source stdin``).
``pipe``
    ``path``: a named pipe (``mkfifo``), opened for reading (it waits for a
    writer), or a UNIX stream socket, connected to (the acquisition program
    serves it). Any other readable file is read as it is.

A read may return any number of bytes: a sample split across two reads is
put together. The end of input (the writer closes) ends the source, and the
agent then exits once the server has acknowledged every revolution. A
trailing partial sample at the end, and revolutions holding NaN or infinite
values, are left out and counted (`StreamSource.problems`, printed by the
agent when it ends), never sent: the server would reject them anyway.

How samples become revolutions is the framing's (`gearwatch.agent.stream_framing`):
``tacho_channel`` set: between the pulse's rising edges (``framing.fs`` needed);
else ``framing.fs`` and ``framing.rpm``: at the constant nominal speed; else
every ``framing.samples_per_rev`` samples (encoder-clocked sampling). Each
revolution is stamped with the time the agent read its last sample.

``load_channel`` names another channel as the operating load (a torque or
current transducer's analog output): it is cut into revolutions exactly as
the vibration is, and each revolution's mean is sent as the frame's ``load``
(``Frame.load``, field 7), so detectors can keep a baseline per load bin.

Without a tacho, ``mesh_teeth`` has the speed estimated from the signal: the
mesh line of a gear of that many teeth on the shaft, searched within
``framing.rpm·(1 ± speed_band)``, once a second (`gearwatch.agent.speed`);
frames carry the estimate instead of the nominal speed. (Revolutions are
still cut at the nominal speed: the estimate is the frames' operating state.)
"""

from __future__ import annotations

import io
import logging
import os
import socket
import stat
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.channels import (
    ChannelCut,
    ChannelCutter,
    LoadedCutter,
    VibrationChannel,
    vibration_channels,
)
from gearwatch.agent.config import ConfigError
from gearwatch.agent.source_plugins.hookspec import SourceContext
from gearwatch.agent.source_plugins.schema import OptionError, bounds
from gearwatch.agent.sources import MAX_BLOCK, Pacer, RevolutionBlock, Source, SourceError
from gearwatch.agent.speed import SpeedEstimator, mesh_speed_estimator
from gearwatch.agent.stream_framing import (
    AngularCutter,
    EdgeCutter,
    SteadyEdges,
    StreamCutter,
    TachoEdges,
)

__all__ = [
    "READ_BYTES",
    "ByteStream",
    "Interleaved",
    "PipeOptions",
    "StdinOptions",
    "StreamSource",
    "make_cutter",
    "make_speed_estimator",
    "open_path",
    "pipe_source",
    "stdin_source",
]

log = logging.getLogger(__name__)

READ_BYTES = 1 << 16
"""Bytes asked of one read: a live stream answers with what it has, up to this."""

SAMPLE = np.dtype("<f4")


class ByteStream(Protocol):
    """Where the bytes come from: ``read`` returns up to ``size`` bytes, ``b""`` at the end."""

    def read(self, size: int) -> bytes:
        """The next bytes (at least one, unless the input has ended)."""
        ...

    def close(self) -> None:
        """Release the input."""
        ...


class Interleaved:
    """Puts interleaved float32 frames together from reads of any length.

    Examples
    --------
    >>> frames = Interleaved(channels=2)
    >>> data = np.arange(4, dtype="<f4").tobytes()
    >>> frames.push(data[:5]).shape, frames.push(data[5:]).tolist()
    ((0, 2), [[0.0, 1.0], [2.0, 3.0]])
    """

    def __init__(self, channels: int) -> None:
        self.channels = channels
        self._frame = SAMPLE.itemsize * channels
        self._rest = b""

    @property
    def leftover(self) -> int:
        """Bytes of an incomplete frame held (at the end of input: a truncated sample)."""
        return len(self._rest)

    def push(self, data: bytes) -> NDArray[np.float64]:
        """The whole frames now available, shape ``(frames, channels)``, as float64."""
        data = self._rest + data
        whole = len(data) // self._frame * self._frame
        self._rest = data[whole:]
        values = np.frombuffer(data[:whole], dtype=SAMPLE).astype(np.float64)
        return values.reshape(-1, self.channels)


class _Socket:
    """A connected UNIX stream socket as a `ByteStream`."""

    def __init__(self, path: Path) -> None:
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._sock.connect(str(path))
        except OSError:
            self._sock.close()
            raise

    def read(self, size: int) -> bytes:
        return self._sock.recv(size)

    def close(self) -> None:
        self._sock.close()


class _Stdin:
    """Standard input as a `ByteStream` (``read1``: what one read gives, waiting for no more)."""

    def read(self, size: int) -> bytes:
        buffer = cast(io.BufferedIOBase, sys.stdin.buffer)  # BufferedReader, or BytesIO in tests
        return buffer.read1(size)

    def close(self) -> None:
        """Standard input stays open: it is the process's."""


def open_path(path: Path) -> ByteStream:
    """Connect to a UNIX socket, or open a named pipe or file for unbuffered reads."""
    if stat.S_ISSOCK(path.stat().st_mode):
        return _Socket(path)
    return open(path, "rb", buffering=0)


class StreamSource:
    """Revolutions from interleaved float32 read from a `ByteStream`.

    Parameters
    ----------
    name : str
        Names the input in messages (``stdin``, the path).
    open_stream : callable
        Opens the input when the first block is wanted (a named pipe waits for
        its writer there, not when the agent is configured).
    samples_per_rev : int
        Columns of every block.
    channels, tacho_channel : int
        Channels per frame, and the pulse's (or ``None``).
    cutter : ChannelCutter
        Turns every vibration channel's samples into revolutions, at the same
        boundaries (its channels: `gearwatch.agent.channels`).
    speed_rpm : float or None
        Stamped on revolutions whose speed the cutter does not measure.
    speed : SpeedEstimator or None
        Estimates the speed from the vibration instead (no tacho).
    load : tuple of (int, StreamCutter) or None
        The load channel and a cutter of its own, built like ``cutter`` (the
        same tacho gives it the same boundaries): each revolution's mean is
        its ``load``.
    """

    def __init__(
        self,
        name: str,
        open_stream: Callable[[], ByteStream],
        *,
        samples_per_rev: int,
        channels: int,
        tacho_channel: int | None,
        cutter: ChannelCutter,
        speed_rpm: float | None = None,
        speed: SpeedEstimator | None = None,
        load: tuple[int, StreamCutter] | None = None,
    ) -> None:
        column, load_cutter = (None, None) if load is None else load
        self._cutter = LoadedCutter(cutter, column, load_cutter)
        self.name = name
        self._estimator = speed
        self._open = open_stream
        self._spr = samples_per_rev
        self._frames = Interleaved(channels)
        self._channel = cutter.channels[0].column
        self._tacho = tacho_channel
        self._speed = speed_rpm
        self._pacer = Pacer(None)
        self.revolutions = 0
        self.non_finite = 0
        self.trailing_bytes = 0

    @property
    def samples_per_rev(self) -> int:
        """Columns of every block."""
        return self._spr

    def problems(self) -> list[str]:
        """What was left out of the input, one line each (empty if nothing)."""
        lines = []
        if self.non_finite:
            lines.append(
                f"{self.name}: {self.non_finite} revolutions with NaN or infinite samples "
                "left out (not sent)"
            )
        if self.trailing_bytes:
            lines.append(
                f"{self.name}: the input ended inside a sample: {self.trailing_bytes} trailing "
                f"bytes ignored (frames are {self._frames.channels} × 4 bytes)"
            )
        return lines

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Read until the input ends, yielding the revolutions each read completes."""
        try:
            stream = self._open()
        except OSError as exc:
            raise SourceError(f"{self.name}: cannot open: {exc.strerror or exc}") from exc
        try:
            while data := stream.read(READ_BYTES):
                frames = self._frames.push(data)
                tacho = None if self._tacho is None else frames[:, self._tacho]
                if self._estimator is not None:
                    self._estimator.push(frames[:, self._channel])
                yield from self._emit(*self._cutter.push(frames, tacho))
            yield from self._emit(*self._cutter.finish())
        finally:
            stream.close()
        self.trailing_bytes = self._frames.leftover
        for line in self.problems():
            log.warning("%s", line)
        log.info(
            "%s: input ended: %d revolutions, %d samples outside whole revolutions",
            self.name,
            self.revolutions,
            self._cutter.vibration.dropped_samples,
        )

    def _emit(
        self, cut: ChannelCut, loads: NDArray[np.float64] | None = None
    ) -> Iterator[RevolutionBlock]:
        finite = cut.finite()  # a revolution is left out on every channel together
        if loads is not None:
            finite &= np.isfinite(loads)
        if not finite.all():
            self.non_finite += int((~finite).sum())
            cut = cut.select(finite)
            loads = None if loads is None else loads[finite]
        for first in range(0, len(cut), MAX_BLOCK):
            part = cut.select(slice(first, first + MAX_BLOCK))
            speeds = part.cut.speeds_rpm
            speed = self._speed if speeds is None else speeds
            if speeds is None and self._estimator is not None and self._estimator.latest:
                speed = self._estimator.latest
            load = None if loads is None else loads[first : first + MAX_BLOCK]
            rows = part.cut.rows
            self.revolutions += rows.shape[0]
            yield RevolutionBlock(
                rows,
                self._pacer.stamp(rows.shape[0]),
                speed,
                load,
                channel=self._cutter.vibration.channels[0].name,
                more_channels=part.more,
            )


@dataclass(frozen=True, kw_only=True)
class StdinOptions:
    """The ``stdin`` source's keys."""

    channels: int = field(
        default=1, metadata=bounds(minimum=1, help="interleaved float32 channels per frame")
    )
    channel: int | tuple[int, ...] = field(
        default=0,
        metadata=bounds(
            minimum=0,
            help="0-based vibration channel, or a list of them (several sensors: ch0, ch2, ...)",
        ),
    )
    vibration_channels: tuple[Any, ...] | None = field(
        default=None,
        metadata=bounds(
            help="several sensors with names: a list of {name: ID, column: N} (not with channel)"
        ),
    )
    tacho_channel: int | None = field(
        default=None,
        metadata=bounds(
            minimum=0, help="0-based once-per-revolution pulse channel (needs framing.fs)"
        ),
    )
    tacho_level: float | None = field(
        default=None,
        metadata=bounds(help="the pulse's rising-edge level (default: from its first 2 s)"),
    )
    mesh_teeth: int | None = field(
        default=None,
        metadata=bounds(
            minimum=1, help="estimate the speed from this gear's mesh line (no tacho; fs, rpm)"
        ),
    )
    speed_band: float = field(
        default=0.25,
        metadata=bounds(above=0, help="the speed is searched within rpm·(1 ± this), < 1/3"),
    )
    load_channel: int | None = field(
        default=None,
        metadata=bounds(
            minimum=0, help="0-based load channel: each revolution's mean is sent as its load"
        ),
    )

    def vibration(self) -> tuple[VibrationChannel, ...]:
        """The vibration channels, their ids and columns (`gearwatch.agent.channels`)."""
        return vibration_channels(
            self.channel,
            self.vibration_channels,
            inputs=self.channels,
            taken={"tacho_channel": self.tacho_channel},
        )

    def __post_init__(self) -> None:
        if self.tacho_channel is not None and self.tacho_channel >= self.channels:
            raise OptionError("tacho_channel", f"a channel below channels ({self.channels})")
        vibration = [c.column for c in self.vibration()]
        if self.tacho_level is not None and self.tacho_channel is None:
            raise OptionError("tacho_level", "no value without a tacho_channel")
        if self.mesh_teeth is not None and self.tacho_channel is not None:
            raise OptionError("mesh_teeth", "no value with a tacho_channel (it measures the speed)")
        if self.load_channel is not None:
            if self.load_channel >= self.channels:
                raise OptionError("load_channel", f"a channel below channels ({self.channels})")
            if self.load_channel in (*vibration, self.tacho_channel):
                raise OptionError(
                    "load_channel", "another channel than the vibration's and tacho's"
                )
        if not self.speed_band < 1 / 3:
            raise OptionError("speed_band", "a number below 1/3 (the band must be under an octave)")


@dataclass(frozen=True, kw_only=True)
class PipeOptions(StdinOptions):
    """The ``pipe`` source's keys: those of ``stdin``, and the path."""

    path: Path = field(
        metadata=bounds(help="a named pipe (FIFO) to read, or a UNIX socket to connect to")
    )


def make_cutter(options: StdinOptions, context: SourceContext) -> tuple[StreamCutter, float | None]:
    """The cutter the framing and the options call for, and the speed to stamp (if constant)."""
    framing = context.framing
    spr = framing.samples_per_rev
    if options.tacho_channel is not None:
        if framing.fs is None:
            raise context.error("framing.fs", "the sampling rate in Hz: a tacho channel needs it")
        edges = TachoEdges(fs=framing.fs, level=options.tacho_level)
        return EdgeCutter(spr, fs=framing.fs, edges=edges, measured=True), None
    if framing.fs is not None and framing.rpm is not None:
        steady = SteadyEdges(
            fs=framing.fs, rpm=framing.rpm, samples_per_rev=framing.samples_per_rev
        )
        return EdgeCutter(spr, fs=framing.fs, edges=steady, measured=False), framing.rpm
    if framing.fs is not None:
        raise context.error(
            "framing.rpm",
            "the shaft speed with framing.fs (or a tacho_channel; or no fs "
            "for encoder-clocked samples)",
        )
    return AngularCutter(spr), framing.rpm


def make_speed_estimator(options: StdinOptions, context: SourceContext) -> SpeedEstimator | None:
    """The mesh-line speed estimator ``mesh_teeth`` asks for (it needs fs and rpm), or None."""
    if options.mesh_teeth is None:
        return None
    framing = context.framing
    if framing.fs is None or framing.rpm is None:
        raise context.error(
            "framing.fs", "framing.fs and framing.rpm (the nominal speed) with mesh_teeth"
        )
    if options.mesh_teeth * framing.rpm * (1 + options.speed_band) / 60.0 > framing.fs / 2:
        raise context.error("mesh_teeth", "a mesh below fs/2 at the top of the speed band")
    return mesh_speed_estimator(
        fs=framing.fs, teeth=options.mesh_teeth, rpm=framing.rpm, band=options.speed_band
    )


def _stream_source(
    name: str, open_stream: Callable[[], ByteStream], options: StdinOptions, context: SourceContext
) -> Source:
    speed = make_cutter(options, context)[1]
    return StreamSource(
        name,
        open_stream,
        samples_per_rev=context.framing.samples_per_rev,
        channels=options.channels,
        tacho_channel=options.tacho_channel,
        cutter=ChannelCutter(options.vibration(), lambda: make_cutter(options, context)[0]),
        speed_rpm=speed,
        speed=make_speed_estimator(options, context),
        load=None
        if options.load_channel is None
        else (options.load_channel, make_cutter(options, context)[0]),
    )


def stdin_source(options: StdinOptions, context: SourceContext) -> Source:
    """The ``stdin`` source."""
    return _stream_source("stdin", _Stdin, options, context)


def pipe_source(options: PipeOptions, context: SourceContext) -> Source:
    """The ``pipe`` source: ``path`` must exist when the agent starts (a FIFO or a socket)."""
    path = options.path
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise ConfigError(
            f"{context.origin}: source.path: expected a named pipe or UNIX socket, got "
            f"{str(path)!r} ({exc.strerror or exc})"
        ) from None
    if stat.S_ISDIR(mode):
        raise ConfigError(
            f"{context.origin}: source.path: expected a named pipe or UNIX socket, got the "
            f"folder {str(path)!r}"
        )
    return _stream_source(str(path), lambda: open_path(path), options, context)

"""The ``soundcard`` source: USB IEPE interfaces and audio interfaces, through PortAudio.

Sound-card class devices sample on their own clock, so revolutions are cut by
computed order tracking: a once-per-revolution tacho on a second channel
(``tacho_channel``), or the nominal speed (``framing.rpm``), and the
band-limited resampler of `gearwatch.agent.stream_framing`. ``framing.fs`` is
the rate the device is opened at. ``load_channel`` names another input as the
operating load, cut at the same boundaries; each revolution's mean is its load.

Needs the ``sounddevice`` package (``pip install 'gearwatch[sounddevice]'``)
and PortAudio (Debian: ``libportaudio2``). The driver-facing part is
`open_input`, a dozen lines: PortAudio's callback copies each buffer into a
`~gearwatch.agent.acquisition.SampleRing` and never waits; a buffer PortAudio
reports as overflowed (``input_overflow``) becomes a loss, sized from the
callback's ADC times when the host API gives them, and reported as a gap.
"""

from __future__ import annotations

import importlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gearwatch.agent.acquisition import UNKNOWN_LOSS, LiveSource, SampleRing
from gearwatch.agent.config import ConfigError
from gearwatch.agent.source_plugins.hookspec import SourceContext
from gearwatch.agent.source_plugins.schema import OptionError, bounds
from gearwatch.agent.sources import Source
from gearwatch.agent.streams import StdinOptions, make_cutter, make_speed_estimator

__all__ = ["SoundcardOptions", "lost_frames", "open_input", "soundcard_source"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SoundcardOptions(StdinOptions):
    """The ``soundcard`` source's keys (``channels`` etc. as for ``stdin``)."""

    channels: int = field(default=2, metadata=bounds(minimum=1, help="input channels to open"))
    device: str | int | None = field(
        default=None,
        metadata=bounds(help="PortAudio device: index, or part of its name (default: the default)"),
    )
    blocksize: int = field(
        default=0, metadata=bounds(minimum=0, help="frames per callback (0: PortAudio chooses)")
    )
    ring_seconds: float = field(
        default=10.0,
        metadata=bounds(above=0, help="seconds of samples held between callback and sender"),
    )
    seconds: float | None = field(
        default=None, metadata=bounds(above=0, help="stop after this long (default: never)")
    )
    max_revolutions: int | None = field(
        default=None, metadata=bounds(minimum=1, help="stop after this many revolutions")
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.device, str) and not self.device.strip():
            raise OptionError("device", "a device index or a non-empty part of its name")


def lost_frames(expected_adc: float | None, adc: float, fs: float) -> int:
    """Frames lost before a buffer that PortAudio says overflowed, from its ADC time.

    ``expected_adc`` is when the buffer would have started had nothing been
    lost (the previous one's start plus its length); 0 times mean the host
    API gives none, and the loss is `UNKNOWN_LOSS`.

    Examples
    --------
    >>> lost_frames(10.0, 10.5, 48000.0), lost_frames(None, 3.0, 48000.0)
    (24000, -1)
    """
    if expected_adc is None or adc <= 0 or expected_adc <= 0:
        return UNKNOWN_LOSS
    return max(1, round((adc - expected_adc) * fs))


def open_input(
    options: SoundcardOptions, fs: float
) -> Callable[[], tuple[SampleRing, Callable[[], None]]]:
    """A starter for `LiveSource`: opens a PortAudio input stream into a ring, and its stop."""

    def start() -> tuple[SampleRing, Callable[[], None]]:
        sounddevice = importlib.import_module("sounddevice")  # untyped for mypy: Any
        ring = SampleRing(max(1, round(options.ring_seconds * fs)))
        expected: list[float | None] = [None]

        def callback(indata: Any, frames: int, time: Any, status: Any) -> None:
            adc = float(time.inputBufferAdcTime)
            lost = lost_frames(expected[0], adc, fs) if status.input_overflow else 0
            expected[0] = adc + frames / fs if adc > 0 else None
            ring.push(np.array(indata, dtype=np.float64), lost=lost)

        stream = sounddevice.InputStream(
            device=options.device,
            channels=options.channels,
            samplerate=fs,
            blocksize=options.blocksize,
            dtype="float32",
            callback=callback,
            finished_callback=ring.close,
        )
        stream.start()
        log.info("soundcard: %s open at %g Hz, %d channels", stream.device, fs, options.channels)

        def stop() -> None:
            stream.stop()
            stream.close()
            ring.close()

        return ring, stop

    return start


def _timed(
    start: Callable[[], tuple[SampleRing, Callable[[], None]]], seconds: float | None
) -> Callable[[], tuple[SampleRing, Callable[[], None]]]:
    """Close the ring after ``seconds`` (the source then ends with what it has)."""
    if seconds is None:
        return start

    def timed() -> tuple[SampleRing, Callable[[], None]]:
        ring, stop = start()
        timer = threading.Timer(seconds, ring.close)
        timer.daemon = True
        timer.start()

        def stop_all() -> None:
            timer.cancel()
            stop()

        return ring, stop_all

    return timed


def soundcard_source(options: SoundcardOptions, context: SourceContext) -> Source:
    """The ``soundcard`` source: needs ``framing.fs``, and a tacho channel or ``framing.rpm``."""
    framing = context.framing
    if framing.fs is None:
        raise context.error("framing.fs", "the rate in Hz to open the sound card at")
    try:
        importlib.import_module("sounddevice")  # PortAudio itself is loaded here too
    except (ImportError, OSError) as exc:
        raise ConfigError(
            f"{context.origin}: source.type: soundcard needs sounddevice and PortAudio "
            f"(pip install 'gearwatch[sounddevice]'; Debian: libportaudio2): {exc}"
        ) from None
    cutter, speed = make_cutter(options, context)
    del cutter  # built again for every restart after a loss
    rpm = framing.rpm
    return LiveSource(
        f"soundcard {options.device if options.device is not None else 'default'}",
        _timed(open_input(options, framing.fs), options.seconds),
        samples_per_rev=framing.samples_per_rev,
        channels=options.vibration(),
        tacho_channel=options.tacho_channel,
        new_cutter=lambda: make_cutter(options, context)[0],
        revolution_frames=framing.fs * 60.0 / rpm if rpm else framing.fs,
        fs=framing.fs,
        speed_rpm=speed,
        speed=make_speed_estimator(options, context),
        max_revolutions=options.max_revolutions,
        load_channel=options.load_channel,
    )

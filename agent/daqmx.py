"""The ``nidaqmx`` source: an NI-DAQmx analog input task, planned as data and read by our code.

Two ways to clock it (``clock``):

``encoder``
    The encoder's pulses, wired to a PFI terminal, *are* the sample clock:
    every pulse takes one sample, so ``framing.samples_per_rev`` samples (the
    encoder's pulses per revolution) are exactly one revolution, with no
    resampling. ``max_rate`` is the highest pulse rate expected (DAQmx sizes
    its timing with it). An ``index_terminal`` (the encoder's once-per-turn
    Z pulse) start-triggers the task, so every start, and every restart after
    an overrun, begins at the same angle; without it a restart loses the
    shaft's phase.
``internal``
    The device's clock at ``framing.fs``, and a counter counting a tacho's
    pulses on the same sample clock (``counter``, ``counter_terminal``), so
    each sample knows its pulse count: revolutions are cut between pulses and
    resampled (computed order tracking), or at ``framing.rpm`` without a counter.

IEPE accelerometers: ``iepe_current_ma`` (2 or 4 mA usually; 0 for a
voltage input), ``coupling`` (``ac``: IEPE's bias removed in hardware),
``sensitivity_mv_per_g`` (samples in g; none: in volts).

Operating load: ``load_channel`` adds one more physical channel to the task
(a voltage input, DC-coupled, no excitation, ±``load_range`` V), sampled on
the same clock, so it is cut at the vibration's boundaries; each revolution's
mean is sent as its ``load``.

The layers, so that everything but the driver's calls is tested without NI's
driver (none exists on the machines this was written on):

- `plan_task` turns the options into a `TaskPlan` (`gearwatch.agent.daqmx_plan`),
  plain data, checked;
- `DaqReader` (`gearwatch.agent.daqmx_reading`) is the thin interface a task
  is read through: start, read what is there, restart after an overrun, close;
  `gearwatch.agent.daqmx_driver` implements it with ``nidaqmx`` (the only
  module that imports it: a few dozen explicit calls, never run here);
- `acquire` (the same module) is the read loop: it moves chunks into the
  `~gearwatch.agent.acquisition.SampleRing`, turns the counter's counts into
  a pulse channel, and turns an `OverrunError` into a loss of estimated size,
  which the agent reports to the server as a gap, never hides.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from gearwatch.agent.acquisition import LiveSource, SampleRing
from gearwatch.agent.channels import VibrationChannel, vibration_channels
from gearwatch.agent.config import ConfigError
from gearwatch.agent.daqmx_plan import (
    AnalogChannel,
    CounterTacho,
    EncoderClock,
    InternalClock,
    TaskPlan,
)
from gearwatch.agent.daqmx_reading import DaqReader, OverrunError, acquire, revolution_pulse
from gearwatch.agent.source_plugins.hookspec import SourceContext
from gearwatch.agent.source_plugins.schema import OptionError, bounds
from gearwatch.agent.sources import Source
from gearwatch.agent.stream_framing import (
    AngularCutter,
    EdgeCutter,
    SteadyEdges,
    StreamCutter,
    TachoEdges,
)

__all__ = [
    "AnalogChannel",
    "CounterTacho",
    "DaqReader",
    "DaqmxOptions",
    "EncoderClock",
    "InternalClock",
    "OverrunError",
    "TaskPlan",
    "acquire",
    "daqmx_source",
    "live_source",
    "plan_task",
    "revolution_pulse",
]

log = logging.getLogger(__name__)

Terminal = Literal["default", "pseudo_diff", "diff", "rse", "nrse"]


@dataclass(frozen=True, kw_only=True)
class DaqmxOptions:
    """The ``nidaqmx`` source's keys."""

    physical_channels: tuple[str, ...] | str = field(
        metadata=bounds(help="analog inputs, e.g. Dev1/ai0 (the first is the vibration's)")
    )
    channel: int | tuple[int, ...] = field(
        default=0,
        metadata=bounds(
            minimum=0, help="0-based vibration input, or a list (several sensors: ch0, ch1, ...)"
        ),
    )
    vibration_channels: tuple[Any, ...] | None = field(
        default=None,
        metadata=bounds(help="several sensors with names: a list of {name: ID, column: INPUT}"),
    )
    clock: Literal["encoder", "internal"] = field(
        metadata=bounds(help="encoder: the encoder's pulses clock the samples; internal: fs")
    )
    clock_terminal: str | None = field(
        default=None, metadata=bounds(help="encoder: the PFI terminal, e.g. /Dev1/PFI0")
    )
    max_rate: float | None = field(
        default=None, metadata=bounds(above=0, help="encoder: highest pulse rate expected, Hz")
    )
    index_terminal: str | None = field(
        default=None, metadata=bounds(help="encoder: the Z pulse, start trigger (keeps the phase)")
    )
    counter: str | None = field(
        default=None, metadata=bounds(help="internal: a counter for the tacho, e.g. Dev1/ctr0")
    )
    counter_terminal: str | None = field(
        default=None, metadata=bounds(help="internal: the tacho's terminal, e.g. /Dev1/PFI1")
    )
    tacho_pulses_per_rev: int = field(
        default=1, metadata=bounds(minimum=1, help="internal: tacho pulses a revolution")
    )
    sensitivity_mv_per_g: float | None = field(
        default=None, metadata=bounds(above=0, help="accelerometer sensitivity (none: volts)")
    )
    range: float = field(default=5.0, metadata=bounds(above=0, help="± range, in g or V"))
    iepe_current_ma: float = field(
        default=4.0, metadata=bounds(minimum=0, help="IEPE excitation current (0: none)")
    )
    coupling: Literal["ac", "dc"] = field(
        default="ac", metadata=bounds(help="ac for IEPE (removes the bias), or dc")
    )
    terminal: Terminal = field(default="pseudo_diff", metadata=bounds(help="input configuration"))
    buffer_seconds: float = field(
        default=10.0, metadata=bounds(above=0, help="DAQmx buffer, seconds at the nominal rate")
    )
    read_timeout: float = field(
        default=10.0, metadata=bounds(above=0, help="seconds a read waits for a sample")
    )
    ring_seconds: float = field(
        default=10.0, metadata=bounds(above=0, help="seconds held between reader and sender")
    )
    max_revolutions: int | None = field(
        default=None, metadata=bounds(minimum=1, help="stop after this many revolutions")
    )
    load_channel: str | None = field(
        default=None,
        metadata=bounds(
            help="one more analog input for the operating load, e.g. Dev1/ai3 (its mean a rev)"
        ),
    )
    load_range: float = field(
        default=10.0, metadata=bounds(above=0, help="the load input's ± range, V (DC, no IEPE)")
    )

    def __post_init__(self) -> None:
        self.vibration()  # raises OptionError for a channel outside the inputs
        if self.load_channel is not None:
            if not self.load_channel.strip():
                raise OptionError("load_channel", "a physical channel, e.g. Dev1/ai3")
            if self.load_channel in self.inputs():
                raise OptionError(
                    "load_channel", "another input than the vibration's (physical_channels)"
                )
            if self.load_channel in (self.counter, self.counter_terminal, self.clock_terminal):
                raise OptionError("load_channel", "another input than the tacho's or clock's")
        if self.clock == "encoder":
            if self.clock_terminal is None or self.max_rate is None:
                raise OptionError("clock_terminal", "a PFI terminal, with max_rate, for encoder")
            if self.counter is not None:
                raise OptionError("counter", "no counter with the encoder clock")
        elif self.index_terminal is not None or self.clock_terminal is not None:
            raise OptionError("index_terminal", "no clock or index terminal with clock internal")
        if (self.counter is None) != (self.counter_terminal is None):
            raise OptionError("counter_terminal", "given with counter, or neither")
        if self.iepe_current_ma and self.coupling == "dc":
            log.warning("nidaqmx: IEPE with DC coupling: the sensor's bias stays in the signal")

    def vibration(self) -> tuple[VibrationChannel, ...]:
        """The vibration channels, their ids and inputs (`gearwatch.agent.channels`)."""
        return vibration_channels(
            self.channel, self.vibration_channels, inputs=len(self.inputs()), inputs_name="inputs"
        )

    def inputs(self) -> tuple[str, ...]:
        """The analog inputs, as a tuple."""
        channels = self.physical_channels
        return (channels,) if isinstance(channels, str) else tuple(channels)


def plan_task(options: DaqmxOptions, context: SourceContext) -> TaskPlan:
    """The `TaskPlan` the options and the framing call for; `ConfigError` if they disagree."""
    framing = context.framing
    clock: EncoderClock | InternalClock
    if options.clock == "encoder":
        assert options.clock_terminal is not None and options.max_rate is not None
        if framing.fs is not None or framing.rpm is not None:
            raise context.error("framing.fs", "no fs or rpm with the encoder clock")
        clock = EncoderClock(
            options.clock_terminal,
            framing.samples_per_rev,
            options.max_rate,
            options.index_terminal,
        )
    else:
        if framing.fs is None:
            raise context.error("framing.fs", "the sample rate in Hz for clock internal")
        if options.counter is None and framing.rpm is None:
            raise context.error("framing.rpm", "the shaft speed, or a counter tacho")
        clock = InternalClock(framing.fs)
    tacho = None
    if options.counter is not None:
        assert options.counter_terminal is not None
        tacho = CounterTacho(
            options.counter, options.counter_terminal, options.tacho_pulses_per_rev
        )
    channel = [
        AnalogChannel(
            physical,
            options.range,
            options.sensitivity_mv_per_g,
            options.iepe_current_ma / 1000.0,
            options.coupling,
            options.terminal,
        )
        for physical in options.inputs()
    ]
    load = None
    if options.load_channel is not None:  # a plain voltage: DC, no excitation
        load = len(channel)
        channel.append(
            AnalogChannel(
                options.load_channel, options.load_range, None, 0.0, "dc", options.terminal
            )
        )
    rate = clock.rate if isinstance(clock, InternalClock) else clock.max_rate
    return TaskPlan(
        tuple(channel),
        clock,
        tacho,
        buffer_samples=max(1000, math.ceil(options.buffer_seconds * rate)),
        read_timeout=options.read_timeout,
        load_column=load,
    )


def _cutter(plan: TaskPlan, context: SourceContext) -> Callable[[], StreamCutter]:
    spr = context.framing.samples_per_rev
    if isinstance(plan.clock, EncoderClock):
        return lambda: AngularCutter(spr)
    fs = plan.clock.rate
    if plan.tacho is not None:
        return lambda: EdgeCutter(spr, fs=fs, edges=TachoEdges(fs=fs, level=0.5), measured=True)
    rpm = context.framing.rpm
    assert rpm is not None
    return lambda: EdgeCutter(
        spr, fs=fs, edges=SteadyEdges(fs=fs, rpm=rpm, samples_per_rev=spr), measured=False
    )


def live_source(
    plan: TaskPlan,
    open_reader: Callable[[TaskPlan], DaqReader],
    options: DaqmxOptions,
    context: SourceContext,
) -> LiveSource:
    """The `LiveSource` over a reader thread running `acquire` (any `DaqReader`: tests' too)."""
    framing = context.framing

    def start() -> tuple[SampleRing, Callable[[], None]]:
        reader = open_reader(plan)
        ring = SampleRing(max(1, round(options.ring_seconds * plan.nominal_rate)))
        stop = threading.Event()
        thread = threading.Thread(
            target=acquire, args=(reader, ring, stop), kwargs={"plan": plan}, daemon=True
        )
        thread.start()

        def halt() -> None:
            stop.set()
            thread.join(plan.read_timeout + 5)

        return ring, halt

    encoder = isinstance(plan.clock, EncoderClock)
    fs = None if encoder else plan.nominal_rate
    rpm = framing.rpm
    # Frames a revolution, to size a loss (with a tacho and no rpm: 1 s until a speed is measured).
    revolution = float(framing.samples_per_rev) if fs is None else fs * 60 / rpm if rpm else fs
    return LiveSource(
        f"nidaqmx {', '.join(plan.channels[c.column].physical for c in options.vibration())}",
        start,
        samples_per_rev=framing.samples_per_rev,
        channels=options.vibration(),
        tacho_channel=len(plan.channels) if plan.tacho is not None else None,
        new_cutter=_cutter(plan, context),
        revolution_frames=revolution,
        fs=fs,
        speed_rpm=None if plan.tacho is not None else rpm,
        max_revolutions=options.max_revolutions,
        load_channel=plan.load_column,
    )


def daqmx_source(options: DaqmxOptions, context: SourceContext) -> Source:
    """The ``nidaqmx`` source (needs ``gearwatch[nidaqmx]`` and NI's driver)."""
    plan = plan_task(options, context)
    try:
        from gearwatch.agent.daqmx_driver import open_reader
    except ImportError as exc:
        raise ConfigError(
            f"{context.origin}: source.type: nidaqmx needs the nidaqmx package and NI-DAQmx "
            f"(pip install 'gearwatch[nidaqmx]'): {exc}"
        ) from None
    return live_source(plan, open_reader, options, context)

"""What a DAQmx task is asked to be, as plain data: channels, clock, tacho, buffer.

`gearwatch.agent.daqmx.plan_task` builds a `TaskPlan` from the source's
options and checks it; `gearwatch.agent.daqmx_driver` applies it with NI's
``nidaqmx``. Kept as data so the configuration is tested without the driver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["AnalogChannel", "CounterTacho", "EncoderClock", "InternalClock", "TaskPlan"]


@dataclass(frozen=True)
class AnalogChannel:
    """One analog input: an IEPE accelerometer, or a plain voltage.

    ``sensitivity_mv_per_g`` set: an accelerometer channel in g, range ±``range``
    g; None: a voltage channel, ±``range`` V. ``iepe_current_a`` 0 is no
    excitation.
    """

    physical: str
    range: float
    sensitivity_mv_per_g: float | None
    iepe_current_a: float
    coupling: Literal["ac", "dc"]
    terminal: Literal["default", "pseudo_diff", "diff", "rse", "nrse"]


@dataclass(frozen=True)
class EncoderClock:
    """The encoder is the sample clock: one sample a pulse, ``pulses_per_rev`` a revolution."""

    terminal: str
    pulses_per_rev: int
    max_rate: float
    index_terminal: str | None = None


@dataclass(frozen=True)
class InternalClock:
    """The device's own sample clock at ``rate`` Hz."""

    rate: float


@dataclass(frozen=True)
class CounterTacho:
    """A counter counting the tacho's rising edges, sampled on the analog input's clock."""

    counter: str
    terminal: str
    pulses_per_rev: int = 1


@dataclass(frozen=True)
class TaskPlan:
    """Everything the driver is asked to set up, as data (what `daqmx_driver` applies).

    Attributes
    ----------
    channels : tuple of AnalogChannel
        In column order of what the reader returns.
    clock : EncoderClock or InternalClock
        The sample clock.
    tacho : CounterTacho or None
        With an internal clock: the counter, read as one more column.
    buffer_samples : int
        Samples per channel DAQmx buffers (its overrun happens past this).
    read_timeout : float
        Seconds a read waits for at least one sample.
    load_column : int or None
        Which of ``channels`` is the operating load (a plain voltage, after
        the vibration inputs), or None.
    """

    channels: tuple[AnalogChannel, ...]
    clock: EncoderClock | InternalClock
    tacho: CounterTacho | None
    buffer_samples: int
    read_timeout: float
    load_column: int | None = None

    @property
    def nominal_rate(self) -> float:
        """Samples per second: the internal rate, or the encoder's highest."""
        return self.clock.rate if isinstance(self.clock, InternalClock) else self.clock.max_rate

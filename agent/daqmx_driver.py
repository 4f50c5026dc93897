"""The driver-facing part of the ``nidaqmx`` source: a `TaskPlan` applied with NI's ``nidaqmx``.

The only module that imports ``nidaqmx``. It is kept to explicit calls, one
per line of the plan, because it has NOT been run against a driver or a
device: no NI-DAQmx driver exists on the machines it was written on. What
was checked: the calls and constants exist with these names and arguments
in ``nidaqmx`` 1.x's Python API. Everything it is given and everything it
returns goes through code that is tested (`gearwatch.agent.daqmx`).
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.daqmx_plan import AnalogChannel, EncoderClock, InternalClock, TaskPlan
from gearwatch.agent.daqmx_reading import OverrunError

__all__ = ["OVERRUN_CODES", "TIMEOUT_CODE", "NidaqmxReader", "open_reader"]

OVERRUN_CODES = frozenset({-200279, -200714})
"""DAQmx errors meaning samples were lost: the reads did not keep up, or the transfers did not."""

TIMEOUT_CODE = -200284
"""No sample within the read's timeout: a stopped machine on the encoder clock, not an error."""


def _module(name: str) -> Any:
    """``nidaqmx`` (or a submodule), untyped: it ships no type information mypy can use."""
    return importlib.import_module(name)


def open_reader(plan: TaskPlan) -> NidaqmxReader:
    """A `~gearwatch.agent.daqmx.DaqReader` for ``plan`` on NI-DAQmx."""
    return NidaqmxReader(plan)


class NidaqmxReader:
    """The analog input task (and the counter task for a tacho), configured from a plan."""

    def __init__(self, plan: TaskPlan) -> None:
        nidaqmx = _module("nidaqmx")
        self._plan = plan
        self._nidaqmx = nidaqmx
        self._ai = nidaqmx.Task()
        self._ci: Any = None
        try:
            for channel in plan.channels:
                self._add_channel(channel)
            self._clock()
            if plan.tacho is not None:
                self._ci = nidaqmx.Task()
                self._counter()
        except Exception:
            self.close()
            raise

    def _add_channel(self, channel: AnalogChannel) -> None:
        c = _module("nidaqmx.constants")

        terminal = {
            "default": c.TerminalConfiguration.DEFAULT,
            "pseudo_diff": c.TerminalConfiguration.PSEUDO_DIFF,
            "diff": c.TerminalConfiguration.DIFF,
            "rse": c.TerminalConfiguration.RSE,
            "nrse": c.TerminalConfiguration.NRSE,
        }[channel.terminal]
        excitation = (
            c.ExcitationSource.INTERNAL if channel.iepe_current_a > 0 else c.ExcitationSource.NONE
        )
        if channel.sensitivity_mv_per_g is not None:
            added = self._ai.ai_channels.add_ai_accel_chan(
                channel.physical,
                terminal_config=terminal,
                min_val=-channel.range,
                max_val=channel.range,
                units=c.AccelUnits.G,
                sensitivity=channel.sensitivity_mv_per_g,
                sensitivity_units=c.AccelSensitivityUnits.MILLIVOLTS_PER_G,
                current_excit_source=excitation,
                current_excit_val=channel.iepe_current_a,
            )
        else:
            added = self._ai.ai_channels.add_ai_voltage_chan(
                channel.physical,
                terminal_config=terminal,
                min_val=-channel.range,
                max_val=channel.range,
            )
            if channel.iepe_current_a > 0:
                added.ai_excit_src = excitation
                added.ai_excit_voltage_or_current = c.ExcitationVoltageOrCurrent.USE_CURRENT
                added.ai_excit_val = channel.iepe_current_a
        added.ai_coupling = c.Coupling.AC if channel.coupling == "ac" else c.Coupling.DC

    def _clock(self) -> None:
        c = _module("nidaqmx.constants")

        clock = self._plan.clock
        continuous = c.AcquisitionType.CONTINUOUS
        buffer = self._plan.buffer_samples
        if isinstance(clock, EncoderClock):
            self._ai.timing.cfg_samp_clk_timing(
                clock.max_rate,
                source=clock.terminal,
                active_edge=c.Edge.RISING,
                sample_mode=continuous,
                samps_per_chan=buffer,
            )
            if clock.index_terminal is not None:
                self._ai.triggers.start_trigger.cfg_dig_edge_start_trig(
                    clock.index_terminal, trigger_edge=c.Edge.RISING
                )
        else:
            assert isinstance(clock, InternalClock)
            self._ai.timing.cfg_samp_clk_timing(
                clock.rate, sample_mode=continuous, samps_per_chan=buffer
            )
        self._ai.in_stream.input_buf_size = buffer

    def _counter(self) -> None:
        c = _module("nidaqmx.constants")

        tacho = self._plan.tacho
        clock = self._plan.clock
        assert tacho is not None and isinstance(clock, InternalClock)
        channel = self._ci.ci_channels.add_ci_count_edges_chan(
            tacho.counter, edge=c.Edge.RISING, initial_count=0
        )
        channel.ci_count_edges_term = tacho.terminal
        device = self._plan.channels[0].physical.split("/")[0]
        self._ci.timing.cfg_samp_clk_timing(
            clock.rate,
            source=f"/{device}/ai/SampleClock",  # one count per analog sample
            sample_mode=c.AcquisitionType.CONTINUOUS,
            samps_per_chan=self._plan.buffer_samples,
        )

    def start(self) -> None:
        """Arm the counter, then start the analog input whose clock drives it."""
        if self._ci is not None:
            self._ci.start()
        self._ai.start()

    def read(self) -> NDArray[np.float64]:
        """What is available (at least one sample, or none after the timeout), as frames."""
        errors = self._nidaqmx.errors
        try:
            available = int(self._ai.in_stream.avail_samp_per_chan)
            count = min(max(available, 1), self._plan.buffer_samples)
            data = np.asarray(
                self._ai.read(number_of_samples_per_channel=count, timeout=self._plan.read_timeout),
                dtype=np.float64,
            ).reshape(len(self._plan.channels), -1)
            if self._ci is not None:
                counts = np.asarray(
                    self._ci.read(
                        number_of_samples_per_channel=data.shape[1],
                        timeout=self._plan.read_timeout,
                    ),
                    dtype=np.float64,
                ).reshape(1, -1)
                data = np.vstack([data, counts])
        except errors.DaqError as exc:
            if exc.error_code in OVERRUN_CODES:
                raise OverrunError(f"DAQmx error {exc.error_code}") from exc
            if exc.error_code == TIMEOUT_CODE:
                return np.empty((0, len(self._plan.channels) + (self._ci is not None)))
            raise
        return data.T

    def restart(self) -> None:
        """Stop and start again (the counter restarts at 0; the index pulse re-arms)."""
        self._ai.stop()
        if self._ci is not None:
            self._ci.stop()
        self.start()

    def close(self) -> None:
        """Release both tasks."""
        for task in (self._ai, self._ci):
            if task is not None:
                task.close()

"""The ``nidaqmx`` source without NI's driver: the task plan as data, the read loop, overruns.

`FakeReader` implements our own `DaqReader` interface (start, read, restart,
close) from a script; it imitates nothing of ``nidaqmx``'s API. The driver
calls (`gearwatch.agent.daqmx_driver`) are not run here: there is no driver.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from gearwatch.agent.acquisition import SampleRing
from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.daqmx import (
    AnalogChannel,
    CounterTacho,
    DaqmxOptions,
    EncoderClock,
    InternalClock,
    OverrunError,
    TaskPlan,
    acquire,
    live_source,
    plan_task,
)
from gearwatch.agent.source_plugins import SourceContext
from gearwatch.agent.sources import RevolutionBlock, SourceError, build_source

SPR = 64


def context(**framing: float) -> SourceContext:
    return SourceContext("nidaqmx", FramingConfig(samples_per_rev=SPR, **framing), "agent.yaml")


ENCODER = DaqmxOptions(
    physical_channels=("Dev1/ai0", "Dev1/ai1"),
    clock="encoder",
    clock_terminal="/Dev1/PFI0",
    max_rate=25_600.0,
    index_terminal="/Dev1/PFI2",
    sensitivity_mv_per_g=100.0,
    range=50.0,
)


def test_an_encoder_clocked_iepe_task_is_planned_as_data() -> None:
    plan = plan_task(ENCODER, context())
    accel = AnalogChannel("Dev1/ai0", 50.0, 100.0, 0.004, "ac", "pseudo_diff")
    assert plan == TaskPlan(
        (accel, AnalogChannel("Dev1/ai1", 50.0, 100.0, 0.004, "ac", "pseudo_diff")),
        EncoderClock(
            "/Dev1/PFI0", pulses_per_rev=SPR, max_rate=25_600.0, index_terminal="/Dev1/PFI2"
        ),
        None,
        buffer_samples=256_000,  # 10 s at the highest pulse rate
        read_timeout=10.0,
    )


def test_an_internal_clock_with_a_counter_tacho_is_planned_as_data() -> None:
    options = DaqmxOptions(
        physical_channels="cDAQ1Mod1/ai3",
        clock="internal",
        counter="cDAQ1Mod2/ctr0",
        counter_terminal="/cDAQ1/PFI1",
        tacho_pulses_per_rev=2,
        iepe_current_ma=2.0,
        coupling="ac",
        buffer_seconds=4.0,
    )
    plan = plan_task(options, context(fs=51_200.0))
    assert plan.channels == (AnalogChannel("cDAQ1Mod1/ai3", 5.0, None, 0.002, "ac", "pseudo_diff"),)
    assert plan.clock == InternalClock(51_200.0)
    assert plan.tacho == CounterTacho("cDAQ1Mod2/ctr0", "/cDAQ1/PFI1", pulses_per_rev=2)
    assert plan.buffer_samples == 204_800


@pytest.mark.parametrize(
    ("options", "framing", "message"),
    [
        (
            {"clock": "encoder"},
            {},
            r"source\.clock_terminal: expected a PFI terminal, with max_rate",
        ),
        (
            {"clock": "encoder", "clock_terminal": "/Dev1/PFI0", "max_rate": 1e4},
            {"fs": 1e4},
            r"framing\.fs: expected no fs or rpm with the encoder clock",
        ),
        ({"clock": "internal"}, {}, r"framing\.fs: expected the sample rate in Hz"),
        (
            {"clock": "internal"},
            {"fs": 1e4},
            r"framing\.rpm: expected the shaft speed, or a counter",
        ),
        (
            {"clock": "internal", "counter": "Dev1/ctr0"},
            {"fs": 1e4},
            r"source\.counter_terminal: expected given with counter, or neither",
        ),
        ({"clock": "internal", "channel": 1}, {"fs": 1e4}, r"source\.channel: expected an input"),
    ],
)
def test_options_that_disagree_are_refused_before_any_driver_call(
    options: dict[str, object], framing: dict[str, float], message: str
) -> None:
    config = SourceConfig(
        "nidaqmx", {"type": "nidaqmx", "physical_channels": "Dev1/ai0", **options}, "agent.yaml"
    )
    with pytest.raises(ConfigError, match=message):
        build_source(config, FramingConfig(samples_per_rev=SPR, **framing))


Step = np.ndarray | OverrunError | Exception


@dataclass
class FakeReader:
    """Our `DaqReader` interface, played from a script of chunks, overruns and failures."""

    script: list[Step]
    clock: list[float] = field(default_factory=lambda: [0.0])
    seconds_per_step: float = 0.1
    calls: list[str] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    end_with_failure: bool = True
    columns: int = 2

    def start(self) -> None:
        self.calls.append("start")

    def read(self) -> np.ndarray:
        self.clock[0] += self.seconds_per_step
        if not self.script:  # a machine standing still: reads time out with nothing
            self.done.set()
            if self.end_with_failure:
                raise RuntimeError("end of script")
            time.sleep(0.01)
            return np.empty((0, self.columns))
        step = self.script.pop(0)
        if isinstance(step, Exception):
            raise step
        return step

    def restart(self) -> None:
        self.calls.append("restart")

    def close(self) -> None:
        self.calls.append("close")


def angles(first: int, count: int, columns: int = 2) -> np.ndarray:
    """Encoder-clocked frames: every sample holds its absolute sample number."""
    values = np.arange(first, first + count, dtype=np.float64)
    return np.stack([values] * columns, axis=1)


def run_loop(reader: FakeReader, plan: TaskPlan) -> list[tuple[np.ndarray, int]]:
    ring = SampleRing(1 << 20)
    acquire(reader, ring, threading.Event(), plan=plan, clock=lambda: reader.clock[0])
    pieces = []
    while True:
        try:
            piece = ring.pop(timeout=0)
        except SourceError:
            break
        if piece is None:
            break
        pieces.append((piece.samples, piece.lost))
    return pieces


def test_an_overrun_of_known_size_is_carried_with_the_next_chunk() -> None:
    plan = plan_task(ENCODER, context())
    reader = FakeReader([angles(0, 100), OverrunError("-200279", lost=150), angles(250, 30)])
    pieces = run_loop(reader, plan)
    assert [(p.shape[0], lost) for p, lost in pieces] == [(100, 0), (30, 150)]
    assert reader.calls == ["start", "restart", "close"]


def test_an_overrun_of_unknown_size_is_estimated_from_the_rate_and_the_time_down() -> None:
    plan = plan_task(ENCODER, context())
    # 100 frames per 0.1 s read: 1000 frames/s; the overrun and restart take 2 reads' time,
    # and the first read after it is 0.3 s after the last good one: 300 frames, 100 of them read.
    reader = FakeReader(
        [angles(0, 100), angles(100, 100), OverrunError("-200279"), angles(400, 100)]
    )
    pieces = run_loop(reader, plan)
    assert [lost for _, lost in pieces] == [0, 0, 100]


def test_the_counter_column_becomes_a_revolution_pulse_across_reads() -> None:
    options = DaqmxOptions(
        physical_channels="Dev1/ai0",
        clock="internal",
        counter="Dev1/ctr0",
        counter_terminal="/Dev1/PFI1",
    )
    plan = plan_task(options, context(fs=1000.0))
    first = np.array([[0.1, 0], [0.2, 0], [0.3, 1]])
    second = np.array([[0.4, 1], [0.5, 2], [0.6, 2]])
    pieces = run_loop(FakeReader([first, second]), plan)
    pulse = np.concatenate([p[:, 1] for p, _ in pieces])
    assert pulse.tolist() == [0, 0, 1, 0, 1, 0]
    assert np.concatenate([p[:, 0] for p, _ in pieces]).tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]


def blocks_from(
    script: list[Step], options: DaqmxOptions, **framing: float
) -> Iterator[RevolutionBlock]:
    """The source's blocks; after the script the fake stands still (stop: max_revolutions)."""
    ctx = context(**framing)
    plan = plan_task(options, ctx)
    reader = FakeReader(script, end_with_failure=False)
    return live_source(plan, lambda _: reader, options, ctx).blocks()


def test_encoder_clocked_revolutions_are_exact_and_an_overrun_becomes_a_gap() -> None:
    # The index pulse restarts the task at angle 0: the samples after it start a revolution.
    script: list[Step] = [
        angles(0, 3 * SPR),
        OverrunError("-200279", lost=SPR + SPR // 2),
        angles(0, 2 * SPR),
    ]
    got = list(blocks_from(script, dataclasses.replace(ENCODER, max_revolutions=5)))
    rows = np.concatenate([b.samples for b in got if len(b)])
    assert rows.shape == (5, SPR)
    np.testing.assert_array_equal(rows[0], np.arange(SPR))  # no resampling: one sample a pulse
    assert [b.lost_before for b in got] == [0, 2]  # 1.5 revolutions lost: 2 numbers given up
    assert all(b.speed_rpm is None for b in got)


def test_a_counter_tacho_cuts_resampled_revolutions_with_their_speed() -> None:
    fs, revolution = 10_000.0, 200  # 50 rev/s (about 3 input samples an output one)
    n = np.arange(150 * revolution)  # 3 s: the pulse level is settled over the first 2 s
    vibration = np.sin(2 * np.pi * 10 * n / revolution)
    counts = np.floor((n + 0.5) / revolution)  # one pulse at the start of each revolution
    frames = np.stack([vibration, counts], axis=1)
    options = DaqmxOptions(
        physical_channels="Dev1/ai0",
        clock="internal",
        counter="Dev1/ctr0",
        counter_terminal="/Dev1/PFI1",
    )
    script: list[Step] = [frames[i : i + 700] for i in range(0, frames.shape[0], 700)]
    got = list(blocks_from(script, dataclasses.replace(options, max_revolutions=50), fs=fs))
    speeds = np.concatenate([np.asarray(b.speed_rpm) for b in got])
    rows = np.concatenate([b.samples for b in got])
    assert rows.shape == (50, SPR)
    np.testing.assert_allclose(speeds, 3000.0, rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(np.mean(rows**2, axis=1)), np.sqrt(0.5), rtol=1e-3)


def test_a_driver_failure_fails_the_source() -> None:
    script: list[Step] = [angles(0, SPR), RuntimeError("DAQmx error -50103: resource reserved")]
    with pytest.raises(SourceError, match="resource reserved"):
        list(blocks_from(script, ENCODER))


def test_without_the_driver_the_source_fails_to_start_and_says_why() -> None:
    config = SourceConfig(
        "nidaqmx",
        {"type": "nidaqmx", "physical_channels": "Dev1/ai0", "clock": "internal"},
        "agent.yaml",
    )
    try:
        source = build_source(config, FramingConfig(samples_per_rev=SPR, fs=1e4, rpm=600.0))
    except ConfigError as exc:  # the nidaqmx package itself is not installed
        assert "pip install 'gearwatch[nidaqmx]'" in str(exc)
        return
    with pytest.raises(SourceError, match="cannot start"):
        next(iter(source.blocks()))

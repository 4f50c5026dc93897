"""The operating load on the live sources: a load channel cut with the vibration, through the ring.

`LiveSource` cuts ``load_channel`` with a cutter of its own fed the same tacho,
so every revolution's load is the mean of the load channel over exactly that
revolution; after a loss both restart together. The sound card through a real
PortAudio stream (JACK's dummy backend, `tests.agent.test_soundcard`), with the
load played on a third input; the NI-DAQmx task with one more physical channel,
read through our `DaqReader` interface (no driver here).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.acquisition import LiveSource
from gearwatch.agent.channels import VibrationChannel
from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.daqmx import AnalogChannel, DaqmxOptions, plan_task
from gearwatch.agent.sources import RevolutionBlock, build_source
from gearwatch.agent.stream_framing import AngularCutter, EdgeCutter, TachoEdges
from tests.agent.test_acquisition import device
from tests.agent.test_daqmx import ENCODER, Step, blocks_from, context
from tests.agent.test_soundcard import (
    ATTEMPTS,
    FS,
    LOAD_MEAN,
    LOAD_SWING,
    PLAYED,
    REVOLUTION,
    SPR,
    jack_server,
    record,
)

__all__ = ["jack_server"]  # the fixture, imported to be found

SEEDS = (0, 1, 2)
TACHO_FS = 10_000.0
LOAD_TOLERANCE = 1e-3  # the sound card's: a 0.2 swing over 20 revolutions
TACHO_LOAD_TOLERANCE = 0.05
"""Of a ±20 swing over 7 to 15 revolutions (up to 18 a revolution): a revolution's mean is
of its 256 resampled points, not of its ~1000 samples, a fraction of a sample apart (the
slope times that: ~0.03). A load one revolution off would be hundreds of times further."""


def chunked(frames: np.ndarray, rng: np.random.Generator) -> list[tuple[np.ndarray, int]]:
    """The frames in chunks of random sizes, as a device's callback delivers them."""
    cuts = np.cumsum(rng.integers(1, 3000, size=frames.shape[0] // 500))
    cuts = cuts[cuts < frames.shape[0]]
    return [(piece, 0) for piece in np.split(frames, cuts)]


@pytest.mark.parametrize("seed", SEEDS)
def test_each_revolution_carries_the_mean_of_the_load_over_that_revolution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    revolution = int(rng.integers(800, 1200))  # samples a revolution at TACHO_FS
    count, lead = 40, int(rng.integers(10, revolution))
    n = np.arange(lead + count * revolution)
    k = n - lead  # samples since the first pulse
    pulse = ((k >= 0) & (k % revolution < revolution // 10)).astype(float)
    period = revolution * float(rng.uniform(7, 15))  # the load swings over several revolutions
    load = 100.0 + 20.0 * np.sin(2 * np.pi * k / period + rng.uniform(0, 2 * np.pi))
    vibration = np.sin(2 * np.pi * 12 * k / revolution)
    frames = np.stack([vibration, pulse, load], axis=1)
    source = LiveSource(
        "test-device",
        device(chunked(frames, rng)),
        samples_per_rev=256,
        channels=(VibrationChannel("", 0),),
        tacho_channel=1,
        new_cutter=lambda: EdgeCutter(
            256, fs=TACHO_FS, edges=TachoEdges(fs=TACHO_FS, level=0.5), measured=True
        ),
        revolution_frames=revolution,
        fs=TACHO_FS,
        load_channel=2,
    )
    got = [b for b in source.blocks() if len(b)]
    loads = np.array([x for b in got for x in b.loads()], dtype=float)
    starts = lead + revolution * np.arange(count - 1)  # the revolutions between the pulses
    expected = np.array([load[s : s + revolution].mean() for s in starts])
    print(f"seed {seed}: worst load error {np.abs(loads - expected).max():.2e}")
    assert loads.shape == expected.shape
    np.testing.assert_allclose(loads, expected, atol=TACHO_LOAD_TOLERANCE)
    assert sum(len(b) for b in got) == count - 1


def numbered(first: int, count: int, offset: int = 0) -> np.ndarray:
    """Revolutions of 64 samples each holding its revolution's number; the load is 10·n + 7."""
    values = np.repeat(np.arange(first, first + count, dtype=np.float64), 64)[offset:]
    return np.stack([values, -values, 10 * values + 7], axis=1)


@pytest.mark.parametrize("seed", SEEDS)
def test_after_a_loss_the_loads_stay_with_their_revolutions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    chunks: list[tuple[np.ndarray, int]] = []
    first, expected_lost = 0, []
    for _ in range(4):
        count = int(rng.integers(2, 6))
        offset = int(rng.integers(0, 64))  # the hole may end inside a revolution
        lost = int(rng.integers(1, 200))
        chunks.append((numbered(first, count, offset), lost if chunks else 0))
        expected_lost.append(max(1, -(-lost // 64)) if len(chunks) > 1 else 0)
        first += count + 5
    source = LiveSource(
        "test-device",
        device(chunks),
        samples_per_rev=64,
        channels=(VibrationChannel("", 0), VibrationChannel("minus", 1)),
        tacho_channel=None,
        new_cutter=lambda: AngularCutter(64),
        revolution_frames=64,
        load_channel=2,
    )
    got = [b for b in source.blocks()]
    rows = np.concatenate([b.samples for b in got])
    loads = np.array([x for b in got for x in b.loads()], dtype=float)
    assert loads.shape == (rows.shape[0],) and rows.shape[0] > 0
    # each revolution's load is the mean of the load samples of the same instants
    np.testing.assert_allclose(loads, 10 * rows.mean(axis=1) + 7, rtol=0, atol=1e-9)
    assert [b.lost_before for b in got if b.lost_before] == expected_lost[1:]


def test_max_revolutions_keeps_the_loads_of_the_revolutions_sent() -> None:
    source = LiveSource(
        "test-device",
        device([(numbered(0, 10), 0)]),
        samples_per_rev=64,
        channels=(VibrationChannel("", 0),),
        tacho_channel=None,
        new_cutter=lambda: AngularCutter(64),
        revolution_frames=64,
        load_channel=2,
        max_revolutions=4,
    )
    assert [x for b in source.blocks() for x in b.loads()] == [7.0, 17.0, 27.0, 37.0]


def soundcard(**options: Any) -> None:
    config = SourceConfig("soundcard", {"type": "soundcard", **options}, "agent.yaml")
    build_source(config, FramingConfig(samples_per_rev=SPR, fs=FS, rpm=600.0))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"channels": 3, "tacho_channel": 1, "load_channel": 1}, "tacho"),
        ({"channels": 3, "channel": 2, "load_channel": 2}, "vibration"),
        ({"channels": 3, "channel": [0, 1], "load_channel": 1}, "vibration"),
        ({"channels": 2, "load_channel": 2}, r"a channel below channels \(2\)"),
        ({"channels": 2, "load_channel": -1}, "an integer >= 0"),
    ],
)
def test_a_soundcard_load_channel_that_clashes_is_refused_with_the_key_named(
    options: dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError, match=rf"source\.load_channel: expected .*{message}"):
        soundcard(**options)


@pytest.mark.parametrize(
    ("load", "message"),
    [
        ("Dev1/ai1", "another input than the vibration's"),
        ("  ", "a physical channel"),
        ("/Dev1/PFI0", "another input than the tacho's or clock's"),
    ],
)
def test_a_daqmx_load_channel_that_clashes_is_refused_with_the_key_named(
    load: str, message: str
) -> None:
    options = {
        "type": "nidaqmx",
        "physical_channels": ["Dev1/ai0", "Dev1/ai1"],
        "clock": "encoder",
        "clock_terminal": "/Dev1/PFI0",
        "max_rate": 25_600.0,
        "load_channel": load,
    }
    with pytest.raises(ConfigError, match=rf"source\.load_channel: expected {message}"):
        build_source(SourceConfig("nidaqmx", options, "agent.yaml"), FramingConfig(64))


def test_the_daqmx_load_is_one_more_physical_channel_a_plain_voltage() -> None:
    options = dataclasses.replace(ENCODER, load_channel="Dev1/ai3", load_range=2.5)
    plan = plan_task(options, context())
    assert [c.physical for c in plan.channels] == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai3"]
    assert plan.channels[2] == AnalogChannel("Dev1/ai3", 2.5, None, 0.0, "dc", "pseudo_diff")
    assert plan.load_column == 2
    assert plan_task(ENCODER, context()).load_column is None


def test_daqmx_loads_come_from_their_column_with_a_counter_tacho_after_it() -> None:
    fs, revolution = 10_000.0, 200
    n = np.arange(150 * revolution)
    counts = np.floor((n + 0.5) / revolution)
    load = 3.0 + counts  # a step each revolution: the revolution's mean is its number + 3
    frames = np.stack([np.sin(2 * np.pi * 10 * n / revolution), load, counts], axis=1)
    options = DaqmxOptions(
        physical_channels="Dev1/ai0",
        clock="internal",
        counter="Dev1/ctr0",
        counter_terminal="/Dev1/PFI1",
        load_channel="Dev1/ai1",
        max_revolutions=50,
    )
    script: list[Step] = [frames[i : i + 700] for i in range(0, frames.shape[0], 700)]
    got = list(blocks_from(script, options, fs=fs))
    loads = np.array([x for b in got for x in b.loads()], dtype=float)
    assert loads.shape == (50,)
    # revolutions between pulses: each holds one load level, but the band-limited
    # resampler rings at the steps at its ends, so the mean is within 1 % of a step
    np.testing.assert_allclose(np.diff(loads), 1.0, atol=0.01)


def test_the_soundcard_sends_the_load_played_on_a_third_input(jack_server: str) -> None:
    import sounddevice

    device_index = next(
        i for i, d in enumerate(sounddevice.query_devices()) if d["max_input_channels"] >= 3
    )
    for _ in range(ATTEMPTS):
        got = record(jack_server, device_index, channels=3, load_channel=2)
        if got and not sum(b.lost_before for b in got):
            break
    else:
        pytest.fail(f"an overrun or no samples in each of {ATTEMPTS} attempts: machine too busy?")
    blocks: list[RevolutionBlock] = [b for b in got if len(b)]
    loads = np.array([x for b in blocks for x in b.loads()], dtype=float)
    n = np.arange(PLAYED * REVOLUTION)
    played = LOAD_MEAN + LOAD_SWING * np.sin(2 * np.pi * n / (PLAYED * REVOLUTION))
    expected = played.reshape(PLAYED, REVOLUTION).mean(axis=1)[: PLAYED - 1]
    print(f"sound card: worst load error {np.abs(loads - expected).max():.2e}")
    assert loads.shape == (PLAYED - 1,)
    np.testing.assert_allclose(loads, expected, atol=LOAD_TOLERANCE)

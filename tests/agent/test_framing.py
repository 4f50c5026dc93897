from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.framing import (
    HALF_WIDTH,
    Framing,
    Revolutions,
    cut_by_tacho,
    cut_revolutions,
    frame_recording,
    revolution_half_width,
)
from gearwatch.agent.recordings import Recording, load_recording

DATA = Path(__file__).resolve().parents[1] / "data"
START = HALF_WIDTH - 1
"""Input position of the first constant-speed revolution (first fully supported sample)."""


def _order_energy_ratio(block: np.ndarray, order: int) -> np.ndarray:
    """Share of each row's energy in one order (FFT bin), excluding DC."""
    power = np.abs(np.fft.rfft(block, axis=1)) ** 2
    ratio: np.ndarray = power[:, order] / power[:, 1:].sum(axis=1)
    return ratio


# --- Framing ------------------------------------------------------------------------------


def test_framing_defaults_are_angular() -> None:
    framing = Framing()
    assert framing.samples_per_rev == 1200
    assert framing.angular
    assert not Framing(fs=20_000.0, rpm=1000.0).angular
    # rpm alone takes the rate from the recording; fs alone suits a tacho recording.
    assert not Framing(rpm=1000.0).angular
    assert not Framing(fs=20_000.0).angular


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"samples_per_rev": 7}, "samples_per_rev must be an integer ≥ 8; got 7"),
        ({"samples_per_rev": 1200.0}, "samples_per_rev must be an integer"),
        ({"samples_per_rev": True}, "samples_per_rev must be an integer"),
        ({"fs": 0.0, "rpm": 1000.0}, "fs must be a positive finite number; got 0.0"),
        ({"fs": -1.0, "rpm": 1000.0}, "fs must be a positive"),
        ({"fs": 20_000.0, "rpm": math.inf}, "rpm must be a positive finite number; got inf"),
        ({"fs": math.nan, "rpm": 1000.0}, "fs must be a positive"),
        ({"fs": "20000", "rpm": 1000.0}, "fs must be a positive"),
    ],
)
def test_framing_rejects_bad_values(options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Framing(**options)


# --- angular ------------------------------------------------------------------------------


def test_angular_cut_reshapes_and_counts_the_remainder() -> None:
    samples = np.arange(1000.0)
    revs = cut_revolutions(samples, Framing(samples_per_rev=64))
    assert isinstance(revs, Revolutions)
    assert revs.block.shape == (15, 64)
    assert len(revs) == 15
    assert revs.dropped_samples == 1000 - 15 * 64
    np.testing.assert_array_equal(revs.block.ravel(), samples[: 15 * 64])
    assert not np.shares_memory(revs.block, samples)


# --- constant speed -----------------------------------------------------------------------


def test_constant_speed_whole_samples_per_rev_gives_a_phase_continuous_order() -> None:
    # 1000 rpm at 20 kHz is exactly 1200 samples per revolution: a 20th-order sine
    # framed at 1200 samples/rev is 20 cycles per row, and the rows join without a jump.
    fs, rpm, spr = 20_000.0, 1000.0, 1200
    n = np.arange(6000)
    samples = np.sin(2 * np.pi * 20 * n / 1200 + 0.4)
    revs = cut_revolutions(samples, Framing(samples_per_rev=spr, fs=fs, rpm=rpm))
    assert revs.block.shape == (4, spr)  # a 5th would need the kernel past the last sample
    assert revs.dropped_samples == 6000 - 4 * 1200
    m = np.arange(4 * spr)
    expected = np.sin(2 * np.pi * 20 * (START + m) / 1200 + 0.4)
    np.testing.assert_allclose(revs.block.ravel(), expected, atol=1e-3)
    assert np.all(_order_energy_ratio(revs.block, 20) > 0.999_999)


@pytest.mark.parametrize(
    ("fs", "rpm", "spr"),
    [(25_600.0, 1800.0, 1024), (48_000.0, 1796.0, 1200), (20_000.0, 1234.5, 512)],
    ids=["up-sampling 853.3 to 1024", "down-sampling 1603.6 to 1200", "down-sampling 972 to 512"],
)
def test_constant_speed_fractional_revolution_recovers_the_order(
    fs: float, rpm: float, spr: int
) -> None:
    rev_len = fs * 60.0 / rpm
    n = np.arange(int(12 * rev_len))
    samples = np.sin(2 * np.pi * 20 * n / rev_len) + 0.5 * np.cos(2 * np.pi * 7 * n / rev_len)
    revs = cut_revolutions(samples, Framing(samples_per_rev=spr, fs=fs, rpm=rpm))
    start = revolution_half_width(rev_len, spr) - 1  # START unless downsampling widens the kernel
    revolution = start / rev_len + np.arange(len(revs) * spr) / spr  # in revolutions
    expected = np.sin(2 * np.pi * 20 * revolution) + 0.5 * np.cos(2 * np.pi * 7 * revolution)
    assert len(revs) == 11
    np.testing.assert_allclose(revs.block.ravel(), expected, atol=1e-3)
    covered = math.ceil(start + len(revs) * rev_len) - start
    assert revs.dropped_samples == n.size - covered


def test_femto_record_gives_two_whole_revolutions() -> None:
    # 2560 samples at 25.6 kHz and 1800 rpm are exactly 3.0 revolutions of 853.3
    # samples, but the third cannot be computed: its last output sample sits at
    # input position 2559.17, past the last sample (2559), and band-limited
    # resampling needs HALF_WIDTH samples either side of every position. So two
    # revolutions come out and the 853 samples outside them are counted as dropped.
    recording = load_recording(DATA / "femto_bearing1_1_acc_00001.csv.gz", channel=4)
    assert recording.samples.size == 2560
    revs = frame_recording(recording, Framing(samples_per_rev=1024, fs=25_600.0, rpm=1800.0))
    assert revs.block.shape == (2, 1024)
    assert revs.dropped_samples == 2560 - (math.ceil(START + 2 * 25_600 * 60 / 1800) - START)
    assert revs.dropped_samples == 853
    assert np.all(np.isfinite(revs.block))


def test_cwru_excerpt_gives_one_revolution_at_48_khz() -> None:
    recording = load_recording(DATA / "cwru_normal_0_97_X097_DE_time_first2048.npy")
    revs = frame_recording(recording, Framing(samples_per_rev=1200, fs=48_000.0, rpm=1796.0))
    assert revs.block.shape == (1, 1200)
    assert revs.dropped_samples == 2048 - (math.ceil(START + 48_000 * 60 / 1796) - START)


@pytest.mark.parametrize(
    "framing",
    [Framing(samples_per_rev=1024, fs=25_600.0, rpm=1800.0), Framing(samples_per_rev=1024)],
    ids=["constant speed", "angular"],
)
def test_shorter_than_one_revolution_gives_none(framing: Framing) -> None:
    samples = np.random.default_rng(3).standard_normal(800)
    revs = cut_revolutions(samples, framing)
    assert revs.block.shape == (0, 1024)
    assert revs.dropped_samples == 800


def test_constant_speed_needs_rpm_and_fs() -> None:
    with pytest.raises(ValueError, match="has no rpm"):
        cut_revolutions(np.zeros(5000), Framing(fs=25_600.0))
    with pytest.raises(ValueError, match="needs the sampling rate"):
        cut_revolutions(np.zeros(5000), Framing(rpm=1800.0))


def test_non_finite_samples_are_rejected() -> None:
    samples = np.zeros(5000)
    samples[[10, 20]] = [np.nan, np.inf]
    with pytest.raises(ValueError, match="2 NaN or Inf values, the first at index 10"):
        cut_revolutions(samples, Framing(samples_per_rev=64))


# --- tacho --------------------------------------------------------------------------------


def _ramp_pulse(revolution: np.ndarray) -> np.ndarray:
    """A 0–5 V once-per-rev pulse whose rising ramp crosses 2.5 V at each whole revolution."""
    phase = (revolution + 0.5) % 1.0 - 0.5
    return np.where(phase < 0.25, 5.0 * np.clip((phase + 0.005) / 0.01, 0.0, 1.0), 0.0)


def _stepped_speed(spr: int) -> tuple[np.ndarray, np.ndarray]:
    """Angle (in revolutions) per sample, speed constant within a revolution, ±3 % between."""
    lengths = 1200.0 * (1.0 + 0.03 * np.sin(0.7 * np.arange(14)))
    bounds = 400.3 + np.concatenate([[0.0], np.cumsum(lengths)])
    n = np.arange(int(bounds[-1]) - 300)
    k = np.searchsorted(bounds, n, side="right") - 1
    inside = np.clip(k, 0, lengths.size - 1)
    revolution = np.where(
        k < 0, (n - bounds[0]) / lengths[0], k + (n - bounds[inside]) / lengths[inside]
    )
    return revolution, bounds


def test_tacho_with_stepped_speed_recovers_fixed_orders_exactly() -> None:
    spr = 1200
    revolution, bounds = _stepped_speed(spr)
    samples = np.sin(2 * np.pi * 20 * revolution) + 0.5 * np.sin(2 * np.pi * 7 * revolution)
    revs = cut_by_tacho(samples, _ramp_pulse(revolution), fs=20_000.0, samples_per_rev=spr)
    j = np.arange(spr) / spr
    expected = np.sin(2 * np.pi * 20 * j) + 0.5 * np.sin(2 * np.pi * 7 * j)
    # Pulses at 400.3 + cumulative lengths; the last one too close to the end is unusable.
    inside = bounds[bounds < revolution.size - HALF_WIDTH]
    assert len(revs) == inside.size - 1
    np.testing.assert_allclose(revs.block, np.broadcast_to(expected, revs.block.shape), atol=2e-3)
    covered = math.ceil(inside[-1]) - math.ceil(inside[0])
    assert revs.dropped_samples == revolution.size - covered


def test_tacho_with_smoothly_varying_speed_keeps_the_order_that_constant_speed_smears() -> None:
    fs, spr = 20_000.0, 1200
    t = np.arange(40_000) / fs
    f0 = 1000.0 / 60.0  # 1000 rpm ± 2 % at 0.3 Hz
    revolution = f0 * t + 0.02 * f0 / (2 * np.pi * 0.3) * (1 - np.cos(2 * np.pi * 0.3 * t)) - 0.37
    samples = np.sin(2 * np.pi * 20 * revolution)
    tacho = np.sin(2 * np.pi * revolution)  # rising zero crossing once per revolution
    revs = cut_by_tacho(samples, tacho, fs=fs, samples_per_rev=spr)
    assert len(revs) == 33
    assert np.all(_order_energy_ratio(revs.block, 20) > 0.999)
    nominal = cut_revolutions(samples, Framing(samples_per_rev=spr, fs=fs, rpm=1000.0))
    assert np.min(_order_energy_ratio(nominal.block, 20)) < 0.9


def test_tacho_edge_noise_does_not_fire_twice() -> None:
    # A slow edge with noise crosses the level several times; the re-arm
    # hysteresis counts one pulse per revolution.
    rng = np.random.default_rng(4)
    revolution = np.arange(12_000) / 1000.0 + 0.3
    phase = revolution % 1.0
    tacho = np.clip((phase - 0.2) / 0.05, 0.0, 1.0) * (phase < 0.6) + 0.03 * rng.standard_normal(
        phase.size
    )
    crossings = np.count_nonzero((tacho[:-1] < 0.5) & (tacho[1:] >= 0.5))
    assert crossings > 12  # the naive count is wrong
    revs = cut_by_tacho(np.zeros(phase.size), tacho, fs=10_000.0, samples_per_rev=1000)
    assert len(revs) == 11  # 12 pulses, 11 revolutions between them


def test_tacho_with_fewer_than_two_pulses_is_an_error() -> None:
    revolution = np.arange(3000) / 2000.0 + 0.2  # one pulse, at revolution 1.0
    with pytest.raises(ValueError, match=r"found 1 rising edge\(s\).*0.3 s at fs = 10000 Hz"):
        cut_by_tacho(np.zeros(3000), _ramp_pulse(revolution), fs=10_000.0, samples_per_rev=64)
    with pytest.raises(ValueError, match=r"percentiles are both 1, .*pass level="):
        cut_by_tacho(np.zeros(3000), np.ones(3000), fs=10_000.0, samples_per_rev=64)


def test_tacho_inputs_are_validated() -> None:
    with pytest.raises(ValueError, match="tacho has 10 samples but samples has 20"):
        cut_by_tacho(np.zeros(20), np.zeros(10), fs=1.0, samples_per_rev=8)
    with pytest.raises(ValueError, match="samples_per_rev must be"):
        cut_by_tacho(np.zeros(20), np.zeros(20), fs=1.0, samples_per_rev=4)
    with pytest.raises(ValueError, match="fs must be"):
        cut_by_tacho(np.zeros(20), np.zeros(20), fs=0.0, samples_per_rev=8)


def test_tacho_explicit_level_finds_narrow_pulses() -> None:
    # Pulses 2 % of a revolution wide: the 95th percentile is the baseline, so the
    # default level does not exist and the caller gives one.
    revolution = np.arange(8000) / 1000.0 + 0.5
    tacho = ((revolution % 1.0) < 0.02).astype(float)
    with pytest.raises(ValueError, match="pass level="):
        cut_by_tacho(np.zeros(8000), tacho, fs=1e4, samples_per_rev=64)
    revs = cut_by_tacho(np.zeros(8000), tacho, fs=1e4, samples_per_rev=64, level=0.5)
    assert len(revs) == 7  # pulses at revolutions 1 … 8


# --- frame_recording ----------------------------------------------------------------------


def test_frame_recording_prefers_the_tacho_and_takes_fs_from_the_file() -> None:
    revolution = np.arange(9000) / 1000.0 + 0.5
    samples = np.sin(2 * np.pi * 5 * revolution)
    recording = Recording(Path("x.wav"), samples, 10_000.0, _ramp_pulse(revolution))
    revs = frame_recording(recording, Framing(samples_per_rev=64, rpm=300.0))
    direct = cut_by_tacho(samples, _ramp_pulse(revolution), fs=10_000.0, samples_per_rev=64)
    np.testing.assert_array_equal(revs.block, direct.block)
    assert len(revs) == 8


def test_frame_recording_tacho_without_any_rate_is_an_error() -> None:
    revolution = np.arange(9000) / 1000.0 + 0.5
    recording = Recording(Path("x.csv"), np.zeros(9000), None, _ramp_pulse(revolution))
    with pytest.raises(ValueError, match=r"x.csv: tacho framing needs the sampling rate"):
        frame_recording(recording, Framing(samples_per_rev=64))
    assert len(frame_recording(recording, Framing(samples_per_rev=64, fs=1e4))) == 8


def test_frame_recording_uses_the_files_rate_for_constant_speed() -> None:
    samples = np.sin(2 * np.pi * 20 * np.arange(6000) / 1200)
    recording = Recording(Path("x.wav"), samples, 20_000.0)
    revs = frame_recording(recording, Framing(samples_per_rev=1200, rpm=1000.0))
    direct = cut_revolutions(samples, Framing(samples_per_rev=1200, fs=20_000.0, rpm=1000.0))
    np.testing.assert_array_equal(revs.block, direct.block)
    assert revs.dropped_samples == direct.dropped_samples


def test_frame_recording_explicit_fs_overrides_the_file() -> None:
    samples = np.sin(2 * np.pi * np.arange(6000) / 997)
    recording = Recording(Path("x.wav"), samples, 48_000.0)
    revs = frame_recording(recording, Framing(samples_per_rev=256, fs=20_000.0, rpm=1000.0))
    direct = cut_revolutions(samples, Framing(samples_per_rev=256, fs=20_000.0, rpm=1000.0))
    np.testing.assert_array_equal(revs.block, direct.block)


def test_frame_recording_angular_and_missing_rate() -> None:
    recording = Recording(Path("x.npy"), np.arange(100.0), 48_000.0)
    assert frame_recording(recording, Framing(samples_per_rev=8)).block.shape == (12, 8)
    no_rate = Recording(Path("x.npy"), np.arange(100.0))
    with pytest.raises(ValueError, match="needs the sampling rate"):
        frame_recording(no_rate, Framing(samples_per_rev=8, rpm=1000.0))

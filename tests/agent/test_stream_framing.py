"""Stream cutters: in pieces of any size they give the rows the whole-recording framing gives."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.framing import Framing, cut_by_tacho, cut_revolutions
from gearwatch.agent.stream_framing import (
    CALIBRATION_SECONDS,
    MAX_REVOLUTION_SECONDS,
    AngularCutter,
    Cut,
    EdgeCutter,
    SteadyEdges,
    StreamCutter,
    TachoEdges,
)

FS = 10_000.0


def in_pieces(
    cutter: StreamCutter,
    vibration: NDArray[np.float64],
    tacho: NDArray[np.float64] | None,
    sizes: list[int],
) -> Cut:
    """Push the signal in pieces of the given sizes (cycled), then finish."""
    cuts, start, k = [], 0, 0
    while start < vibration.size:
        end = start + sizes[k % len(sizes)]
        piece = None if tacho is None else tacho[start:end]
        cuts.append(cutter.push(vibration[start:end], piece))
        start, k = end, k + 1
    cuts.append(cutter.finish())
    rows = np.concatenate([c.rows for c in cuts])
    speeds = [c.speeds_rpm for c in cuts if c.speeds_rpm is not None]
    return Cut(rows, np.concatenate(speeds) if speeds else None)


def pulse_train(n: int, period: float, first: float, width: int = 40) -> NDArray[np.float64]:
    """A once-per-revolution pulse: high for ``width`` samples from each ``first + k·period``."""
    t = np.arange(n)
    phase = (t - first) % period
    return ((phase < width) & (t >= first)).astype(np.float64)


@pytest.mark.parametrize("sizes", [[1], [7, 1000, 3], [100_000]])
def test_angular_cutter_reshapes_across_pieces(sizes: list[int]) -> None:
    signal = np.arange(10 * 16 + 5, dtype=np.float64)
    cutter = AngularCutter(16)
    cut = in_pieces(cutter, signal, None, sizes)
    np.testing.assert_array_equal(cut.rows, signal[:160].reshape(10, 16))
    assert cutter.dropped_samples == 5


@pytest.mark.parametrize("sizes", [[1], [13, 977], [4096], [50_000]])
def test_steady_speed_cutter_equals_cutting_the_whole_recording(sizes: list[int]) -> None:
    rng = np.random.default_rng(1)
    signal = np.sin(np.arange(20_000) * 0.07) + 0.1 * rng.standard_normal(20_000)
    whole = cut_revolutions(signal, Framing(samples_per_rev=256, fs=FS, rpm=1234.0))
    cutter = EdgeCutter(
        256, fs=FS, edges=SteadyEdges(fs=FS, rpm=1234.0, samples_per_rev=256), measured=False
    )
    cut = in_pieces(cutter, signal, None, sizes)
    assert cut.rows.shape == whole.block.shape and len(whole) == 41
    np.testing.assert_allclose(cut.rows, whole.block, rtol=0, atol=1e-12)
    assert cut.speeds_rpm is None


@pytest.mark.parametrize("sizes", [[1], [31, 2000], [65_536]])
def test_tacho_cutter_equals_cut_by_tacho_and_measures_each_speed(sizes: list[int]) -> None:
    n = 15_000  # shorter than the calibration window: both take the level from all of it
    lengths = np.repeat([480.0, 505.5, 530.25], 10)  # a speed that changes
    edges = 100.0 + np.concatenate([[0.0], np.cumsum(lengths)])
    edges = edges[edges < n - 50]
    t = np.arange(n)
    tacho = np.zeros(n)
    for e in edges:
        tacho[(t >= e) & (t < e + 40)] = 1.0
    vibration = np.sin(2 * np.pi * t / 37.0)
    whole = cut_by_tacho(vibration, tacho, fs=FS, samples_per_rev=128)
    cutter = EdgeCutter(128, fs=FS, edges=TachoEdges(fs=FS), measured=True)
    cut = in_pieces(cutter, vibration, tacho, sizes)
    assert len(cut) == len(whole) == len(edges) - 1
    np.testing.assert_allclose(cut.rows, whole.block, rtol=0, atol=1e-12)
    assert cut.speeds_rpm is not None
    measured = 60.0 * FS / np.diff(np.ceil(edges))  # edges of a 0/1 pulse land on whole samples
    np.testing.assert_allclose(cut.speeds_rpm, measured, rtol=1e-9)


def test_a_long_tacho_stream_is_cut_with_bounded_memory_and_a_fixed_level() -> None:
    n, period = 200_000, 400.0  # 20 s, 1500 rpm
    tacho = 5.0 * pulse_train(n, period, first=50.5)
    vibration = np.cos(np.arange(n) * 0.3)
    cutter = EdgeCutter(64, fs=FS, edges=TachoEdges(fs=FS, level=2.5), measured=True)
    counts = [
        len(cutter.push(vibration[i : i + 1000], tacho[i : i + 1000])) for i in range(0, n, 1000)
    ]
    total = sum(counts) + len(cutter.finish())
    # as many as cutting the whole recording: all between the edges but the first, whose
    # kernel (100 samples either side at 400 → 64) would reach before the first sample
    whole = cut_by_tacho(vibration, tacho, fs=FS, samples_per_rev=64, level=2.5)
    assert total == len(whole) == len(np.arange(51, n, period)) - 2
    assert cutter._buffer.size < 3 * period
    assert cutter.dropped_samples <= whole.dropped_samples < 3 * period


def test_a_stopped_machine_is_passed_over_and_the_next_pulses_are_used() -> None:
    window = int(CALIBRATION_SECONDS * FS)
    stopped = 8 * window  # longer than MAX_REVOLUTION_SECONDS: no revolution spans it
    assert stopped > MAX_REVOLUTION_SECONDS * FS
    running = pulse_train(40_000, 500.0, first=10.0)
    tacho = np.concatenate([np.zeros(stopped), running])
    vibration = np.sin(np.arange(tacho.size) * 0.2)
    cutter = EdgeCutter(64, fs=FS, edges=TachoEdges(fs=FS), measured=True)
    cut = in_pieces(cutter, vibration, tacho, [5000])
    assert len(cut) == 40_000 // 500 - 1
    np.testing.assert_allclose(cut.speeds_rpm, 60.0 * FS / 500.0)  # type: ignore[arg-type]

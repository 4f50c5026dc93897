from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gearwatch.agent.resampling import full_support, resample_at

N = 4000
INSIDE = np.arange(100, N - 100, dtype=np.float64)
"""Evaluation points far from the ends, where the kernel has full support."""


def _tone(frequency: float, phase: float = 0.3) -> np.ndarray:
    tone: np.ndarray = np.cos(2 * np.pi * frequency * np.arange(N) + phase)
    return tone


def _amplitude(values: np.ndarray) -> float:
    return float(np.sqrt(2.0 * np.mean(values**2)))


def test_sine_below_cutoff_reproduced_at_fractional_positions() -> None:
    rng = np.random.default_rng(1)
    positions = rng.uniform(50, N - 50, size=2000)
    for frequency, cutoff in ((0.01, 0.5), (0.05, 0.45), (0.08, 0.3)):
        expected = np.cos(2 * np.pi * frequency * positions + 0.3)
        got = resample_at(_tone(frequency), positions, cutoff=cutoff)
        assert np.max(np.abs(got - expected)) < 1e-3


def test_tone_above_cutoff_attenuated_by_40_db() -> None:
    for offset in (0.0, 0.25, 0.5, 0.77):
        got = resample_at(_tone(0.35), INSIDE + offset, cutoff=0.2)
        assert 20 * np.log10(_amplitude(got)) < -40.0


def test_high_tone_amplitude_does_not_depend_on_offset() -> None:
    # The reason linear interpolation is forbidden: at 0.3 cycles/sample it keeps
    # the full amplitude at integer positions but loses 41 % of it halfway between
    # samples, so a revolution whose samples fall mid-way is low-passed more than
    # one whose samples fall on the grid. The windowed sinc is the same at every offset.
    x = _tone(0.3)
    offsets = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9)
    sinc = [_amplitude(resample_at(x, INSIDE + o, cutoff=0.5)) for o in offsets]
    linear = [_amplitude(np.interp(INSIDE + o, np.arange(N), x)) for o in offsets]
    assert max(sinc) - min(sinc) < 1e-3
    assert min(sinc) > 0.999
    assert max(linear) - min(linear) > 0.3
    assert min(linear) == pytest.approx(np.cos(np.pi * 0.3), abs=1e-3)


def test_integer_positions_at_full_band_return_the_samples() -> None:
    x = np.random.default_rng(2).standard_normal(200)
    positions = np.arange(20, 180, dtype=np.float64)
    np.testing.assert_allclose(resample_at(x, positions, cutoff=0.5), x[20:180], atol=1e-12)


def test_output_keeps_the_shape_of_positions_and_works_in_chunks() -> None:
    x = _tone(0.02)
    positions = np.linspace(100.0, N - 100.0, 300_000).reshape(600, 500)
    got = resample_at(x, positions, cutoff=0.5, half_width=8)
    assert got.shape == (600, 500)
    expected = np.cos(2 * np.pi * 0.02 * positions + 0.3)
    assert np.max(np.abs(got - expected)) < 1e-3


def test_positions_at_the_ends_are_allowed_and_full_support_says_where_exact() -> None:
    x = _tone(0.02)
    lo, hi = full_support(N)
    assert (lo, hi) == (15, N - 16)
    ends = resample_at(x, np.array([0.0, N - 1.0]), cutoff=0.5)
    assert ends.shape == (2,)
    exact = resample_at(x, np.array([lo, hi - 0.01]), cutoff=0.45)
    np.testing.assert_allclose(
        exact, np.cos(2 * np.pi * 0.02 * np.array([lo, hi - 0.01]) + 0.3), atol=1e-3
    )


@pytest.mark.parametrize("bad", [-0.5, N - 0.5, np.nan, np.inf])
def test_positions_outside_the_signal_are_rejected(bad: float) -> None:
    with pytest.raises(ValueError, match=r"within \[0, 3999\].*index 1"):
        resample_at(_tone(0.1), np.array([10.0, bad]), cutoff=0.5)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"cutoff": 0.0}, "cutoff must be in"),
        ({"cutoff": 0.6}, "cutoff must be in"),
        ({"cutoff": 0.4, "half_width": 0}, "half_width must be an integer"),
        ({"cutoff": 0.4, "beta": -1.0}, "beta must be"),
    ],
)
def test_kernel_options_are_validated(options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        resample_at(_tone(0.1), np.array([10.0]), **options)


def test_x_must_be_one_dimensional() -> None:
    with pytest.raises(ValueError, match="non-empty 1-D"):
        resample_at(np.zeros((10, 2)), np.array([1.0]), cutoff=0.5)
    with pytest.raises(ValueError, match="non-empty 1-D"):
        resample_at(np.zeros(0), np.array([]), cutoff=0.5)

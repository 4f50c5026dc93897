"""The mesh order estimated from a TSA, on combs with known answers, swept over seeds."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.gear import SynchronousAverager
from gearwatch.plugins.gear.mesh_estimate import estimate_mesh_order

P = 1200
N = np.arange(P)
SEEDS = range(8)


def _tone(order: int, amplitude: float, phase: float = 0.0) -> NDArray[np.float64]:
    return amplitude * np.cos(2 * np.pi * order * N / P + phase)


def _comb(z: int, amplitudes: tuple[float, ...], rng: np.random.Generator) -> NDArray[np.float64]:
    return sum(
        (_tone(m * z, a, rng.uniform(0, 2 * np.pi)) for m, a in enumerate(amplitudes, start=1)),
        start=np.zeros(P),
    )


def _noise(rng: np.random.Generator, sigma: float = 0.02) -> NDArray[np.float64]:
    return sigma * rng.standard_normal(P)


def _shaft(rng: np.random.Generator) -> NDArray[np.float64]:
    """Strong shaft orders 1..5 (run-out, misalignment): never a mesh."""
    return sum((_tone(k, 2.0 / k, rng.uniform(0, 6.3)) for k in range(1, 6)), start=np.zeros(P))


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("z", [13, 20, 32, 47, 71])
def test_a_comb_with_decaying_harmonics_gives_its_fundamental(z: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    tsa = _shaft(rng) + _comb(z, (1.0, 0.5, 0.3), rng) + _noise(rng)
    estimate = estimate_mesh_order(tsa)
    assert estimate is not None and estimate.teeth == z
    assert estimate.harmonics[:2] == (z, 2 * z)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_weak_fundamental_under_strong_harmonics_is_still_found(seed: int) -> None:
    # z itself at the floor; 2z, 3z, 4z well above it (a TSA often looks so)
    rng = np.random.default_rng(seed)
    tsa = _comb(32, (0.0, 1.0, 0.8, 1.0), rng) + _noise(rng)
    estimate = estimate_mesh_order(tsa)
    assert estimate is not None and estimate.teeth == 32


@pytest.mark.parametrize("seed", SEEDS)
def test_sidebands_about_the_mesh_do_not_move_it(seed: int) -> None:
    rng = np.random.default_rng(seed)
    sidebands = sum(
        (_tone(m * 20 + s, 0.25, rng.uniform(0, 6.3)) for m in (1, 2) for s in (-2, -1, 1, 2)),
        start=np.zeros(P),
    )
    estimate = estimate_mesh_order(_comb(20, (1.0, 0.6), rng) + sidebands + _noise(rng))
    assert estimate is not None and estimate.teeth == 20


@pytest.mark.parametrize("seed", SEEDS)
def test_noise_and_shaft_orders_alone_have_no_mesh(seed: int) -> None:
    rng = np.random.default_rng(seed)
    assert estimate_mesh_order(_shaft(rng) + _noise(rng, 1.0)) is None


@pytest.mark.parametrize("seed", SEEDS)
def test_a_lone_tone_is_not_a_mesh(seed: int) -> None:
    rng = np.random.default_rng(seed)
    assert estimate_mesh_order(_tone(37, 1.0) + _noise(rng)) is None


@pytest.mark.parametrize("seed", SEEDS)
def test_two_equal_gears_are_ambiguous_and_a_dominant_one_wins(seed: int) -> None:
    rng = np.random.default_rng(seed)
    equal = _comb(23, (1.0, 0.5), rng) + _comb(29, (1.0, 0.5), rng) + _noise(rng)
    assert estimate_mesh_order(equal) is None
    dominant = _comb(23, (1.0, 0.5, 0.3), rng) + _comb(29, (0.05, 0.03), rng) + _noise(rng)
    estimate = estimate_mesh_order(dominant)
    assert estimate is not None and estimate.teeth == 23


@pytest.mark.parametrize("scale", [1e-6, 1e4])
def test_the_sensor_gain_changes_nothing(scale: float) -> None:
    rng = np.random.default_rng(0)
    tsa = _comb(20, (1.0, 0.5), rng) + _noise(rng)
    plain, scaled = estimate_mesh_order(tsa), estimate_mesh_order(tsa * scale)
    assert plain is not None and scaled is not None
    assert (scaled.teeth, scaled.harmonics) == (plain.teeth, plain.harmonics)
    assert scaled.score == pytest.approx(plain.score, rel=1e-9)
    assert scaled.floor == pytest.approx(plain.floor * scale, rel=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_simulated_gearbox_gives_its_pinion_teeth(seed: int) -> None:
    model = GearboxModel(spall_onset_day=None)
    revolutions = GearboxSimulator(model, seed=seed).revolutions(16, 1.0)
    averager = SynchronousAverager(window=16, samples_per_rev=model.samples_per_rev)
    estimate = estimate_mesh_order(averager.update(revolutions)[-1])
    assert estimate is not None and estimate.teeth == model.pinion_teeth


def test_a_revolution_too_short_is_refused() -> None:
    with pytest.raises(ValueError, match="at least"):
        estimate_mesh_order(np.zeros(20))

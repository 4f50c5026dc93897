"""The indicators computed together equal, bit for bit, each indicator's own function."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.gear import (
    central_moments,
    crest_factor,
    energy_ratio,
    fm0,
    fm4,
    gear_signals,
    kurtosis,
    m6a,
    m8a,
    rms,
    sideband_level_factor,
)
from gearwatch.plugins.gear.indicator_set import SET_INDICATORS, indicator_set


def _reference(tsa: NDArray[np.float64], teeth: int | None) -> dict[str, NDArray[np.float64]]:
    """Each indicator by its function in `gearwatch.plugins.gear`, one call each."""
    s = gear_signals(tsa, teeth=teeth, shaft_harmonics=10, sidebands=1)
    m2, m4 = central_moments(s.residual)
    out = {
        "fm4": fm4(s.difference),
        "m6a": m6a(s.difference),
        "m8a": m8a(s.difference),
        "tsa_rms": rms(s.tsa),
        "tsa_crest": crest_factor(s.tsa),
        "tsa_kurtosis": kurtosis(s.tsa),
        "residual_kurtosis": kurtosis(s.residual),
        "residual_m2": m2,
        "residual_m4": m4,
        "energy_ratio": energy_ratio(s.difference, s.regular),
    }
    if teeth is not None:
        out["fm0"] = fm0(s.tsa, mesh_orders=s.masks.mesh_orders, spectrum=s.spectrum)
        out["sideband_level"] = sideband_level_factor(s.tsa, teeth=teeth, spectrum=s.spectrum)
    return out


def _tsa_rows(seed: int, rows: int, day: float) -> NDArray[np.float64]:
    simulator = GearboxSimulator(GearboxModel(spall_onset_day=4.0), seed=seed)
    revs = simulator.revolutions(16 * rows, day)
    return revs.reshape(rows, 16, -1).mean(axis=1)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("teeth", [20, None])
def test_every_indicator_equals_its_function_bit_for_bit(seed: int, teeth: int | None) -> None:
    rng = np.random.default_rng(seed)
    rows = int(rng.integers(1, 5))
    tsa = _tsa_rows(seed, rows, day=float(rng.uniform(0.0, 12.0)))
    expected = _reference(tsa, teeth)
    s = gear_signals(tsa, teeth=teeth, shaft_harmonics=10, sidebands=1)
    got = indicator_set(s, set(expected), teeth=teeth)
    assert set(got) == set(expected)
    for name, values in expected.items():
        assert values.shape == (rows,)
        np.testing.assert_array_equal(got[name], values, err_msg=name)


@pytest.mark.parametrize("seed", range(4))
def test_each_subset_gives_the_same_values_as_the_whole_set(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tsa = _tsa_rows(seed, 2, day=8.0)
    s = gear_signals(tsa, teeth=20, shaft_harmonics=10, sidebands=1)
    whole = indicator_set(s, SET_INDICATORS, teeth=20)
    names = sorted(SET_INDICATORS)
    subset = set(rng.choice(names, size=int(rng.integers(1, len(names))), replace=False))
    got = indicator_set(s, subset, teeth=20)
    assert set(got) == subset
    for name in subset:
        np.testing.assert_array_equal(got[name], whole[name], err_msg=name)


def test_a_dead_signal_reads_zero_as_the_functions_do() -> None:
    s = gear_signals(np.full((1, 64), 3.0), teeth=5, shaft_harmonics=2, sidebands=1)
    got = indicator_set(s, SET_INDICATORS, teeth=5)
    assert all(float(v[0]) == 0.0 for v in got.values())


def test_unknown_names_and_mesh_indicators_without_teeth_are_refused() -> None:
    s = gear_signals(np.ones((1, 64)), teeth=None, shaft_harmonics=2)
    with pytest.raises(ValueError, match="unknown indicators \\['nb4'\\]"):
        indicator_set(s, {"fm4", "nb4"}, teeth=None)
    with pytest.raises(ValueError, match="need teeth"):
        indicator_set(s, {"fm0"}, teeth=None)

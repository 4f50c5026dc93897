"""The resampler's anti-alias filter holds at every ratio, downsampling by more than 4:1 too.

Stated response (`gearwatch.agent.framing.ALIAS_GUARD`): orders up to 0.74 of
the output Nyquist keep their amplitude within 0.1 %; orders from 1.25 times
it (whatever would fold back into that pass band) are at least 60 dB down.
Before the kernel's width followed the ratio, a 4:1 revolution lost 8 % of an
order at 0.6 of the new Nyquist and let one at 1.3 times it through at -30 dB;
10:1 lost 30 % and -12 dB.
"""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.agent.framing import Framing, cut_by_tacho, cut_revolutions
from gearwatch.agent.stream_framing import EdgeCutter, SteadyEdges

RATIOS = [1.5, 2.0, 3.3, 4.0, 4.7, 6.0, 10.0, 17.3, 40.0]
PASS_EDGE = 0.74
STOP_EDGE = 1.25
PASS_TOLERANCE = 1e-3
STOP_DB = -60.0


def order_amplitudes(rows: np.ndarray) -> np.ndarray:
    """Amplitude of each order (0 .. p/2) in each revolution."""
    return np.abs(np.fft.rfft(rows, axis=1)) / (rows.shape[1] / 2)


def tone(order: float, rev_len: float, revolutions: int) -> np.ndarray:
    n = np.arange(int(rev_len * revolutions))
    return np.cos(2 * np.pi * order * n / rev_len + 0.7)


def steady(signal: np.ndarray, spr: int, rev_len: float) -> np.ndarray:
    """Cut at constant speed: ``fs`` is ``rev_len`` samples a second at 60 rpm."""
    return cut_revolutions(signal, Framing(samples_per_rev=spr, fs=rev_len, rpm=60.0)).block


@pytest.mark.parametrize("ratio", RATIOS)
@pytest.mark.parametrize("seed", range(3))
def test_an_order_in_the_pass_band_keeps_its_amplitude(ratio: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    spr = int(rng.choice([64, 128, 200]))
    rev_len = ratio * spr * rng.uniform(0.995, 1.005)  # rarely a whole number of samples
    order = int(rng.integers(1, int(PASS_EDGE * spr / 2) + 1))
    rows = steady(tone(order, rev_len, 8), spr, rev_len)
    assert rows.shape[0] >= 4
    amplitude = order_amplitudes(rows)[:, order]
    assert np.max(np.abs(amplitude - 1.0)) < PASS_TOLERANCE, (spr, rev_len, order, amplitude)


@pytest.mark.parametrize("ratio", RATIOS)
@pytest.mark.parametrize("seed", range(3))
def test_an_order_above_the_new_nyquist_is_attenuated_not_folded_back(
    ratio: float, seed: int
) -> None:
    rng = np.random.default_rng(100 + seed)
    spr = int(rng.choice([64, 128, 200]))
    rev_len = ratio * spr * rng.uniform(0.995, 1.005)
    nyquist = spr / 2
    # above the stop edge, and below the input's own Nyquist (so it exists in the input)
    order = rng.uniform(STOP_EDGE * nyquist, min(3.0 * nyquist, 0.45 * rev_len))
    rows = steady(tone(order, rev_len, 8), spr, rev_len)
    assert rows.shape[0] >= 4
    loudest = float(order_amplitudes(rows).max())
    assert 20 * np.log10(loudest) < STOP_DB, (spr, rev_len, order, loudest)


@pytest.mark.parametrize("ratio", [4.0, 10.0, 40.0])
def test_a_tacho_cut_and_a_streamed_cut_filter_the_same_way(ratio: float) -> None:
    spr = 128
    rev_len = ratio * spr + 0.37
    keep, fold = int(0.6 * spr / 2), 1.4 * spr / 2  # 0.6 and 1.4 of the new Nyquist
    signal = tone(keep, rev_len, 10) + tone(fold, rev_len, 10)
    n = np.arange(signal.size)
    tacho = np.sin(2 * np.pi * n / rev_len)  # a rising zero crossing once a revolution
    by_tacho = cut_by_tacho(signal, tacho, fs=1000.0, samples_per_rev=spr).block
    cutter = EdgeCutter(
        spr,
        fs=rev_len,
        edges=SteadyEdges(fs=rev_len, rpm=60.0, samples_per_rev=spr),
        measured=False,
    )
    streamed = np.concatenate(
        [cutter.push(signal[i : i + 997], None).rows for i in range(0, n.size, 997)]
    )
    np.testing.assert_allclose(streamed, steady(signal, spr, rev_len), rtol=0, atol=1e-12)
    for rows in (by_tacho, streamed):
        assert rows.shape[0] >= 5
        spectrum = order_amplitudes(rows)
        assert np.max(np.abs(spectrum[:, keep] - 1.0)) < PASS_TOLERANCE
        others = np.delete(spectrum, keep, axis=1)
        assert 20 * np.log10(float(others.max())) < STOP_DB

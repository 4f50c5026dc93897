"""The cepstrum's float32 scoring agrees with the float64 cepstrum at the peaks it reads."""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.cepstrum import CepstrumDetector, _searched, real_cepstrum


def test_scores_match_the_float64_cepstrum_to_a_thousandth_of_their_size() -> None:
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=4)
    revs = sim.revolutions(12, 1.0).astype(np.float32).astype(np.float64)
    scores, extras = CepstrumDetector().score_block(revs)
    spr, window = revs.shape[1], 4 * revs.shape[1]
    windows = sliding_window_view(revs.ravel(), window)[::spr].astype(np.float64)
    cepstrum = real_cepstrum(windows)
    pinion = cepstrum[:, _searched(spr, window)].max(axis=1)
    wheel = cepstrum[:, _searched(spr * 21 / 20, window)].max(axis=1)
    assert np.isnan(scores[:3]).all()
    np.testing.assert_allclose(extras["pinion_peak"][3:], pinion, rtol=0, atol=1e-6)
    np.testing.assert_allclose(scores[3:], np.abs(pinion - wheel), rtol=1e-3, atol=1e-6)

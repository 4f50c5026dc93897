"""A growing spall over a whole life is never a missed pulse; a slip during a fault still is.

The simulated spall of `gearwatch.agent.simulator` grows from day 6 without
end (its impact 75 times its onset size by day 300) and wanders by up to three
samples a revolution: against a fixed healthy template its lag drifts by half
a sample and scatters by 0.3, which the encoder-slip check used to call
missed pulses (from day ~70 of ``gearwatch demo``). The blocks here are cut
at random sizes of 8 to 16 rows, as the server's batches are.
"""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel
from gearwatch.server.sensor_faults.encoder_slip import EncoderSlipTracker
from tests.server.test_encoder_slip import LEARN, SPR, Encoder, tracker

DEMO_REVOLUTIONS_PER_DAY = 50
"""``gearwatch demo`` simulates 50 revolutions a day."""


def screened(slips: EncoderSlipTracker, rows: np.ndarray, rng: np.random.Generator) -> list[int]:
    """Indices flagged when ``rows`` come in blocks of 8 to 16, as the server batches them."""
    found, start = [], 0
    while start < rows.shape[0]:
        stop = start + int(rng.integers(8, 17))
        found.append(slips.observe(rows[start:stop]))
        start = stop
    return np.flatnonzero(np.concatenate(found)).tolist()


@pytest.mark.parametrize("seed", range(10))
def test_a_growing_spall_over_three_hundred_days_is_never_a_slip(seed: int) -> None:
    encoder, slips = Encoder(GearboxModel(), seed=seed), tracker()
    slips.observe(encoder.revolutions(LEARN))
    assert slips.enabled
    rng = np.random.default_rng(seed)
    flags: dict[int, int] = {}
    for day in range(1, 301):
        found = screened(slips, encoder.revolutions(DEMO_REVOLUTIONS_PER_DAY, float(day)), rng)
        if found:
            flags[day] = len(found)
    assert flags == {}  # the bound: 0 flags in 15 000 revolutions, for every seed
    assert slips.offset == 0


def lived(seed: int, days: int) -> tuple[Encoder, EncoderSlipTracker]:
    """A tracker that has followed the spall from day 1 to ``days``."""
    encoder, slips = Encoder(GearboxModel(), seed=seed), tracker()
    slips.observe(encoder.revolutions(LEARN))
    rng = np.random.default_rng(seed + 100)
    for day in range(1, days + 1):
        assert screened(slips, encoder.revolutions(DEMO_REVOLUTIONS_PER_DAY, float(day)), rng) == []
    return encoder, slips


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize(("position", "expected"), [(100, 4), (1100, 5)], ids=["early", "late"])
def test_a_slip_during_a_moderate_fault_is_found_once(
    seed: int, position: int, expected: int
) -> None:
    encoder, slips = lived(seed, 20)
    rows = encoder.revolutions(40, 20.0, missed=3 * SPR + position)
    # decided when two of three revolutions keep it: one or two after the slip revolution
    assert screened(slips, rows, np.random.default_rng(seed)) == [expected]
    assert slips.offset == 1
    assert screened(slips, encoder.revolutions(100, 21.0), np.random.default_rng(seed)) == []


@pytest.mark.parametrize("seed", range(4))
def test_an_extra_pulse_late_in_a_severe_fault_is_found_once(seed: int) -> None:
    encoder, slips = lived(seed, 150)
    rows = encoder.revolutions(40, 150.0, extra=7 * SPR + 30)
    assert screened(slips, rows, np.random.default_rng(seed)) == [8]
    assert slips.offset == -1


@pytest.mark.parametrize("seed", range(3))
def test_a_faulty_life_gives_the_same_result_in_any_blocks(seed: int) -> None:
    encoder = Encoder(GearboxModel(), seed=seed)
    rows = np.vstack(
        [encoder.revolutions(LEARN)]
        + [encoder.revolutions(30, float(day)) for day in range(40, 80, 4)]
        + [encoder.revolutions(40, 80.0, missed=17 * SPR + 5)]
    )
    whole, pieces, ragged = tracker(), tracker(), tracker()
    at_once = np.flatnonzero(whole.observe(rows)).tolist()
    in_sevens = [pieces.observe(rows[i : i + 7]) for i in range(0, rows.shape[0], 7)]
    in_random = screened(ragged, rows, np.random.default_rng(seed))
    assert at_once == np.flatnonzero(np.concatenate(in_sevens)).tolist() == in_random
    assert at_once == [LEARN + 300 + 18]
    assert whole.save_state() == pieces.save_state() == ragged.save_state()

"""Missed and extra encoder pulses on a simulated gearbox: each found once, a healthy life never."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import StateError
from gearwatch.server.sensor_faults.encoder_slip import EncoderSlipTracker, _encode_complex, lags
from gearwatch.server.sensor_faults.slip_reference import EPOCH

SPR = 1200
LEARN = 50


class Encoder:
    """A simulated gearbox read through an encoder that can miss or add a pulse.

    Samples come out of one continuous stream cut into revolutions of ``SPR``, so a
    slip shifts everything after it, in this revolution and the next ones, as on a
    real encoder without an index channel.
    """

    def __init__(self, model: GearboxModel, seed: int = 0) -> None:
        self._sim = GearboxSimulator(model, seed=seed)
        self._buffer = np.empty(0)

    def revolutions(
        self, count: int, day: float = 1.0, *, missed: int | None = None, extra: int | None = None
    ) -> np.ndarray:
        """``count`` revolutions; ``missed``/``extra`` is a sample index into them."""
        need = count * SPR
        while self._buffer.shape[0] < need + SPR:
            more = self._sim.revolutions(max(count, 1), day).ravel()
            self._buffer = np.concatenate([self._buffer, more])
        if missed is not None:
            self._buffer = np.delete(self._buffer, missed)
        if extra is not None:
            self._buffer = np.insert(self._buffer, extra, self._buffer[extra])
        out, self._buffer = self._buffer[:need].reshape(count, SPR), self._buffer[need:]
        return out


def tracker() -> EncoderSlipTracker:
    return EncoderSlipTracker(learn_revolutions=LEARN, window=3, max_noise=0.1, min_calibration=10)


@pytest.fixture
def learned() -> tuple[Encoder, EncoderSlipTracker]:
    encoder, slips = Encoder(GearboxModel(), seed=1), tracker()
    assert not slips.observe(encoder.revolutions(LEARN)).any()
    assert slips.enabled and slips.noise is not None and slips.noise < 0.1
    return encoder, slips


def flagged(slips: EncoderSlipTracker, rows: np.ndarray, block: int = 16) -> list[int]:
    found = [slips.observe(rows[i : i + block]) for i in range(0, rows.shape[0], block)]
    return np.flatnonzero(np.concatenate(found)).tolist()


def test_a_healthy_life_with_a_growing_spall_is_never_a_slip(
    learned: tuple[Encoder, EncoderSlipTracker],
) -> None:
    encoder, slips = learned
    life = np.vstack([encoder.revolutions(100, day) for day in np.linspace(1.0, 12.0, 20)])
    assert flagged(slips, life) == []
    assert slips.offset == 0


@pytest.mark.parametrize(
    ("position", "expected"),
    [(0, 4), (100, 4), (500, 4), (700, 5), (1199, 5)],
    ids=["start", "early", "before-half", "after-half", "last-sample"],
)
def test_a_missed_pulse_flags_one_revolution(
    learned: tuple[Encoder, EncoderSlipTracker], position: int, expected: int
) -> None:
    encoder, slips = learned
    rows = encoder.revolutions(40, missed=3 * SPR + position)  # in revolution 3
    # a slip is decided when two of three revolutions keep it: one revolution after the slip
    # revolution when the pulse went missing in its first half, two after it otherwise
    assert flagged(slips, rows) == [expected]
    assert slips.offset == 1
    assert flagged(slips, encoder.revolutions(100, 4.0)) == []  # the new lag is kept


def test_an_extra_pulse_flags_one_revolution_the_other_way(
    learned: tuple[Encoder, EncoderSlipTracker],
) -> None:
    encoder, slips = learned
    assert flagged(slips, encoder.revolutions(20, extra=5 * SPR + 10)) == [6]  # kept by 5 and 6
    assert slips.offset == -1


def test_slips_add_up_across_blocks(learned: tuple[Encoder, EncoderSlipTracker]) -> None:
    encoder, slips = learned
    first = flagged(slips, encoder.revolutions(16, missed=2 * SPR + 50))
    second = flagged(slips, encoder.revolutions(16, missed=9 * SPR + 50))
    third = flagged(slips, encoder.revolutions(16, missed=9 * SPR + 50))
    assert (first, second, third) == ([3], [10], [10])  # each decided one revolution on
    assert slips.offset == 3


def test_a_signal_without_synchronous_content_turns_the_check_off() -> None:
    encoder = Encoder(GearboxModel(noise=1.0, spall_onset_day=None), seed=2)
    slips = tracker()
    slips.observe(encoder.revolutions(LEARN))
    assert slips.enabled is False and slips.noise is not None and slips.noise > 0.1
    assert flagged(slips, encoder.revolutions(20, missed=3 * SPR)) == []  # blind, and says so


def test_too_short_a_calibration_or_revolution_turns_it_off() -> None:
    short = EncoderSlipTracker(learn_revolutions=8, window=3, max_noise=0.1, min_calibration=10)
    short.observe(Encoder(GearboxModel()).revolutions(8))
    assert short.enabled is False
    tiny = tracker()
    tiny.observe(np.random.default_rng(0).standard_normal((60, 12)))
    assert tiny.enabled is False


def test_learning_continues_across_blocks_of_any_size() -> None:
    rows = Encoder(GearboxModel(), seed=4).revolutions(LEARN + 20, missed=(LEARN + 5) * SPR + 10)
    whole, pieces = tracker(), tracker()
    at_once = np.flatnonzero(whole.observe(rows)).tolist()
    in_pieces = flagged(pieces, rows, block=7)
    assert at_once == in_pieces == [LEARN + 6]
    assert whole.save_state() == pieces.save_state()


def test_a_restored_tracker_continues_exactly(learned: tuple[Encoder, EncoderSlipTracker]) -> None:
    encoder, slips = learned
    flagged(slips, encoder.revolutions(10, missed=2 * SPR))
    state = json.loads(json.dumps(slips.save_state(), allow_nan=False))
    twin = tracker()
    twin.restore_state(state)
    rows = encoder.revolutions(30, missed=12 * SPR + 3)
    assert flagged(twin, rows) == flagged(slips, rows) == [13]
    assert twin.save_state() == slips.save_state()


def test_lags_finds_whole_and_fractional_shifts() -> None:
    p = 256
    n = np.arange(p)
    template = np.sin(2 * np.pi * 5 * n / p) + 0.5 * np.cos(2 * np.pi * 17 * n / p)
    spectrum = np.fft.rfft(template)
    matched = np.conj(np.conj(spectrum)) * 2.0
    rows = np.vstack([np.roll(template, -shift) for shift in (-2, 0, 1, 3)])
    found = lags(np.fft.rfft(rows), matched, samples_per_rev=p, centre=0, window=3)
    np.testing.assert_allclose(found, [-2, 0, 1, 3], atol=1e-6)


def as_version_1(state: dict[str, Any], slips: EncoderSlipTracker) -> dict[str, Any]:
    """``state`` laid out as version 1 saved it: no lag history, no reference, the filter stored."""
    old = {key: value for key, value in state.items() if key not in ("history", "reference")}
    old["version"] = 1
    old["matched"] = json.loads(json.dumps(_encode_complex(slips._matched)))
    return old


def test_a_version_1_state_keeps_its_filter_until_an_epoch_seeds_the_reference(
    learned: tuple[Encoder, EncoderSlipTracker],
) -> None:
    encoder, slips = learned
    assert flagged(slips, encoder.revolutions(10, missed=2 * SPR)) == [3]
    state = as_version_1(json.loads(json.dumps(slips.save_state(), allow_nan=False)), slips)
    twin = tracker()
    twin.restore_state(state)
    restored = twin.save_state()
    assert restored["version"] == 3 and restored["offset"] == 1 and restored["history"] == [0, 0]
    assert restored["matched"] == state["matched"] and restored["reference"]["template"] is None
    assert flagged(twin, encoder.revolutions(EPOCH)) == []  # one epoch on the version-1 filter
    seeded = twin.save_state()
    # seeded: the filter is the reference's again, and left out of the state
    assert seeded["reference"]["template"] is not None and seeded["matched"] is None
    assert flagged(twin, encoder.revolutions(30, missed=12 * SPR + 3)) == [13]
    assert twin.offset == 2


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"version": 4}, "version 4"),
        ({"history": [0.0]}, "lag history"),
        ({"history": [0.0, float("nan")]}, "lag history"),
        ({"reference": None}, "filter and reference"),
    ],
    ids=["unknown-version", "short-history", "nan-history", "no-reference"],
)
def test_a_state_that_does_not_fit_is_refused(
    learned: tuple[Encoder, EncoderSlipTracker], change: dict[str, Any], message: str
) -> None:
    _, slips = learned
    state = {**slips.save_state(), **change}
    with pytest.raises(StateError, match=message):
        tracker().restore_state(state)


def test_the_filter_is_left_out_once_the_reference_holds_it_and_restored_bit_for_bit(
    learned: tuple[Encoder, EncoderSlipTracker],
) -> None:
    """A commit does not carry the 601-line filter the reference recomputes (version 3)."""
    encoder, slips = learned
    for cut in (EPOCH, 5, 11):  # saved at an epoch's end and in the middle of ones
        flagged(slips, encoder.revolutions(cut))
        state = json.loads(json.dumps(slips.save_state(), allow_nan=False))
        assert state["version"] == 3 and state["matched"] is None
        twin = tracker()
        twin.restore_state(state)
        assert twin._matched is not None and slips._matched is not None
        assert twin._matched.tobytes() == slips._matched.tobytes()
        rows = encoder.revolutions(40, missed=17 * SPR + 5)
        assert flagged(twin, rows, block=7) == flagged(slips, rows, block=7) == [18]
        assert twin.save_state() == slips.save_state()


def test_a_version_2_state_with_its_filter_restores_unchanged(
    learned: tuple[Encoder, EncoderSlipTracker],
) -> None:
    encoder, slips = learned
    flagged(slips, encoder.revolutions(9))
    state = json.loads(json.dumps(slips.save_state(), allow_nan=False))
    assert slips._matched is not None
    version_2 = {**state, "version": 2, "matched": _encode_complex(slips._matched)}
    twin = tracker()
    twin.restore_state(version_2)
    rows = encoder.revolutions(30, missed=12 * SPR + 3)
    assert flagged(twin, rows) == flagged(slips, rows) == [13]
    assert twin.save_state() == slips.save_state()

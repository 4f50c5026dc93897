"""The sensor-fault screen's faster paths give what the per-revolution paths gave, bit for bit.

Each reference here is the code the server ran before (the flat-run test over
every sample, the lag search rebuilt for every block and decided with numpy
scalars), kept verbatim, so a difference of one code, one lag or one bit of
the committed tracker state fails.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.sensor_faults.encoder_slip import EncoderSlipTracker
from gearwatch.server.sensor_faults.screen import (
    SensorFault,
    SensorFaultConfig,
    _longest_run,
    _resolution,
    static_faults,
)
from gearwatch.server.sensor_faults.slip_reference import SlipReference

CONFIG = SensorFaultConfig()


def _static_faults_before(block: np.ndarray, config: SensorFaultConfig) -> NDArray[np.uint8]:
    """`static_faults` as it was: the run length measured on every row."""
    p = block.shape[1]
    high, low = block.max(axis=1), block.min(axis=1)
    span = high - low
    constant = span <= config.tolerance * np.maximum(np.abs(high), np.abs(low))
    band = (config.tolerance * span)[:, None]
    at_high = block >= high[:, None] - band
    at_low = block <= low[:, None] + band
    pinned = np.count_nonzero(at_high, axis=1) + np.count_nonzero(at_low, axis=1) - 2
    repeats = (block[:, 1:] == block[:, :-1]) & ~(at_high[:, 1:] | at_low[:, 1:])
    long_run = _longest_run(repeats) + 1 >= config.flat_run(p)
    many_pinned = pinned >= config.clip_samples(p)
    candidates = (long_run | many_pinned) & ~constant
    resolved = np.zeros(block.shape[0], dtype=bool)
    if candidates.any():
        resolved[candidates] = span[candidates] >= config.min_levels * _resolution(
            block[candidates]
        )
    flat = constant | (resolved & long_run)
    clipped = resolved & ~flat & many_pinned
    codes = np.zeros(block.shape[0], dtype=np.uint8)
    codes[clipped] = SensorFault.CLIPPING.code
    codes[flat] = SensorFault.FLAT_LINE.code
    return codes


def _block(rng: np.random.Generator, rows: int, p: int) -> np.ndarray:
    """Fine-resolution rows with held values of every length around the threshold."""
    block = np.round(rng.normal(size=(rows, p)) * 4000.0) / 4000.0
    run = CONFIG.flat_run(p)
    for row in range(rows):
        kind = rng.integers(0, 8)
        length = int(rng.choice([run - 2, run - 1, run, run + 1, 3 * run]))
        length = max(2, min(length, p))
        if kind == 0:  # a held value inside the row
            start = int(rng.integers(0, p - length + 1))
            block[row, start : start + length] = block[row, start]
        elif kind == 1:  # held to the end of this row and from the start of the next
            half = length // 2
            block[row, p - half :] = block[row, p - half]
            if row + 1 < rows:
                block[row + 1, : length - half] = block[row, p - half]
        elif kind == 2:  # two runs, each below the threshold, that add up above it
            for start in (p // 4, p // 2):
                block[row, start : start + run - 2] = block[row, start]
        elif kind == 3:
            block[row] = rng.normal()
        elif kind == 4:  # clipped
            block[row] = np.clip(block[row], -1.0, 1.0)
        elif kind == 5:  # coarse: a few converter codes
            block[row] = np.round(block[row] * 8.0) / 8.0
        elif kind == 6:
            block[row, rng.integers(0, p)] = np.nan
    return block


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("p", [16, 100, 1200])
def test_static_faults_equal_the_check_over_every_sample(seed: int, p: int) -> None:
    rng = np.random.default_rng(seed)
    block = _block(rng, 24, p)
    new = static_faults(block, CONFIG)
    assert new.tolist() == _static_faults_before(block, CONFIG).tolist()
    for config in (SensorFaultConfig(flat_min_run=2), SensorFaultConfig(flat_run_fraction=1.0)):
        assert (
            static_faults(block, config).tolist() == _static_faults_before(block, config).tolist()
        )


def test_the_sweep_meets_every_verdict() -> None:
    """The blocks above hold flat, clipped and clean rows, so the equality means something."""
    codes = np.concatenate(
        [static_faults(_block(np.random.default_rng(s), 24, 1200), CONFIG) for s in range(12)]
    )
    assert set(codes.tolist()) == {0, SensorFault.FLAT_LINE.code, SensorFault.CLIPPING.code}


# -- the encoder-slip tracker -----------------------------------------------------------


def _lags_before(
    spectra: np.ndarray, matched: np.ndarray, *, samples_per_rev: int, centre: int, window: int
) -> NDArray[np.float64]:
    grid = centre + np.arange(-window - 1, window + 2)
    bins = np.flatnonzero(matched)
    omega = 2.0 * np.pi * bins / samples_per_rev
    product = np.conj(spectra[:, bins]) * matched[bins]
    steer = np.exp(1j * np.outer(omega, grid))
    corr = np.real(product[:, :, None] * steer[None, :, :]).sum(axis=1)
    peak = 1 + np.argmax(corr[:, 1:-1], axis=1)
    rows = np.arange(corr.shape[0])
    left, mid, right = corr[rows, peak - 1], corr[rows, peak], corr[rows, peak + 1]
    curvature = left - 2.0 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curvature < 0, 0.5 * (left - right) / curvature, 0.0)
    return np.asarray(grid[peak] + np.clip(delta, -0.5, 0.5), dtype=np.float64)


class _TrackerBefore(EncoderSlipTracker):
    """The tracker with its block step as it was (search rebuilt, numpy-scalar decisions)."""

    def _track_part(self, spectra: Any, reference: SlipReference) -> NDArray[np.bool_]:
        assert self._matched is not None and self._p is not None
        coarse = _lags_before(
            spectra, self._matched, samples_per_rev=self._p, centre=self.offset, window=self._window
        )
        found = reference.refine(spectra[:, reference.bins], coarse)
        jumped = np.zeros(found.shape[0], dtype=np.bool_)
        offsets = np.zeros(found.shape[0], dtype=np.int64)
        keep = np.zeros(found.shape[0], dtype=np.bool_)
        for i, lag in enumerate(found.tolist()):
            recent = [*self._history, lag - self.offset]
            step = int(np.rint(sorted(recent)[len(recent) // 2]))
            if step != 0:
                self.offset += step
                recent = [d - step for d in recent]
                jumped[i] = True
            self._history = recent[1:]
            offsets[i] = self.offset
            keep[i] = abs(recent[-1]) <= 0.5
        aligned = spectra[:, reference.bins] * np.exp(-1j * np.outer(offsets, reference.omega))
        if reference.add(aligned, keep):
            self._matched = reference.matched(self._p // 2 + 1)
        return jumped


SPR = 600


def _stream(seed: int, revolutions: int, slips: dict[int, int]) -> np.ndarray:
    """Encoder-clocked revolutions; ``slips`` maps a sample index to +1 (missed) or -1 (extra)."""
    sim = GearboxSimulator(GearboxModel(samples_per_rev=SPR), seed=seed)
    samples = sim.revolutions(revolutions + 4, 1.0).ravel()
    for index in sorted(slips, reverse=True):
        if slips[index] > 0:
            samples = np.delete(samples, index)
        else:
            samples = np.insert(samples, index, samples[index])
    return samples[: revolutions * SPR].reshape(revolutions, SPR)


def _cuts(rng: np.random.Generator, total: int) -> list[int]:
    sizes = []
    while sum(sizes) < total:
        sizes.append(int(rng.choice([1, 3, 7, 16, 16, 17, 40, 64])))
    return sizes


@pytest.mark.parametrize("seed", range(6))
def test_the_tracker_flags_and_keeps_what_it_did_before(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    total = 260
    slips = {int(rng.integers(80, total - 20)) * SPR + int(rng.integers(0, SPR)): 1}
    slips[int(rng.integers(80, total - 20)) * SPR + int(rng.integers(0, SPR))] = -1
    rows = _stream(seed, total, slips)
    kwargs: dict[str, Any] = {
        "learn_revolutions": 60,
        "window": 3,
        "max_noise": 0.1,
        "min_calibration": 10,
    }
    new, old = EncoderSlipTracker(**kwargs), _TrackerBefore(**kwargs)
    flags_new, flags_old = [], []
    start = 0
    for size in _cuts(rng, total):
        part = rows[start : start + size]
        start += size
        if not part.shape[0]:
            break
        flags_new.append(new.observe(part))
        flags_old.append(old.observe(part))
        assert new.offset == old.offset
    assert new.enabled, f"seed {seed}: the check must be on for the comparison to mean anything"
    assert np.concatenate(flags_new).tolist() == np.concatenate(flags_old).tolist()
    assert json.dumps(new.save_state()) == json.dumps(old.save_state())
    assert np.concatenate(flags_new).sum() >= 1  # the slips were seen


def test_healthy_rows_skip_the_run_length_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    """The two cumulative passes run only on rows with enough repeats to hold a flat run."""
    from gearwatch.server.sensor_faults import screen

    measured: list[int] = []
    original = screen._longest_run

    def counted(flags: np.ndarray) -> Any:
        measured.append(flags.shape[0])
        return original(flags)

    monkeypatch.setattr(screen, "_longest_run", counted)
    rng = np.random.default_rng(5)
    healthy = rng.normal(size=(16, 1200))
    assert not static_faults(healthy, CONFIG).any()
    held = healthy.copy()
    held[3, 100:200] = held[3, 100]
    assert static_faults(held, CONFIG).tolist()[3] == SensorFault.FLAT_LINE.code
    assert sum(measured) == 1  # only the held row was measured


def test_the_lag_search_is_built_once_per_filter_and_offset(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The steering terms are not rebuilt for every block of a stream."""
    from gearwatch.server.sensor_faults import encoder_slip

    built: list[int] = []
    original = encoder_slip.LagSearch.__init__

    def counted(self: encoder_slip.LagSearch, *args: Any, **kwargs: Any) -> None:
        built.append(kwargs["centre"])
        original(self, *args, **kwargs)

    monkeypatch.setattr(encoder_slip.LagSearch, "__init__", counted)
    rows = _stream(0, 200, {})
    tracker = EncoderSlipTracker(learn_revolutions=60, window=3, max_noise=0.1, min_calibration=10)
    tracker.observe(rows[:60])
    built.clear()
    blocks = [rows[i : i + 4] for i in range(60, 200, 4)]  # 35 blocks, 8 epochs of 16
    for block in blocks:
        tracker.observe(block)
    assert tracker.enabled
    assert len(built) <= 1 + (200 - 60) // 16 < len(blocks)

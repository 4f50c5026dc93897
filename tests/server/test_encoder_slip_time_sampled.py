"""The missed-pulse check on revolutions resampled from time samples: no spurious warning.

A revolution cut by time (the nominal speed, or a tacho) has no encoder pulse
to miss. Told so (``encoder_clocked: false``, set by ``gearwatch replay`` of a
time-sampled recording) the check stays off without a warning; not told (a
server whose agents resample) it warns once per asset, saying what to do.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.framing import Framing, cut_revolutions
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.sensor_faults import SensorFault, SensorFaultConfig
from gearwatch.server.sensor_faults.screen import SensorFaultCheck, parse_sensor_faults

LEARN = 50
LOGGER = "gearwatch.server.sensor_faults.encoder_slip"


def time_sampled(seed: int, revolutions: int = 120) -> np.ndarray:
    """A simulated gearbox read at a fixed rate, its speed wandering by ±1 %, cut at the nominal."""
    rng = np.random.default_rng(seed)
    spr = 1200
    simulator = GearboxSimulator(GearboxModel(samples_per_rev=spr), seed=seed)
    angular = simulator.revolutions(revolutions + 10, 1.0).ravel()
    # time samples: the angle advances 1 sample ± a slow wander per time step
    wander = 1.0 + 0.01 * np.sin(2 * np.pi * np.arange(angular.size) / (spr * rng.uniform(7, 13)))
    angle = np.cumsum(wander)
    angle = angle[angle < angular.size - 1]
    samples = np.interp(angle, np.arange(angular.size), angular)
    rev_len = spr * rng.uniform(0.97, 1.03)  # the nominal speed is a little off, too
    return cut_revolutions(samples, Framing(samples_per_rev=1024, fs=rev_len, rpm=60.0)).block


def screen(config: SensorFaultConfig, rows: np.ndarray) -> tuple[SensorFaultCheck, np.ndarray]:
    check = SensorFaultCheck(config, learn_revolutions=LEARN, asset="gb1")
    codes = np.concatenate(
        [check.check(rows[i : i + 16], first=i).codes for i in range(0, rows.shape[0], 16)]
    )
    return check, codes


@pytest.mark.parametrize("seed", range(4))
def test_time_sampled_revolutions_are_never_a_missed_pulse_and_never_warn(
    caplog: pytest.LogCaptureFixture, seed: int
) -> None:
    rows = time_sampled(seed)
    with caplog.at_level(logging.INFO, logger=LOGGER):
        check, codes = screen(SensorFaultConfig(encoder_clocked=False), rows)
    assert not np.any(codes == SensorFault.MISSED_PULSE.code)
    assert check.pulse is not None and check.pulse.enabled is False
    records = [r for r in caplog.records if r.name == LOGGER]
    assert [r.levelno for r in records] == [logging.INFO]
    assert "resampled from time samples" in records[0].getMessage()
    # its state says it is off, not learning: a baseline learnt so fits a default server
    restored = SensorFaultCheck(SensorFaultConfig(), learn_revolutions=LEARN)
    restored.restore_state(check.save_state())
    assert restored.pulse is not None and restored.pulse.learning is False


@pytest.mark.parametrize("seed", range(4))
def test_not_told_the_check_warns_at_most_once_and_says_what_to_do(
    caplog: pytest.LogCaptureFixture, seed: int
) -> None:
    rows = time_sampled(seed)
    with caplog.at_level(logging.INFO, logger=LOGGER):
        check, _ = screen(SensorFaultConfig(), rows)
        screen_more = check.check(rows[:32], first=rows.shape[0])
    assert len(screen_more) == 32
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno >= logging.WARNING]
    assert len(warnings) <= 1
    if check.pulse is not None and check.pulse.enabled is False:
        assert len(warnings) == 1
        assert "sensor_faults: {encoder_clocked: false}" in warnings[0].getMessage()


def test_encoder_clocked_is_read_from_the_pipeline_file_and_checked() -> None:
    config = parse_sensor_faults({"encoder_clocked": False})
    assert config is not None and config.encoder_clocked is False
    with pytest.raises(ValueError, match="encoder_clocked: expected true or false, got 'no'"):
        parse_sensor_faults({"encoder_clocked": "no"})


def test_a_time_sampled_replay_says_nothing_about_missed_pulses(tmp_path: Path) -> None:
    path = tmp_path / "timed.npy"
    spr = 1200
    simulator = GearboxSimulator(GearboxModel(samples_per_rev=spr), seed=5)
    np.save(path, simulator.revolutions(140, 1.0).ravel())
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gearwatch.cli.main",
            "replay",
            str(path),
            "--fs",
            "20000",
            "--rpm",
            "1003",  # 1196.4 samples a revolution: time samples at a nominal speed
            "--samples-per-rev",
            "1024",
            "--detector",
            "rms",
            "--out",
            str(tmp_path / "rows.jsonl"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "missed-pulse" not in done.stderr and "encoder" not in done.stderr

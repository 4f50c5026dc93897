"""``gearwatch inspect FILE --period`` and ``gearwatch replay --period``: real processes.

Stated tolerance (docs/acquisition.md): on the simulator read as time samples
of an unknown rate, the mesh-line estimate is within 0.05 samples of the true
period and the autocorrelation's within 0.5; on the shared SpectraQuest
recording (rate unknown, SOURCE.md: about 430 samples a pinion revolution)
the mesh line (32 teeth) agrees with a fifth of the hunting period within
0.05 %.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from tests.agent.test_recordings import _shared
from tests.agent.test_speed import simulated
from tests.server.running import gearwatch

pytestmark = pytest.mark.integration

PERIOD = re.compile(
    r"revolution period ([0-9.]+) samples \((mesh line|autocorrelation); confidence ([0-9.]+)"
)


def estimate(*args: str) -> tuple[float, str, float, str]:
    done = gearwatch("inspect", *args)
    assert done.returncode == 0, done.stderr
    found = PERIOD.search(done.stdout)
    assert found is not None, done.stdout
    return float(found.group(1)), found.group(2), float(found.group(3)), done.stdout


@pytest.mark.parametrize(("rpm", "seed"), [(760.0, 1), (1000.0, 2), (1240.0, 3)])
def test_the_period_of_the_simulator_is_found_within_the_stated_tolerance(
    tmp_path: Path, rpm: float, seed: int
) -> None:
    signal, true_rpm = simulated(rpm, seconds=2.0, seed=seed)
    true = 24_000.0 * 60.0 / true_rpm  # samples a revolution at the simulator's rate
    path = tmp_path / "unknown-rate.npy"
    np.save(path, signal)
    low, high = 0.75 * true, 1.3 * true  # under an octave, one revolution and not two
    by_mesh, method, confidence, out = estimate(
        str(path), "--period", "--period-range", f"{low:.0f}", f"{high:.0f}", "--period-teeth", "20"
    )
    assert method == "mesh line" and abs(by_mesh - true) < 0.05, out
    assert confidence > 0.5
    assert f"about {round(by_mesh)}" in out and "--period" in out
    by_lag, method, confidence, out = estimate(
        str(path), "--period", "--period-range", f"{low:.0f}", f"{high:.0f}"
    )
    assert method == "autocorrelation" and abs(by_lag - true) < 0.5, out
    assert confidence > 0.5


def test_the_period_of_a_shared_recording_two_ways() -> None:
    path = _shared("spectraquest_gearbox/h30hz0.csv.gz")
    pinion, _, confidence, out = estimate(
        str(path), "--period", "--period-range", "330", "600", "--period-teeth", "32"
    )
    hunting, _, _, _ = estimate(str(path), "--period", "--period-range", "2000", "2300")
    assert 429.5 < pinion < 432.5, out
    assert abs(pinion - hunting / 5) / pinion < 5e-4
    assert confidence > 0.5


def test_replay_frames_a_recording_at_its_estimated_period(tmp_path: Path) -> None:
    path = _shared("spectraquest_gearbox/h30hz0.csv.gz")
    rows = {}
    for name, period in (("estimated", ["--estimate-period"]), ("given", ["--period", "430.192"])):
        out = tmp_path / f"{name}.jsonl"
        extra = (
            ["--period-range", "330", "600", "--period-teeth", "32"] if name == "estimated" else []
        )
        done = gearwatch(
            "replay",
            str(path),
            *period,
            *extra,
            "--samples-per-rev",
            "512",
            "--detector",
            "rms",
            "--out",
            str(out),
        )
        assert done.returncode == 0, done.stderr
        rows[name] = [json.loads(line) for line in out.read_text().splitlines()]
        if name == "estimated":
            assert "framed at 430.192 samples a revolution" in done.stderr
    assert len(rows["estimated"]) == len(rows["given"]) == 206


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--period"], "--period-range MIN MAX is needed"),
        (
            ["--period", "--period-range", "300", "700", "--period-teeth", "20"],
            "less than an octave",
        ),
    ],
)
def test_bad_period_options_are_refused_with_the_reason(
    tmp_path: Path, args: list[str], message: str
) -> None:
    path = tmp_path / "x.npy"
    np.save(path, np.random.default_rng(0).standard_normal(20_000))
    done = gearwatch("inspect", str(path), *args)
    assert done.returncode == 2 and message in done.stderr, done.stderr


def test_an_unreadable_recording_is_named(tmp_path: Path) -> None:
    done = gearwatch(
        "inspect", str(tmp_path / "absent.npy"), "--period", "--period-range", "1", "2"
    )
    assert done.returncode == 2 and "absent.npy" in done.stderr

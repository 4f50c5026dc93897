"""replay and compare as an operator meets them, run as real commands (issue #15, item 6).

A failing detector is an error with its column kept; both commands run the
same default detectors and list them; framings that read but make no sense
are warned about with the numbers; ``--channel`` takes a CSV column's name;
a time-sampled replay does not warn about the encoder check it cannot run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.cli.replay import OFFLINE_PIPELINE
from tests.server.running import gearwatch

FS = 20_000.0
RPM = 1000.0


@pytest.fixture(scope="module")
def days(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """Two simulated days of 30 revolutions (angular, 1200 samples a revolution)."""
    folder = tmp_path_factory.mktemp("days")
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=3)
    paths = []
    for day in (1, 2):
        path = folder / f"day{day}.npy"
        np.save(path, sim.revolutions(30, float(day)).ravel())
        paths.append(str(path))
    return paths


def _table(path: Path, fs: float, seconds: float) -> Path:
    """A time-sampled CSV with a header: a time column, then a vibration column."""
    t = np.arange(int(fs * seconds)) / fs
    signal = np.sin(2 * np.pi * 20 * RPM / 60 * t)
    signal += 0.1 * np.random.default_rng(0).standard_normal(t.size)
    np.savetxt(path, np.c_[t, signal], delimiter=",", header="time,accel", comments="")
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six seconds at 20 kHz and 1000 rpm: 100 revolutions of 1200 samples."""
    return _table(tmp_path_factory.mktemp("csv") / "run.csv", FS, 6.0)


def _rows(stdout: str) -> list[dict[str, object]]:
    return [json.loads(line) for line in stdout.splitlines()]


def test_a_failing_detector_fails_the_command_and_keeps_its_column(days: list[str]) -> None:
    # gear_health cannot learn on 20 revolutions (it needs 25): it raises
    compare = gearwatch("compare", "--quiet", "--learn-revolutions", "20", *days)
    assert compare.returncode == 1, compare.stderr
    header, _rule, *cells = compare.stdout.splitlines()
    assert "gear_health (failed)" in header
    column = header.split("|").index(" gear_health (failed) ")
    assert all(line.split("|")[column].strip() == "**failed**" for line in cells)
    assert "detector gear_health failed" in compare.stderr
    replay = gearwatch("replay", "--quiet", "--learn-revolutions", "20", *days)
    assert replay.returncode == 1
    assert "detector gear_health failed" in replay.stderr
    assert "gear_health" not in {r["detector"] for r in _rows(replay.stdout)}


def test_replay_and_compare_run_the_same_default_detectors_and_list_them(
    days: list[str],
) -> None:
    names = [d.name for d in OFFLINE_PIPELINE.detectors]
    replay = gearwatch("replay", "--quiet", "--learn-revolutions", "25", *days)
    compare = gearwatch("compare", "--quiet", "--learn-revolutions", "25", *days)
    assert replay.returncode == compare.returncode == 0, replay.stderr + compare.stderr
    assert list(dict.fromkeys(r["detector"] for r in _rows(replay.stdout))) == names
    header = [c.strip() for c in compare.stdout.splitlines()[0].strip("|").split("|")][1:]
    assert header == names
    for command in ("replay", "compare"):
        text = gearwatch(command, "--help").stdout
        listed = text.split("default detectors", 1)[1]
        assert all(name in listed for name in names), text
        assert "optimal_filter_relative (optimal_filter {relative: true})" in listed


def test_a_timestamp_column_and_a_large_upsampling_are_warned_with_the_numbers(
    tmp_path: Path,
) -> None:
    slow = _table(tmp_path / "slow.csv", 1417.0, 6.0)  # 85 samples a revolution at 1000 rpm
    args = ["--fs", "1417", "--rpm", "1000", "--learn-revolutions", "25", "--quiet"]
    result = gearwatch("replay", str(slow), *args, "--channel", "time", "--detector", "rms")
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if "warning" in line]
    assert any("column 0 only ever grows, from 0 to 5.99929" in w for w in warnings), warnings
    assert any(
        "1,417 Hz at 1,000 rpm is 85.0 samples a revolution, resampled to 1,200 (14.1× up" in w
        for w in warnings
    ), warnings
    sane = gearwatch("replay", str(slow), *args, "--channel", "accel", "--samples-per-rev", "80")
    assert "warning" not in sane.stderr, sane.stderr


def test_channel_takes_a_csv_column_name(recording: Path) -> None:
    args = ["--fs", str(FS), "--rpm", str(RPM), "--quiet", "--detector", "rms"]
    by_name = gearwatch("replay", str(recording), *args, "--channel", "accel")
    by_index = gearwatch("replay", str(recording), *args, "--channel", "1")
    assert by_name.returncode == 0, by_name.stderr
    assert by_name.stdout == by_index.stdout and by_name.stdout
    wrong = gearwatch("replay", str(recording), *args, "--channel", "speed")
    assert wrong.returncode == 1
    assert f"{recording}: no column named 'speed' (columns: 0: 'time', 1: 'accel')" in wrong.stderr


def test_a_time_sampled_replay_does_not_warn_about_the_encoder_check(recording: Path) -> None:
    result = gearwatch(
        "replay", str(recording), "--fs", str(FS), "--rpm", str(RPM), "--channel", "accel",
        "--detector", "optimal_filter", "--out", "/dev/null",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "missed-pulse" not in result.stderr, result.stderr
    assert "99 revolutions" in result.stderr


def test_a_closed_pipe_ends_replay_quietly(days: list[str]) -> None:
    command = [sys.executable, "-m", "gearwatch.cli.main", "replay", "--quiet", *days]
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as process:
        assert process.stdout is not None and process.stderr is not None
        assert json.loads(process.stdout.readline())["detector"] == "optimal_filter"
        process.stdout.close()  # as `| head -1` does
        err = process.stderr.read()
        status = process.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert status == 141

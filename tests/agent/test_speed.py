"""Speed from the mesh line, and the revolution period of a recording of unknown rate.

Stated tolerances (docs/acquisition.md, `gearwatch.agent.speed`): speed within
0.01 % on the simulator from one second of signal; within 0.2 % of the speed
logged in the shared CWRU recordings (4 s, the shaft line); on the shared
SpectraQuest recordings the mesh-line period and the autocorrelation's hunting
period / 5 within 0.05 % of each other.
"""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest

from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.recordings import load_recording
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.agent.sources import build_source
from gearwatch.agent.speed import line_frequency, mesh_speed, revolution_period
from tests.agent.test_recordings import _shared

FS = 24_000.0


def simulated(rpm: float, seconds: float = 1.0, *, seed: int = 1) -> tuple[np.ndarray, float]:
    """The simulator's signal read as time samples at `FS`, and its exact speed."""
    spr = round(FS * 60 / rpm)
    simulator = GearboxSimulator(GearboxModel(samples_per_rev=spr, rpm=rpm), seed=seed)
    count = int(seconds * FS / spr) + 1
    return simulator.revolutions(count, 0.0).ravel()[: int(seconds * FS)], FS * 60 / spr


@pytest.mark.parametrize("rpm", [760.0, 800.0, 950.0, 1000.0, 1100.0, 1240.0])
def test_speed_from_the_mesh_line_is_within_0_01_percent_on_the_simulator(rpm: float) -> None:
    signal, true = simulated(rpm)
    estimate = mesh_speed(signal, fs=FS, teeth=20, rpm_min=750.0, rpm_max=1250.0)
    assert estimate is not None
    print(f"{true:.3f} rpm: estimated {estimate:.3f} ({(estimate - true) / true:+.5%})")
    assert abs(estimate - true) / true < 1e-4


def test_no_clear_line_gives_none_not_a_guess() -> None:
    noise = np.random.default_rng(0).standard_normal(24_000)
    assert mesh_speed(noise, fs=FS, teeth=20, rpm_min=750.0, rpm_max=1250.0) is None


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"rpm_min": 500.0, "rpm_max": 1200.0}, "less than an octave"),
        ({"rpm_min": 750.0, "rpm_max": 1250.0, "teeth": 0}, "teeth must be >= 1"),
        ({"rpm_min": 30000.0, "rpm_max": 40000.0}, "above fs/2"),
    ],
)
def test_bad_arguments_are_refused(options: dict[str, float], message: str) -> None:
    arguments = {"teeth": 20, **options}
    with pytest.raises(ValueError, match=message):
        mesh_speed(np.ones(1000), fs=FS, **arguments)  # type: ignore[arg-type]


def test_a_line_is_located_to_a_small_fraction_of_a_bin() -> None:
    n = np.arange(1000)  # 1 bin = 0.001 cycles per sample
    found = line_frequency(np.sin(2 * np.pi * 0.12345 * n), low=0.1, high=0.15)
    assert found is not None and abs(found - 0.12345) < 2e-6


def test_a_stdin_stream_without_tacho_carries_the_estimated_speed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    signal, true = simulated(1100.0, seconds=3.0)
    raw = io.BytesIO(signal.astype("<f4").tobytes())
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(raw))
    source = build_source(
        SourceConfig("stdin", {"type": "stdin", "mesh_teeth": 20}, "agent.yaml"),
        FramingConfig(samples_per_rev=256, fs=FS, rpm=1000.0),  # the nominal speed is off by 10 %
    )
    speeds = [s for block in source.blocks() for s in block.speeds()]
    assert len(speeds) > 40
    assert speeds[0] == 1000.0  # before the first one-second window: the nominal speed
    assert abs(speeds[-1] - true) / true < 1e-4  # after it: the estimate


def test_mesh_teeth_needs_the_rate_and_the_nominal_speed() -> None:
    with pytest.raises(ConfigError, match=r"framing\.fs: expected framing\.fs and framing\.rpm"):
        build_source(
            SourceConfig("stdin", {"type": "stdin", "mesh_teeth": 20}, "agent.yaml"),
            FramingConfig(samples_per_rev=256),
        )


def test_the_period_of_the_simulator_in_samples() -> None:
    signal, _ = simulated(1000.0, seconds=2.0)  # 1440 samples a revolution
    by_mesh = revolution_period(signal, min_samples=1100, max_samples=2000, teeth=20)
    by_lag = revolution_period(signal, min_samples=1100, max_samples=2000)
    assert by_mesh is not None and abs(by_mesh - 1440) < 0.05
    assert abs(by_lag - 1440) < 0.5


@pytest.mark.parametrize("name", ["h30hz0", "h30hz80", "b30hz0", "b30hz80"])
def test_the_period_of_a_shared_recording_two_ways(name: str) -> None:
    """SpectraQuest: 32/80 teeth, rate unknown; the hunting period is 5 pinion revolutions."""
    recording = load_recording(_shared(f"spectraquest_gearbox/{name}.csv.gz"), channel=0)
    signal = recording.samples
    hunting = revolution_period(signal, min_samples=2000, max_samples=2300)
    pinion = revolution_period(signal, min_samples=330, max_samples=600, teeth=32)
    assert pinion is not None
    print(f"{name}: hunting/5 {hunting / 5:.3f}, mesh {pinion:.3f} samples a pinion revolution")
    assert abs(pinion - hunting / 5) / pinion < 5e-4
    assert 429.5 < pinion < 432.5  # SOURCE.md: about 430, growing with load


def test_a_file_source_cuts_a_recording_of_unknown_rate_at_its_estimated_period(
    caplog: pytest.LogCaptureFixture,
) -> None:
    path = _shared("spectraquest_gearbox/h30hz0.csv.gz")
    options = {
        "type": "file",
        "paths": str(path),
        "channel": 0,
        "period": "estimate",
        "period_range": [330, 600],
        "period_teeth": 32,
    }
    source = build_source(SourceConfig("file", options, "t"), FramingConfig(samples_per_rev=256))
    with caplog.at_level("WARNING"):
        blocks = list(source.blocks())
    assert "revolution period estimated at 430.19" in caplog.text
    assert sum(len(b) for b in blocks) == 206  # whole revolutions in 88,832 samples
    assert all(b.speed_rpm is None for b in blocks)  # the speed stays unknown


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"period": "estimate"}, r"source\.period_range: expected \[min, max\] samples"),
        ({"period_teeth": 32}, r"source\.period: expected estimate, with period_range"),
    ],
)
def test_period_options_are_checked(options: dict[str, object], message: str) -> None:
    config = SourceConfig("file", {"type": "file", "paths": "x.npy", **options}, "t")
    with pytest.raises(ConfigError, match=message):
        build_source(config, FramingConfig(samples_per_rev=256))


@pytest.mark.parametrize(
    "name",
    [
        "normal_0_97",
        "48k_Drive_End_B007_0_122",
        "48k_Drive_End_B021_0_226",
        "48k_Drive_End_IR007_0_109",
        "48k_Drive_End_IR021_0_213",
        "48k_Drive_End_OR007@6_0_135",
        "48k_Drive_End_OR021@6_0_238",
    ],
)
def test_speed_of_a_shared_recording_from_its_shaft_line_within_0_2_percent(name: str) -> None:
    """CWRU, 48 kHz, speed logged in the file (no gear: the shaft's own line, ``teeth=1``)."""
    import scipy.io

    contents = scipy.io.loadmat(_shared(f"cwru_bearing/{name}.mat"))
    drive_end = next(v for k, v in contents.items() if k.endswith("DE_time")).ravel()
    logged = float(next(v for k, v in contents.items() if k.endswith("RPM")).ravel()[0])
    estimate = mesh_speed(drive_end[: 4 * 48_000], fs=48_000.0, teeth=1, rpm_min=1500, rpm_max=2100)
    assert estimate is not None
    print(
        f"{name}: logged {logged:.0f} rpm, estimated {estimate:.1f} ({estimate / logged - 1:+.3%})"
    )
    assert abs(estimate - logged) / logged < 2e-3

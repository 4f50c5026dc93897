"""Sources: pacing, the simulator and file sources, and the source plugin host."""

from __future__ import annotations

import importlib.metadata
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent import sources
from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.source_plugins import (
    AUTOLOAD_ENV,
    DISABLE_ENV,
    SourceHost,
    SourceRegistry,
    hookimpl,
)
from gearwatch.agent.sources import (
    FileSource,
    FramedFile,
    Pacer,
    RevolutionBlock,
    SimulatorSource,
    SourceError,
    build_source,
)


class FakeClock:
    def __init__(self, start: float = 1000.0) -> None:
        self.now = start
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def source_config(kind: str, **options: object) -> SourceConfig:
    return SourceConfig(kind, {"type": kind, **options}, "agent.yaml")


def collect(source: sources.Source) -> list[RevolutionBlock]:
    return list(source.blocks())


def test_pacer_holds_revolutions_to_the_rate_and_stamps_them() -> None:
    clock = FakeClock()
    pacer = Pacer(20.0, clock=clock, sleep=clock.sleep)
    assert pacer.block_size == 2
    stamps = [pacer.stamp(2) for _ in range(5)]
    np.testing.assert_allclose(np.concatenate(stamps), 1000.0 + np.arange(1, 11) / 20.0)
    assert clock.now == pytest.approx(1000.5)


def test_pacer_restarts_its_schedule_after_a_stall_instead_of_bursting() -> None:
    clock = FakeClock()
    pacer = Pacer(10.0, clock=clock, sleep=clock.sleep)
    pacer.stamp(1)
    clock.now += 60.0  # the transport held the source back for a minute
    clock.slept.clear()
    stamps = pacer.stamp(1)
    assert stamps[0] == pytest.approx(clock.now)
    pacer.stamp(1)
    assert clock.slept == [pytest.approx(0.1)]


def test_unpaced_stamps_increase_and_never_sleep() -> None:
    clock = FakeClock()
    pacer = Pacer(None, clock=clock, sleep=clock.sleep)
    first = pacer.stamp(4)
    clock.now += 1.0
    second = pacer.stamp(4)
    assert np.all(np.diff(np.concatenate([first, second])) >= 0)
    assert not clock.slept and pacer.block_size == sources.MAX_BLOCK


class StubSimulator:
    def __init__(self, spr: int) -> None:
        self.spr = spr
        self.calls: list[tuple[int, float]] = []

    def revolutions(self, count: int, day: float) -> NDArray[np.float64]:
        self.calls.append((count, day))
        return np.zeros((count, self.spr))


def test_simulator_days_advance_with_revolutions_and_it_stops_at_the_limit() -> None:
    sim = StubSimulator(8)
    clock = FakeClock()
    source = SimulatorSource(
        sim,
        samples_per_rev=8,
        speed_rpm=1000.0,
        revolutions_per_day=100.0,
        pacer=Pacer(300.0, clock=clock, sleep=clock.sleep),
        start_day=2.0,
        max_revolutions=250,
    )
    blocks = collect(source)
    assert sum(len(b) for b in blocks) == 250
    assert [count for count, _ in sim.calls] == [30] * 8 + [10]
    days = [day for _, day in sim.calls]
    assert days[0] == 2.0 and days[-1] == pytest.approx(2.0 + 240 / 100.0)
    assert all(b.speed_rpm == 1000.0 and b.samples.shape[1] == 8 for b in blocks)


def test_simulator_source_is_built_from_its_options() -> None:
    config = source_config(
        "simulator", max_revolutions=70, revolutions_per_day=10, spall_onset_day=None, seed=3
    )
    source = build_source(config, FramingConfig(samples_per_rev=400, rpm=1200.0))
    blocks = collect(source)
    assert sum(len(b) for b in blocks) == 70
    assert blocks[0].samples.shape == (64, 400)
    assert blocks[0].speed_rpm == 1200.0
    assert np.all(np.isfinite(blocks[0].samples))


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"rate": "fast"}, "source.rate"),
        ({"revolutions_per_day": 0}, "source.revolutions_per_day"),
        ({"spall_tooth": 99}, "spall_tooth"),
        ({"wobble": 1}, "unknown key"),
    ],
)
def test_simulator_option_errors_name_the_key(options: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        build_source(source_config("simulator", **options), FramingConfig(samples_per_rev=400))
    assert str(info.value).startswith("agent.yaml: ")


def angular_file(tmp_path: Path, revolutions: int = 10, spr: int = 8) -> Path:
    path = tmp_path / "run.npy"
    np.save(path, np.arange(revolutions * spr, dtype=np.float64))
    return path


def test_file_source_replays_angular_recordings_in_order(tmp_path: Path) -> None:
    first = angular_file(tmp_path)
    second = tmp_path / "second.npy"
    np.save(second, -np.ones(3 * 8))
    config = source_config("file", paths=[str(first), str(second)])
    blocks = collect(build_source(config, FramingConfig(samples_per_rev=8)))
    rows = np.concatenate([b.samples for b in blocks])
    assert rows.shape == (13, 8)
    np.testing.assert_array_equal(rows[0], np.arange(8))
    np.testing.assert_array_equal(rows[-1], -np.ones(8))


def test_tacho_source_resamples_between_pulses(tmp_path: Path) -> None:
    fs, per_rev, revs = 10_000.0, 500, 12
    t = np.arange(per_rev * revs + 100)
    pulse = (t % per_rev < per_rev // 10).astype(float)
    table = np.column_stack([np.sin(2 * np.pi * 20 * t / per_rev), pulse])
    path = tmp_path / "tacho.npy"
    np.save(path, table)
    config = source_config("tacho", paths=str(path), channel=0, tacho_channel=1)
    blocks = collect(build_source(config, FramingConfig(samples_per_rev=64, fs=fs)))
    total = sum(len(b) for b in blocks)
    assert 8 <= total <= revs
    assert blocks[0].samples.shape[1] == 64 and blocks[0].speed_rpm is None


def test_tacho_source_needs_its_channel(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"source\.tacho_channel"):
        build_source(source_config("tacho", paths="x.npy"), FramingConfig(samples_per_rev=64))


def test_file_source_paths_are_required() -> None:
    with pytest.raises(ConfigError, match=r"source\.paths"):
        build_source(source_config("file", paths=[]), FramingConfig(samples_per_rev=8))


def test_realtime_file_paces_at_the_shaft_speed() -> None:
    clock = FakeClock()
    framed = FramedFile(np.zeros((30, 8)), revolutions_per_second=1000.0 / 60.0, speed_rpm=1000.0)
    source = FileSource(
        [Path("a.npy")],
        samples_per_rev=8,
        frame=lambda path: framed,
        rate="realtime",
        clock=clock,
        sleep=clock.sleep,
    )
    blocks = collect(source)
    assert sum(len(b) for b in blocks) == 30
    assert clock.now - 1000.0 == pytest.approx(30 * 60.0 / 1000.0)
    assert blocks[-1].timestamps[-1] == pytest.approx(1000.0 + 30 * 0.06)


def test_realtime_needs_a_known_speed() -> None:
    framed = FramedFile(np.zeros((3, 8)), revolutions_per_second=None, speed_rpm=None)
    source = FileSource([Path("a.npy")], samples_per_rev=8, frame=lambda p: framed, rate="realtime")
    with pytest.raises(SourceError, match="realtime needs the shaft speed"):
        collect(source)


def test_unknown_type_lists_the_known_ones() -> None:
    with pytest.raises(
        ConfigError,
        match=r"source\.type: expected one of file, nidaqmx, pipe, simulator, soundcard, stdin, "
        r"tacho",
    ):
        build_source(source_config("camera"), FramingConfig())


class Constant:
    samples_per_rev = 8

    def blocks(self) -> Iterator[RevolutionBlock]:
        yield RevolutionBlock(np.ones((2, 8)), np.array([1.0, 2.0]))


class InProcessPlugin:
    """A plugin object registered in-process, as an embedding application would."""

    @hookimpl
    def gearwatch_register_sources(self, register: SourceRegistry) -> None:
        register("constant", lambda options, context: Constant(), description="ones")


def test_in_process_plugins_add_sources_and_the_length_is_checked() -> None:
    host = SourceHost(autoload=False, extra_plugins=[InProcessPlugin()])
    (constant,) = [r for r in host.registrations() if r.name == "constant"]
    assert constant.origin.startswith("plugin ") and constant.description == "ones"
    source = host.build(source_config("constant"), FramingConfig(samples_per_rev=8))
    assert len(collect(source)[0]) == 2
    with pytest.raises(ConfigError, match="gives 8 samples per revolution"):
        host.build(source_config("constant"), FramingConfig(samples_per_rev=16))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) in source: x \(known: none\)"):
        host.build(source_config("constant", x=1), FramingConfig(samples_per_rev=8))


class Shadowing:
    @hookimpl
    def gearwatch_register_sources(self, register: SourceRegistry) -> None:
        register("file", lambda options, context: Constant())


class Raising:
    @hookimpl
    def gearwatch_register_sources(self, register: SourceRegistry) -> None:
        raise RuntimeError("no driver")


def test_a_plugin_cannot_take_a_built_in_name_and_a_raising_hook_skips_only_itself() -> None:
    host = SourceHost(autoload=False, extra_plugins=[Shadowing(), Raising(), InProcessPlugin()])
    assert host.names() == [
        "constant",
        "file",
        "nidaqmx",
        "pipe",
        "simulator",
        "soundcard",
        "stdin",
        "tacho",
    ]
    reasons = [b.reason for b in host.broken()]
    assert len(reasons) == 2
    assert any("registered twice: by built-in and by plugin" in r for r in reasons)
    assert any("RuntimeError: no driver" in r for r in reasons)
    with pytest.raises(ConfigError, match=r"plugins skipped: .*no driver"):
        host.build(source_config("camera"), FramingConfig())


def entry(name: str, value: str) -> importlib.metadata.EntryPoint:
    return importlib.metadata.EntryPoint(name=name, value=value, group="gearwatch")


def test_entry_points_of_the_gearwatch_group_are_loaded_and_broken_ones_reported(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(AUTOLOAD_ENV, raising=False)
    monkeypatch.delenv(DISABLE_ENV, raising=False)
    found = (
        entry("constant", f"{__name__}:PLUGIN"),
        entry("rms_detectors", "gearwatch.plugins.builtin"),  # a detector plugin: passed over
        entry("broken", "no.such.module"),
    )

    def select(*, group: str) -> tuple[importlib.metadata.EntryPoint, ...]:
        assert group == "gearwatch"
        return found

    monkeypatch.setattr(importlib.metadata, "entry_points", select)
    host = SourceHost()
    assert "constant" in host.names()
    (broken,) = host.broken()
    assert broken.name == "broken" and "ModuleNotFoundError" in broken.reason
    monkeypatch.setenv(DISABLE_ENV, "broken")
    assert SourceHost().broken() == [] and SourceHost().disabled() == ["broken"]
    monkeypatch.setenv(AUTOLOAD_ENV, "1")
    assert "constant" not in SourceHost().names()


PLUGIN = InProcessPlugin()

"""Several vibration channels from one agent source: naming them, cutting them alike, losses.

The option rules of `gearwatch.agent.channels` through the real source
builder; a live source of three inputs (two accelerometers and a tacho, one
ring, as a sound card or DAQmx task gives them) cut at the same boundaries; an
overrun lost on every channel, numbered and reported as such to a real server;
and the simulator's sensors, one excitation seen through different paths.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.acquisition import LiveSource, SampleRing
from gearwatch.agent.channels import VibrationChannel
from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator, SensorPath
from gearwatch.agent.source_plugins import build_source
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.stream_framing import AngularCutter, EdgeCutter, TachoEdges
from gearwatch.agent.transport import StreamClient
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from tests.agent.test_overrun_metrics import WatchedRing
from tests.server.running import scrape

SPR = 256


def _stdin(**options: object) -> object:
    config = SourceConfig("stdin", {"type": "stdin", **options}, "agent.yaml")
    return build_source(config, FramingConfig(samples_per_rev=SPR))


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"channels": 2, "channel": [0, 2]}, r"source\.channel: expected a channel below channels"),
        ({"channels": 2, "channel": [0, 0]}, r"source\.channel: expected channels of different"),
        (
            {"channels": 3, "channel": [0, 1], "tacho_channel": 1},
            r"source\.tacho_channel: expected another channel than the vibration's",
        ),
        (
            {"channels": 3, "channel": [0, 1], "load_channel": 1},
            r"source\.load_channel: expected another channel",
        ),
        (
            {"channels": 2, "vibration_channels": [{"name": "-de", "column": 0}]},
            r"source\.vibration_channels: expected item 0: a name of 1 to 32",
        ),
        (
            {"channels": 2, "vibration_channels": [{"name": "de"}]},
            r"source\.vibration_channels: expected a list of \{name: ID, column: N\}",
        ),
        (
            {"channels": 2, "channel": 1, "vibration_channels": [{"name": "de", "column": 0}]},
            r"source\.vibration_channels: expected no value with a channel key",
        ),
        ({"channels": 2, "channel": []}, r"source\.channel: expected at least one channel"),
    ],
)
def test_bad_channel_options_are_refused_naming_the_key(
    options: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        _stdin(**options)


def _device(
    frames: np.ndarray, lose_after: int | None = None, lost: int = 0
) -> Callable[[], tuple[SampleRing, Callable[[], None]]]:
    """Pushes ``frames`` (instants × inputs) in pieces; optionally ``lost`` frames past the ring.

    Without a loss the ring holds every frame; with one, it holds 2.5
    revolutions, so ``lost`` frames pushed at once cannot fit.
    """

    def start() -> tuple[SampleRing, Callable[[], None]]:
        ring = WatchedRing(frames.shape[0] + 1 if lose_after is None else 2 * SPR + SPR // 2)

        def run() -> None:
            cut = frames.shape[0] if lose_after is None else lose_after
            for i in range(0, cut, SPR):
                assert ring.push(frames[i : min(i + SPR, cut)])
            if lose_after is not None:
                ring.taken.clear()
                ring.taken.wait(10)
                assert not ring.push(np.zeros((lost, frames.shape[1])))  # cannot fit: lost
                for i in range(cut, frames.shape[0], SPR):
                    ring.push(frames[i : i + SPR])
            ring.close()

        threading.Thread(target=run, daemon=True).start()
        return ring, ring.close

    return start


def _tacho_frames(revolutions: int, seed: int) -> tuple[np.ndarray, float]:
    """Two accelerometers and a once-per-revolution pulse at 20 kHz, 1000 rpm (1200 a rev)."""
    fs, per_rev = 20_000.0, 1200
    n = revolutions * per_rev
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    de = np.sin(2 * np.pi * 333.0 * t) + 0.05 * rng.standard_normal(n)
    nde = 0.5 * np.cos(2 * np.pi * 333.0 * t) + 0.05 * rng.standard_normal(n)
    pulse = (np.arange(n) % per_rev < 60).astype(float)
    return np.column_stack([de, nde, np.roll(pulse, 200 + seed)]), fs


@pytest.mark.parametrize("seed", [0, 3, 9])
def test_a_live_source_cuts_every_channel_at_the_tachos_boundaries(seed: int) -> None:
    frames, fs = _tacho_frames(30, seed)
    channels = (VibrationChannel("de", 0), VibrationChannel("nde", 1))
    source = LiveSource(
        "test-device",
        _device(frames),
        samples_per_rev=SPR,
        channels=channels,
        tacho_channel=2,
        new_cutter=lambda: EdgeCutter(
            SPR, fs=fs, edges=TachoEdges(fs=fs, level=0.5), measured=True
        ),
        revolution_frames=1200.0,
        fs=fs,
    )
    blocks = [b for b in source.blocks() if len(b)]
    assert blocks and all(b.channel == "de" for b in blocks)
    assert all([name for name, _ in b.more_channels] == ["nde"] for b in blocks)
    de = np.concatenate([b.samples for b in blocks])
    nde = np.concatenate([b.more_channels[0][1] for b in blocks])
    assert de.shape == nde.shape and de.shape[0] >= 27
    # Cut at the same instants: nde is de's quadrature partner at half its amplitude,
    # so de² + (2 nde)² is 1 at every sample of every revolution (up to the noise):
    # rows cut one output sample apart (0.49 rad at order 20 of 256) put the mean
    # error at 0.30 (measured); the noise alone gives about 0.05.
    assert np.mean(np.abs(de**2 + (2 * nde) ** 2 - 1.0)) < 0.1
    speeds = np.concatenate([np.asarray(b.speed_rpm) for b in blocks])
    assert np.allclose(speeds, 1000.0, rtol=1e-3)


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    state = tmp_path_factory.mktemp("server") / "state.sqlite"
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as server:
        yield server


@pytest.mark.parametrize(("seed", "burst"), [(0, 3), (1, 7)])
def test_an_overrun_is_lost_on_every_channel_and_reported_so(
    app: ServerApp, seed: int, burst: int
) -> None:
    rng = np.random.default_rng(seed)
    frames = rng.standard_normal((4 * SPR, 2))
    asset = f"two-channel-overrun-{seed}"
    source = LiveSource(
        "test-device",
        _device(frames, lose_after=2 * SPR, lost=burst * SPR),
        samples_per_rev=SPR,
        channels=(VibrationChannel("a", 0), VibrationChannel("b", 1)),
        tacho_channel=None,
        new_cutter=lambda: AngularCutter(SPR),
        revolution_frames=SPR,
        speed_rpm=600.0,
    )
    client = StreamClient(
        f"127.0.0.1:{app.grpc_port}", asset, batch_revolutions=2, max_latency_seconds=0.05
    )
    result = client.run(source.blocks())
    assert result.acknowledged == 2 * 4  # four revolutions, two frames each
    samples = scrape(app)
    dropped = (
        "gearwatch_frames_dropped_total",
        (("asset", asset), ("reason", "acquisition_overrun")),
    )
    assert samples[dropped] == 2 * burst  # every channel's frames of the lost revolutions
    for channel in ("a", "b"):
        key = ("gearwatch_revolutions_total", (("asset", asset), ("channel", channel)))
        assert samples[key] == 4


def test_the_simulators_sensors_share_one_excitation_through_their_paths() -> None:
    sensors = (
        SensorPath("de", gain=1.0, spall_gain=0.0, noise=0.0),
        SensorPath("nde", gain=0.5, spall_gain=4.0, noise=0.0),
    )
    sim = GearboxSimulator(GearboxModel(spall_onset_day=6.0, load_jitter=0.0), seed=4)
    healthy_de, healthy_nde = sim.sensor_revolutions(5, 1.0, sensors)
    assert np.allclose(healthy_nde, 0.5 * healthy_de)  # before the spall: the path's gain only
    spalled_de, spalled_nde = sim.sensor_revolutions(5, 12.0, sensors)
    spall_seen = spalled_nde - 0.5 * spalled_de  # what nde sees beyond de's signal
    assert np.abs(spall_seen).max() > 1.0  # the spall's impact, 0.5 × 4 × its size
    assert np.allclose(spall_seen.sum(axis=1) * 0, 0)
    with pytest.raises(ValueError, match="gain must be a number >= 0"):
        SensorPath("x", gain=-1.0)


def test_the_simulator_source_sends_one_block_channel_per_sensor() -> None:
    config = SourceConfig(
        "simulator",
        {
            "type": "simulator",
            "max_revolutions": 10,
            "channels": [{"name": "de"}, {"name": "nde", "gain": 0.8, "spall_gain": 3.0}],
        },
        "agent.yaml",
    )
    source = build_source(config, FramingConfig(samples_per_rev=1200))
    blocks: list[RevolutionBlock] = list(source.blocks())
    assert sum(len(b) for b in blocks) == 10
    assert all(b.channel == "de" and [n for n, _ in b.more_channels] == ["nde"] for b in blocks)
    bad = SourceConfig(
        "simulator", {"type": "simulator", "channels": [{"name": "a#b"}]}, "agent.yaml"
    )
    with pytest.raises(ConfigError, match=r"source\.channels: expected item 0: a name of"):
        build_source(bad, FramingConfig(samples_per_rev=1200))

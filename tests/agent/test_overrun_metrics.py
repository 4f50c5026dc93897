"""An acquisition overrun travels from the ring to the server's ``frames_dropped_total``.

A real `SampleRing` overflows (a chunk larger than the ring can ever hold is
discarded whole), a real `LiveSource` counts the revolutions it held, the real
streaming client sends them as a ``Gap`` of reason ``ACQUISITION_OVERRUN``,
and a real server (`ServerApp`, over loopback gRPC) counts them under their
own reason, apart from ``buffer_full``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.acquisition import LiveSource, Piece, SampleRing
from gearwatch.agent.channels import VibrationChannel
from gearwatch.agent.stream_framing import AngularCutter
from gearwatch.agent.transport import StreamClient
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from tests.server.running import scrape

SPR = 256


class WatchedRing(SampleRing):
    """A ring that says when the agent has taken a chunk, so the device can be ahead of it."""

    def __init__(self, capacity_frames: int) -> None:
        super().__init__(capacity_frames)
        self.taken = threading.Event()

    def pop(self, timeout: float | None = None) -> Piece | None:
        piece = super().pop(timeout)
        if piece is not None:
            self.taken.set()
        return piece


def overflowing_device(
    seed: int, burst: int
) -> Callable[[], tuple[SampleRing, Callable[[], None]]]:
    """2 revolutions, then ``burst`` at once (more than the ring holds), then 2 more."""
    rng = np.random.default_rng(seed)

    def start() -> tuple[SampleRing, Callable[[], None]]:
        ring = WatchedRing(2 * SPR + SPR // 2)

        def run() -> None:
            ring.push(rng.standard_normal((2 * SPR, 1)))
            ring.taken.wait(10)
            assert not ring.push(rng.standard_normal((burst * SPR, 1)))  # cannot fit: lost
            ring.push(rng.standard_normal((2 * SPR, 1)))
            ring.close()

        threading.Thread(target=run, daemon=True).start()
        return ring, ring.close

    return start


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    state = tmp_path_factory.mktemp("server") / "state.sqlite"
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as server:
        yield server


@pytest.mark.parametrize(("seed", "burst"), [(0, 3), (1, 5), (2, 17)])
def test_a_ring_overrun_is_counted_by_the_server_as_acquisition_overrun(
    app: ServerApp, seed: int, burst: int
) -> None:
    asset = f"overrun-{seed}"
    source = LiveSource(
        "test-device",
        overflowing_device(seed, burst),
        samples_per_rev=SPR,
        channels=(VibrationChannel("", 0),),
        tacho_channel=None,
        new_cutter=lambda: AngularCutter(SPR),
        revolution_frames=SPR,
        speed_rpm=600.0,
    )
    client = StreamClient(
        f"127.0.0.1:{app.grpc_port}", asset, batch_revolutions=2, max_latency_seconds=0.05
    )
    result = client.run(source.blocks())
    assert source.ring is not None and source.ring.overrun_frames == burst * SPR
    assert result.overruns == burst and result.acknowledged == 4
    samples = scrape(app)
    dropped = (
        "gearwatch_frames_dropped_total",
        (("asset", asset), ("reason", "acquisition_overrun")),
    )
    assert samples[dropped] == burst
    full = ("gearwatch_frames_dropped_total", (("asset", asset), ("reason", "buffer_full")))
    assert samples.get(full, 0.0) == 0.0
    assert samples[("gearwatch_revolutions_total", (("asset", asset),))] == 4

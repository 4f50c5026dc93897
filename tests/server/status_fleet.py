"""A real server with a small simulated fleet, for the status page's tests.

One gearbox spalls from day 6 (its gear detectors flag it), the others stay
healthy; every revolution travels over real gRPC (`RawStream`) into a real
`ServerApp`. The status page samples only when a test says so
(`StatusPage.sample`): the sampling thread's interval is an hour.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from tests.server.test_grpc_service import RawStream, frame

FAULTY = "gearbox-faulty"
HEALTHY = ("gearbox-a", "gearbox-b")
DETECTORS = ("gear_health", "fm4")


def fleet_config(state: Path, **changes: Any) -> Any:
    """Loopback ports, gear_health and fm4 (20 teeth), 50 revolutions of learning."""
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    pipeline = PipelineConfig(
        detectors=tuple(DetectorSpec(name, name, {"teeth": 20}) for name in DETECTORS),
        learn_revolutions=50,
    )
    return dataclasses.replace(config, default_pipeline=pipeline, **changes)


def feed(app: ServerApp, asset: str, model: GearboxModel, *, seed: int, days: int = 8) -> None:
    """``days`` simulated days of 50 revolutions for ``asset``, in batches of 10."""
    stream = RawStream(f"127.0.0.1:{app.grpc_port}")
    try:
        stream.hello(asset)
        sim = GearboxSimulator(model, seed=seed)
        seq = 0
        for day in range(1, days + 1):
            revolutions = sim.revolutions(50, float(day))
            for start in range(0, 50, 10):
                frames = [frame(seq + i, asset, revolutions[start + i]) for i in range(10)]
                assert not stream.batch(*frames).rejections
                seq += 10
    finally:
        stream.close()


@contextmanager
def fleet_server(
    state: Path, *, seed: int = 0, healthy: Sequence[str] = HEALTHY, **changes: Any
) -> Iterator[ServerApp]:
    """A running server that took the fleet's life; one sample of the status page taken."""
    app = ServerApp(
        fleet_config(state, **changes),
        registry=CollectorRegistry(),
        host=PluginHost(autoload=False),
        status_sample_seconds=3600.0,
    )
    with app:
        feed(app, FAULTY, GearboxModel(), seed=seed)
        for i, asset in enumerate(healthy):
            feed(app, asset, GearboxModel(spall_onset_day=None), seed=seed + 1 + i)
        assert app.status_page is not None
        app.status_page.sample()
        yield app

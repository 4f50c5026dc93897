"""The simulated fleet the server benchmarks start from: pipelines, revolutions, learned state.

Every server benchmark measures monitoring, the phase a gearbox spends its
life in. Learning over the wire first would cost minutes at thousands of
assets (and learning-phase commits carry the learning buffers, which is not
the steady state), so the store is seeded instead: one asset is taught through
the real `Ingest` in-process, and its committed state is copied to every asset
of the fleet in one transaction. The server then restores them at start, as
after a restart, and every asset monitors from its first frame.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import _noop_plugin
import numpy as np
from numpy.typing import NDArray
from prometheus_client import CollectorRegistry

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.config import ServerConfig, load_server_config
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.record_codec import encode_record
from gearwatch.server.state import AssetState
from gearwatch.server.store import SqliteStateStore

__all__ = [
    "PIPELINES",
    "SAMPLES_PER_REV",
    "asset_names",
    "plugin_host",
    "revolutions",
    "seed_store",
    "server_config",
]

SAMPLES_PER_REV = 1200
"""The paper's bench: 1200 samples per pinion revolution."""

PIPELINES: dict[str, PipelineConfig] = {
    "all": DEFAULT_PIPELINE,
    "optimal_filter": PipelineConfig((DetectorSpec("optimal_filter", "optimal_filter"),)),
    "noop": PipelineConfig((DetectorSpec("noop", "noop"),)),
}
"""The default pipeline (four detectors), the paper's detector alone, and the no-op baseline."""

_TEACH_REVOLUTIONS = 64
"""Revolutions the template asset sees: the 50 it learns on, then a few monitored."""


def plugin_host() -> PluginHost:
    """The built-in detectors plus ``noop``; no third-party plugin changes the figures."""
    return PluginHost(autoload=False, extra_plugins=[_noop_plugin])


def server_config(state: Path, pipeline: str, max_workers: int = 64) -> ServerConfig:
    """A loopback server configuration serving every asset with ``pipeline``.

    ``max_workers`` is the number of agent streams the benchmark opens (the
    name is the sync server's, whose streams each held a pool thread): the
    stream and asset caps are raised to it where the defaults (2,000) are lower,
    so a 5,000-asset fleet is admitted.
    """
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    assets = max(max_workers, config.admission.max_assets)
    admission = dataclasses.replace(config.admission, max_assets=assets)
    grpc = dataclasses.replace(config.grpc, max_streams=assets)
    return dataclasses.replace(
        config, grpc=grpc, admission=admission, default_pipeline=PIPELINES[pipeline]
    )


def asset_names(count: int) -> list[str]:
    """``gearbox-00000``, ``gearbox-00001``, ...: ids that sort in fleet order."""
    return [f"gearbox-{i:05d}" for i in range(count)]


def revolutions(count: int, *, seed: int = 1) -> NDArray[np.float32]:
    """``count`` healthy simulated revolutions in float32, the precision they travel in."""
    simulator = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
    return simulator.revolutions(count, day=1.0).astype(np.float32)


def _template_state(pipeline: str) -> tuple[int, AssetState, int]:
    """Teach one asset through the real `Ingest`; return its last sequence, state, revolutions."""
    samples = revolutions(_TEACH_REVOLUTIONS).astype(np.float64)
    now = time.time()
    frames = [
        ValidFrame(
            asset="template",
            sequence=i,
            timestamp=now,
            speed_rpm=1000.0,
            samples=row,
        )
        for i, row in enumerate(samples)
    ]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "template.sqlite"
        with SqliteStateStore(path) as store:
            config = server_config(path, pipeline)
            ingest = Ingest(config, store, ServerMetrics(CollectorRegistry()), plugin_host())
            ingest.apply("template", frames)
            record = store.load("template")
    assert record is not None and record.state is not None
    assert record.last_sequence is not None
    return record.last_sequence, record.state, record.revolutions


def seed_store(path: Path, pipeline: str, assets: Sequence[str]) -> int:
    """Create the store ``path`` holding every asset of ``assets`` learned and monitoring.

    The rows are written in one transaction (one fsync for the fleet, where
    `SqliteStateStore.commit` would take one per asset); the store's own
    schema is created by `SqliteStateStore` first and read back at the end,
    so a change of schema fails here rather than measuring a broken store.

    Returns
    -------
    int
        The bytes of persisted state per asset (its row and parts, as the store writes them).
    """
    last_sequence, state, revolutions_done = _template_state(pipeline)
    states = {asset: dataclasses.replace(state, asset=asset) for asset in assets}
    with SqliteStateStore(path) as store:
        store.commit_many(
            (asset, last_sequence, states[asset], revolutions_done) for asset in assets
        )
    if assets:
        with SqliteStateStore(path) as store:
            record = store.load(assets[0])
        if record is None or record.state != states[assets[0]]:
            raise RuntimeError(f"{path}: the seeded state does not read back")
    encoded = encode_record(state)
    return len(encoded.text) + sum(len(body) for body, _ in encoded.parts.values())

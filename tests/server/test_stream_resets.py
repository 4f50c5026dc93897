"""Must-show: 100 stream resets in a row; every agent resumes from the last committed number.

Four agents (streaming clients with disk buffers, in threads) send through a
`gearwatch.tools.soak.link.FlakyLink` relay to a real server (in one
process, gRPC carries their streams over one shared connection, so each cut
resets all four at once, as a link shared by four agent boxes). The test cuts
every connection 100 times, each time once every agent has resumed and got
fresh revolutions committed. The server's ingest is observed (not changed):
on each stream, the first frame applied after the Welcome is the number right
after the committed position the Welcome announced. Afterwards: nothing
rejected, every revolution applied exactly once (revolutions_total = sent,
committed = sent - 1), and the detector state equals an offline replay.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.disk_buffer import DiskBuffer
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import Backoff, StreamClient, TransportResult
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.tools.soak.check import check_asset
from gearwatch.tools.soak.link import FlakyLink

pytestmark = pytest.mark.integration

ASSETS = [f"gb-{i}" for i in range(4)]
RESETS = 100
WAIT = 20.0


class Observer:
    """Records each Welcome and each frame applied, per asset.

    An asset has one stream at a time (the admission's rule), and a new one
    is admitted only once the last batch of the old one is over, so per
    asset the events are each stream's Welcome followed by its batches.
    Batches run on any thread of the server's batch pool, so the asset, not
    the thread, tells the streams apart.
    """

    def __init__(self) -> None:
        self.events: list[tuple[str, str, int | None]] = []
        self.epoch = 0  # cuts so far
        self._opened: dict[str, int] = {}  # asset -> epoch its current stream opened in
        self.applied_since: dict[str, int] = dict.fromkeys(ASSETS, 0)
        self._lock = threading.Lock()

    def cut(self) -> None:
        """From now on only streams opened after this cut count as resumed."""
        self.epoch += 1
        self.applied_since = dict.fromkeys(ASSETS, 0)

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        open_assets, apply = Ingest.open_assets, Ingest.apply

        def observed_open(ingest: Ingest, assets: Sequence[str]) -> dict[str, int | None]:
            positions = open_assets(ingest, assets)
            with self._lock:
                for asset in assets:
                    self._opened[asset] = self.epoch
                    self.events.append(("welcome", asset, positions[asset]))
            return positions

        def observed_apply(ingest: Ingest, asset: str, frames: Sequence[ValidFrame]) -> int:
            with self._lock:
                self.events.append(("apply", asset, frames[0].sequence))
            position = apply(ingest, asset, frames)
            if self._opened.get(asset) == self.epoch:
                self.applied_since[asset] += 1
            return position

        monkeypatch.setattr(Ingest, "open_assets", observed_open)
        monkeypatch.setattr(Ingest, "apply", observed_apply)

    def resumptions(self) -> list[tuple[int | None, int]]:
        """(committed in the Welcome, first frame applied after it) for every stream."""
        pairs, welcomed = [], {}
        for kind, asset, value in self.events:
            if kind == "welcome":
                welcomed[asset] = value
            elif asset in welcomed:
                pairs.append((welcomed.pop(asset), value))
        assert all(first is not None for _, first in pairs)
        return [(c, int(f)) for c, f in pairs if f is not None]


def source(pool: np.ndarray, done: threading.Event, produced: list[int]) -> Iterator[Any]:
    """One revolution every 10 ms until ``done``; ``produced`` counts them."""
    i = 0
    while not done.is_set():
        row = pool[i % pool.shape[0]][None, :].astype(np.float64)
        yield RevolutionBlock(row, np.array([1.7e9 + i / 100]), 1000.0)
        i += 1
        produced[0] = i
        time.sleep(0.01)


def wait_until(condition: Any, describe: Any) -> None:
    """Poll ``condition`` (bounded by WAIT); on timeout fail with ``describe()``."""
    deadline = time.monotonic() + WAIT
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {describe()}")
        time.sleep(0.005)


def test_100_stream_resets_in_a_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    observer = Observer()
    observer.install(monkeypatch)
    config_file = tmp_path / "server.yaml"
    config_file.write_text("default_pipeline: {learn_revolutions: 30}\n")
    config = load_server_config(
        config_file,
        {
            "grpc_listen": "127.0.0.1:0",
            "metrics_listen": "127.0.0.1:0",
            "state": tmp_path / "state.sqlite",
        },
    )
    pools = {
        asset: GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
        .revolutions(61, 1.0)
        .astype(np.float32)
        for seed, asset in enumerate(ASSETS)
    }
    done = threading.Event()
    produced = {asset: [0] for asset in ASSETS}
    results: dict[str, TransportResult | BaseException] = {}
    app = ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False))
    buffers = [DiskBuffer(tmp_path / a, max_bytes=1 << 24, owner=a) for a in ASSETS]
    with app, FlakyLink(("127.0.0.1", app.grpc_port)) as link:
        clients = {
            asset: StreamClient(
                f"127.0.0.1:{link.port}",
                asset,
                batch_revolutions=8,
                max_latency_seconds=0.02,
                connect_timeout_seconds=WAIT,
                backoff=Backoff(base=0.01, cap=0.05, rng=random.Random(seed)),
                store=buffer,
            )
            for seed, (asset, buffer) in enumerate(zip(ASSETS, buffers, strict=True))
        }

        def run(asset: str) -> None:
            try:
                results[asset] = clients[asset].run(source(pools[asset], done, produced[asset]))
            except BaseException as exc:
                results[asset] = exc

        threads = [threading.Thread(target=run, args=(a,), daemon=True) for a in ASSETS]
        for thread in threads:
            thread.start()
        for _ in range(RESETS):
            wait_until(
                lambda: link.stats.live > 0 and all(n > 0 for n in observer.applied_since.values()),
                lambda: f"every agent to resume ({link.stats}, {observer.applied_since})",
            )
            observer.cut()
            link.cut()
        done.set()
        for thread in threads:
            thread.join(WAIT)
        assert not any(t.is_alive() for t in threads)
        assert link.stats.cuts == RESETS
    for buffer in buffers:
        buffer.close()

    for asset in ASSETS:
        result = results[asset]
        assert isinstance(result, TransportResult), result
        assert result.rejected_total == 0 and result.unacknowledged == 0
        assert result.reconnects >= RESETS
        assert result.sent == produced[asset][0] == result.acknowledged
    resumptions = observer.resumptions()
    assert len(resumptions) >= RESETS * len(ASSETS)
    assert [(c, f) for c, f in resumptions if f != (0 if c is None else c + 1)] == []

    with SqliteStateStore(config.state.path) as store:
        records = store.load_all()
    for asset in ASSETS:
        check = check_asset(
            records[asset],
            produced[asset][0],
            asset=asset,
            pool=pools[asset],
            pipeline=config.default_pipeline,
        )
        assert check.ok, (check, check.differences and check.differences[:5])

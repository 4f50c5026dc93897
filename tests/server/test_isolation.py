"""A detector that raises or hangs on one asset leaves the others alone.

The issue's rule: detector work must not stall the stream of another asset;
a detector that raises is isolated, logged and counted. Both are checked
against the real server (ingest, store, metrics) with in-process plugins.
"""

from __future__ import annotations

import threading
import time
import types
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.plugins import Block, DetectorRegistry, DirectScoreDetector, Scores, hookimpl
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.v1 import ingest_pb2
from tests.server.test_grpc_service import RawStream, frame

RELEASE = threading.Event()
ENTERED = threading.Event()
HUNG = threading.Semaphore(0)
"""Released once by each call that starts hanging."""


class _Hanging(DirectScoreDetector):
    kind = "hanging"

    def score_block(self, block: Block) -> Scores:
        if self.phase.value == "monitoring":
            ENTERED.set()
            HUNG.release()
            assert RELEASE.wait(30), "never released"
        return block.std(axis=1) + 1.0, {}


class _Raising(DirectScoreDetector):
    kind = "raising"

    def score_block(self, block: Block) -> Scores:
        if self.phase.value == "monitoring":
            raise RuntimeError("boom")
        return block.std(axis=1) + 1.0, {}


@hookimpl
def gearwatch_register_detectors(register: DetectorRegistry) -> None:
    register("hanging", _Hanging)
    register("raising", _Raising)


PLUGIN = types.SimpleNamespace(
    __name__="isolation_plugin", gearwatch_register_detectors=gearwatch_register_detectors
)


@pytest.fixture
def app(tmp_path: Path) -> Iterator[ServerApp]:
    config = tmp_path / "server.yaml"
    config.write_text(
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: '{tmp_path / 'state.sqlite'}'}}\n"
        "default_pipeline: {learn_revolutions: 2, detectors: [kurtosis]}\n"
        "assets:\n"
        "  slow: {detectors: [hanging, kurtosis]}\n"
        "  broken: {detectors: [raising, kurtosis]}\n"
        "  fast: {}\n"
    )
    RELEASE.clear()
    ENTERED.clear()
    host = PluginHost(autoload=False, extra_plugins=[PLUGIN])
    server = ServerApp(load_server_config(config), registry=CollectorRegistry(), host=host)
    with server:
        yield server
    RELEASE.set()


def _frames(asset: str, first: int, count: int) -> list[ingest_pb2.Frame]:
    rng = np.random.default_rng(first)
    return [frame(first + i, asset, rng.standard_normal(64)) for i in range(count)]


def test_a_hanging_detector_does_not_stall_another_assets_stream(app: ServerApp) -> None:
    target = f"127.0.0.1:{app.grpc_port}"
    slow, fast = RawStream(target), RawStream(target)
    try:
        slow.hello("slow")
        fast.hello("fast")
        assert not slow.batch(*_frames("slow", 0, 2)).rejections  # learning: no hang yet
        # monitoring: the detector hangs on this batch
        slow.send(
            ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=_frames("slow", 2, 1)))
        )
        assert ENTERED.wait(10), "the slow detector was never reached"
        for first in (0, 4, 8):  # the other asset's stream goes on meanwhile
            ack = fast.batch(*_frames("fast", first, 4))
            assert [(p.asset, p.committed_sequence) for p in ack.committed] == [("fast", first + 3)]
        RELEASE.set()
        ack = slow.recv().ack
        assert [(p.asset, p.committed_sequence) for p in ack.committed] == [("slow", 2)]
    finally:
        RELEASE.set()
        slow.close()
        fast.close()


def test_a_raising_detector_is_isolated_logged_and_counted(
    app: ServerApp, caplog: pytest.LogCaptureFixture
) -> None:
    stream = RawStream(f"127.0.0.1:{app.grpc_port}")
    try:
        stream.hello("broken")
        stream.batch(*_frames("broken", 0, 2))
        ack = stream.batch(*_frames("broken", 2, 3))  # the raising detector now monitors
        assert not ack.rejections
        assert [(p.asset, p.committed_sequence) for p in ack.committed] == [("broken", 4)]
    finally:
        stream.close()
    assert app.ingest is not None
    (status,) = [a for a in app.ingest.status() if a.asset == "broken"]
    kurtosis = next(d for d in status.detectors if d.name == "kurtosis")
    assert kurtosis.phase == "monitoring"  # the healthy detector carried on
    assert "detector raising failed" in caplog.text and "boom" in caplog.text
    with urllib.request.urlopen(f"http://127.0.0.1:{app.metrics_port}/metrics") as response:
        text = response.read().decode()
    assert 'gearwatch_detector_errors_total{asset="broken",detector="raising"} 1.0' in text


WORKERS = 2
DEADLINE = 1.0


@pytest.fixture
def hung_app(tmp_path: Path) -> Iterator[ServerApp]:
    """A server with 2 detector workers, a 1 s deadline, 2 hanging assets and a healthy one."""
    config = tmp_path / "server.yaml"
    hung = "".join(f"  hung-{i}: {{detectors: [hanging, kurtosis]}}\n" for i in range(WORKERS))
    config.write_text(
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: '{tmp_path / 'state.sqlite'}'}}\n"
        "default_pipeline: {learn_revolutions: 2, detectors: [kurtosis]}\n"
        f"assets:\n{hung}  healthy: {{}}\n"
    )
    RELEASE.clear()
    while HUNG.acquire(blocking=False):
        pass
    host = PluginHost(autoload=False, extra_plugins=[PLUGIN])
    server = ServerApp(
        load_server_config(config),
        registry=CollectorRegistry(),
        host=host,
        detector_deadline=DEADLINE,
        detector_workers=WORKERS,
    )
    with server:
        yield server
    RELEASE.set()


def _timed_batch(stream: RawStream, asset: str, first: int) -> tuple[float, list[tuple[str, int]]]:
    started = time.monotonic()
    ack = stream.batch(*_frames(asset, first, 2))
    return time.monotonic() - started, [(p.asset, p.committed_sequence) for p in ack.committed]


def test_as_many_hung_assets_as_workers_leave_a_healthy_asset_acknowledged(
    hung_app: ServerApp, caplog: pytest.LogCaptureFixture
) -> None:
    target = f"127.0.0.1:{hung_app.grpc_port}"
    names = [f"hung-{i}" for i in range(WORKERS)]
    hung = {name: RawStream(target) for name in names}
    healthy = RawStream(target)
    try:
        healthy.hello("healthy")
        for name, stream in hung.items():
            stream.hello(name)
            assert not stream.batch(*_frames(name, 0, 2)).rejections  # learning: no hang
        for name, stream in hung.items():  # monitoring: every worker hangs
            stream.send(
                ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=_frames(name, 2, 2)))
            )
        for _ in names:
            assert HUNG.acquire(timeout=10), "a hanging detector was never reached"

        waited, committed = _timed_batch(healthy, "healthy", 0)  # queued behind both
        assert committed == [("healthy", 1)] and waited < DEADLINE + 1.5
        for name, stream in hung.items():  # acked after one deadline, without the hung detector
            ack = stream.recv().ack
            assert [(p.asset, p.committed_sequence) for p in ack.committed] == [(name, 3)]

        for first in (2, 4, 6):  # the hung calls still run, the workers were replaced
            waited, committed = _timed_batch(healthy, "healthy", first)
            assert committed == [("healthy", first + 1)] and waited < DEADLINE / 2
        waited, committed = _timed_batch(hung["hung-0"], "hung-0", 4)
        assert committed == [("hung-0", 5)] and waited < DEADLINE / 2  # quarantined: skipped
    finally:
        RELEASE.set()
        for stream in (*hung.values(), healthy):
            stream.close()
    assert hung_app.ingest is not None
    status = {a.asset: a for a in hung_app.ingest.status()}
    kurtosis = next(d for d in status["hung-0"].detectors if d.name == "kurtosis")
    assert kurtosis.phase == "monitoring"  # the healthy detector of a hung asset carried on
    assert caplog.text.count("asset hung-0: detector hanging overran") == 1  # logged once
    with urllib.request.urlopen(f"http://127.0.0.1:{hung_app.metrics_port}/metrics") as response:
        text = response.read().decode()
    for name in names:
        assert f'gearwatch_detector_errors_total{{asset="{name}",detector="hanging"}} 1.0' in text

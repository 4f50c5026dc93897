"""On a shared store a replica counts against its asset cap only the assets it holds now.

A replica of a shared PostgreSQL store holds an asset while its stream is
open (`gearwatch.server.ingest.Ingest.release`); when the stream ends the
admission forgets it too (`StreamAdmission.forget`). Otherwise every
failover would leave the asset counted on each replica it ever reached, and
a fleet moving between replicas would in time be refused ``too_many_assets``
everywhere. Real parts: a throwaway PostgreSQL cluster, a `ServerApp`, real
gRPC streams.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.common.wire import ASSET_METADATA_KEY
from gearwatch.server.app import ServerApp
from gearwatch.server.config import AdmissionConfig, load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.stream_admission import StreamAdmission
from gearwatch.v1 import ingest_pb2
from tests.server.postgres_cluster import postgres_cluster, postgres_url
from tests.server.test_grpc_service import RawStream
from tests.server.test_shared_failover import PIPELINE

__all__ = ["postgres_cluster", "postgres_url"]  # fixtures

CAP = 2


@pytest.fixture
def replica(
    postgres_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[ServerApp]:
    """One replica of a fresh database whose asset cap is `CAP`."""
    monkeypatch.chdir(tmp_path)
    config = load_server_config(
        None,
        {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": postgres_url},
    )
    config = dataclasses.replace(
        config,
        default_pipeline=PIPELINE,
        admission=AdmissionConfig(max_assets=CAP, max_assets_per_identity=CAP),
    )
    app = ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False))
    app.start()
    try:
        yield app
    finally:
        app.stop(grace=0.0)


def _frame(asset: str, sequence: int, rng: np.random.Generator) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=256,
        speed_rpm=1000.0,
        timestamp_unix_nano=1_700_000_000_000_000_000 + sequence * 60_000_000,
        samples=rng.standard_normal(256).astype("<f4").tobytes(),
    )


def _commit_one(app: ServerApp, asset: str, rng: np.random.Generator) -> None:
    """Open a stream of ``asset``, commit one revolution, close it."""
    stream = RawStream(f"127.0.0.1:{app.grpc_port}", ((ASSET_METADATA_KEY, asset),))
    try:
        stream.hello(asset)
        ack = stream.batch(_frame(asset, 0, rng))
        assert not ack.rejections, ack.rejections
    finally:
        stream.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_assets_whose_streams_ended_do_not_fill_the_cap(replica: ServerApp, seed: int) -> None:
    rng = np.random.default_rng(seed)
    count = 3 * CAP + int(rng.integers(0, 3))
    for i in range(count):  # one at a time: never more than one held
        _commit_one(replica, f"gb-{seed}-{i}", rng)


def test_the_cap_still_counts_the_assets_held_now(replica: ServerApp) -> None:
    rng = np.random.default_rng(7)
    held = [
        RawStream(f"127.0.0.1:{replica.grpc_port}", ((ASSET_METADATA_KEY, f"held-{i}"),))
        for i in range(CAP)
    ]
    try:
        for i, stream in enumerate(held):
            stream.hello(f"held-{i}")
            assert not stream.batch(_frame(f"held-{i}", 0, rng)).rejections
        one_more = RawStream(f"127.0.0.1:{replica.grpc_port}", ((ASSET_METADATA_KEY, "extra"),))
        try:
            with pytest.raises(grpc.RpcError) as refused:
                one_more.hello("extra")
            assert refused.value.code() is grpc.StatusCode.RESOURCE_EXHAUSTED
        finally:
            one_more.close()
    finally:
        for stream in held:
            stream.close()


def test_forget_gives_the_creating_identity_its_count_back() -> None:
    admission = StreamAdmission(max_assets=10, max_assets_per_identity=1)
    lease = admission.admit(["a"], "plant-1")
    lease.created("a")
    assert not admission.forget("a")  # still streaming: kept
    lease.release()
    assert admission.exists("a") and admission.forget("a")
    assert not admission.exists("a") and not admission.forget("a")
    admission.admit(["b"], "plant-1").release()  # the identity may create one again

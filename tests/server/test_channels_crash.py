"""Exactly once across channels: kill -9 a real server mid-stream of a two-channel asset.

A real ``gearwatch-server`` process with its SQLite state; the client plays the
agent's part (after a lost ack it resends everything above the Welcome's
position, as an agent does). Two channels, one frame
each per revolution, numbered consecutively per asset, one revolution a batch.
The server is killed with SIGKILL right after a batch is sent, before its ack
is read, so the kill lands before, during or after that batch's commit; the
sweep moves the kill point through learning and monitoring. Afterwards each
channel's row is at the asset's position, has applied every revolution once,
and its detector state equals an offline replay of its own revolutions
(`gearwatch.tools.soak.check`): every channel of a batch committed in one
transaction, or none.
"""

from __future__ import annotations

from pathlib import Path

import grpc
import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.config import load_server_config
from gearwatch.server.store import SqliteStateStore
from gearwatch.tools.soak.check import check_asset
from gearwatch.tools.soak.processes import ServerProcess, free_port
from gearwatch.v1 import ingest_pb2
from tests.server.test_grpc_service import RawStream, positions

pytestmark = pytest.mark.integration

COUNT = 60  # revolutions per channel
LEARN = 30
CHANNELS = ("de", "nde")
NS = 10**9


def _pools() -> dict[str, np.ndarray]:
    """Each channel's revolutions: two sensors of one gearbox, different noise and path."""
    return {
        channel: GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
        .revolutions(COUNT, 1.0)
        .astype(np.float32)
        for seed, channel in enumerate(CHANNELS)
    }


def _batch(rev: int, pools: dict[str, np.ndarray]) -> list[ingest_pb2.Frame]:
    """Revolution ``rev`` of every channel: sequences 2 rev and 2 rev + 1."""
    return [
        ingest_pb2.Frame(
            asset="rig",
            channel=channel,
            sequence=len(CHANNELS) * rev + k,
            samples_per_rev=pools[channel].shape[1],
            timestamp_unix_nano=(1_700_000_000 + rev) * NS,
            samples=pools[channel][rev].astype("<f4").tobytes(),
        )
        for k, channel in enumerate(CHANNELS)
    ]


def _stream_from(server: ServerProcess, pools: dict[str, np.ndarray], stop: int | None) -> int:
    """Hello, resend from the Welcome's position as an agent does, stream up to ``stop``.

    With ``stop`` the batch of revolution ``stop`` is sent and the server killed
    before its ack is read; returns the revolution the stream resumed from.
    """
    stream = RawStream(f"127.0.0.1:{server.port}")
    try:
        position = positions(stream.hello("rig"))["rig"]
        resume = 0 if position is None else (position + 1) // len(CHANNELS)
        for rev in range(resume, COUNT if stop is None else stop):
            ack = stream.batch(*_batch(rev, pools))
            assert not ack.rejections, ack
            assert positions(ack)["rig"] == len(CHANNELS) * (rev + 1) - 1
        if stop is not None:
            stream.send(
                ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=_batch(stop, pools)))
            )
            server.kill9()
            with pytest.raises((grpc.RpcError, AssertionError)):
                stream.recv()  # the ack may or may not have left: the kill decides
        return resume
    finally:
        stream.close()


@pytest.mark.parametrize("kill_at", [3, LEARN - 1, LEARN, 47])
def test_kill_9_mid_stream_commits_every_channel_exactly_once(tmp_path: Path, kill_at: int) -> None:
    config = tmp_path / "server.yaml"
    config.write_text(f"default_pipeline: {{learn_revolutions: {LEARN}}}\n")
    state, port = tmp_path / "state.sqlite", free_port()
    pools = _pools()
    first = ServerProcess(port, state, config, tmp_path / "server-1.log")
    second = ServerProcess(port, state, config, tmp_path / "server-2.log")
    try:
        first.start_serving()
        _stream_from(first, pools, kill_at)
        with SqliteStateStore(state) as store:  # what the kill left: one position for all
            left = {key: store.load(key) for key in store.assets()}
        sequences = {r.last_sequence for r in left.values() if r is not None}
        assert len(sequences) == 1, left
        second.start_serving()
        resumed = _stream_from(second, pools, None)
        assert resumed in (kill_at, kill_at + 1)
        assert second.terminate() == 0
    finally:
        for process in (first, second):
            if process.alive():
                process.kill9()
    with SqliteStateStore(state) as store:
        records = store.load_all()
    assert sorted(records) == ["rig", "rig#de", "rig#nde"]
    pipeline = load_server_config(config).default_pipeline
    for channel in CHANNELS:
        key = f"rig#{channel}"
        check = check_asset(records[key], COUNT, asset=key, pool=pools[channel], pipeline=pipeline)
        assert (check.committed, check.applied) == (len(CHANNELS) * COUNT - 1, COUNT), check
        assert (check.lost, check.duplicated) == (0, 0), check
        assert check.differences == (), check.differences[:5]
    assert records["rig"].last_sequence == len(CHANNELS) * COUNT - 1
    assert records["rig"].revolutions == 0  # no default-channel frame ever came

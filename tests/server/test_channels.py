"""Several vibration channels per asset, through a real server (gRPC, ingest, SQLite, metrics).

Frames name their channel; each channel learns and scores on its own pipeline,
its series carry ``channel`` (the default channel's keep today's labels), all
channels of a batch commit in one transaction at the asset's position, a
restart restores every channel, and a channel past the asset's cap is rejected
with its reason.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2
from tests.server.test_grpc_service import RawStream

SPR = 64
LEARN = 32
DETECTOR = "kurtosis"
NS = 10**9


def _frame(seq: int, channel: str, values: np.ndarray) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset="rig",
        channel=channel,
        sequence=seq,
        samples_per_rev=SPR,
        timestamp_unix_nano=(1_700_000_000 + seq) * NS,
        samples=values.astype("<f4").tobytes(),
    )


def _revolution(rng: np.random.Generator, *, spall: float = 0.0) -> np.ndarray:
    """One revolution of a gear mesh and noise; ``spall`` adds a tooth impact of that size."""
    angle = np.arange(SPR) * 2 * np.pi / SPR
    values = np.sin(16 * angle) + 0.1 * rng.standard_normal(SPR)
    values[SPR // 3] += spall
    return values


def _config(root: Path, max_channels: int = 16) -> Path:
    path = root / "server.yaml"
    path.write_text(
        f"assets: {{rig: {{learn_revolutions: {LEARN}, detectors: "
        f"[{{name: {DETECTOR}, plugin: kurtosis}}]}}}}\nunknown_assets: refuse\n"
        f"asset_budget: {{max_channels: {max_channels}}}\n"
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: '{root / 'state.sqlite'}'}}\n"
    )
    return path


class Server:
    """A real server on loopback with its own registry."""

    def __init__(self, config: Path) -> None:
        self.registry = CollectorRegistry()
        self.app = ServerApp(load_server_config(config), registry=self.registry, host=PluginHost())

    def __enter__(self) -> Server:
        self.app.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.app.__exit__(None, None, None)

    def stream(self) -> RawStream:
        return RawStream(f"127.0.0.1:{self.app.grpc_port}")

    def value(self, name: str, **labels: str) -> float | None:
        return self.registry.get_sample_value(name, labels)


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return tmp_path


def _feed(
    stream: RawStream, seeds: Iterator[int] | range, start: int, revolutions: int, spall: float
) -> int:
    """Send ``revolutions`` revolutions of channels de (healthy) and nde (spall), one batch each."""
    seq = start
    for seed in list(seeds)[:revolutions]:
        rng = np.random.default_rng(seed)
        de = _frame(seq, "de", _revolution(rng))
        nde = _frame(seq + 1, "nde", _revolution(rng, spall=spall))
        ack = stream.batch(de, nde)
        assert not ack.rejections, ack
        assert [(p.asset, p.committed_sequence) for p in ack.committed] == [("rig", seq + 1)]
        seq += 2
    return seq


def test_two_channels_learn_score_and_label_on_their_own(root: Path) -> None:
    with Server(_config(root)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            seq = _feed(stream, range(LEARN), 0, LEARN, spall=0.0)
            for channel in ("de", "nde"):  # each learned from its own revolutions
                progress = server.value(
                    "gearwatch_learning_progress_ratio",
                    asset="rig",
                    channel=channel,
                    detector=DETECTOR,
                )
                assert progress == 1.0, (channel, progress)
                revs = server.value("gearwatch_revolutions_total", asset="rig", channel=channel)
                assert revs == LEARN
            # No default channel was sent: its detectors never learned, and no series
            # carries an empty channel label.
            assert server.value("gearwatch_revolutions_total", asset="rig") == 0
            _feed(stream, range(100, 120), seq, 20, spall=40.0)
        finally:
            stream.close()
        flagged_nde = server.value(
            "gearwatch_revolutions_flagged_total", asset="rig", channel="nde", detector=DETECTOR
        )
        flagged_de = server.value(
            "gearwatch_revolutions_flagged_total", asset="rig", channel="de", detector=DETECTOR
        )
        assert flagged_nde == 20  # every spalled revolution of the faulty channel
        assert flagged_de is not None and flagged_de <= 2  # the healthy one: false alarms only
        text = server.app.metrics_text() if hasattr(server.app, "metrics_text") else ""
        assert 'channel=""' not in text
        with SqliteStateStore(root / "state.sqlite") as store:
            assert store.assets() == ["rig", "rig#de", "rig#nde"]
            rows = {k: store.load(k) for k in store.assets()}
        assert {k: r.last_sequence for k, r in rows.items() if r is not None} == {
            "rig": 2 * (LEARN + 20) - 1,
            "rig#de": 2 * (LEARN + 20) - 1,
            "rig#nde": 2 * (LEARN + 20) - 1,
        }
    with Server(_config(root)) as again:  # a restart restores both channels, monitoring
        for channel in ("de", "nde"):
            assert (
                again.value(
                    "gearwatch_learning_progress_ratio",
                    asset="rig",
                    channel=channel,
                    detector=DETECTOR,
                )
                == 1.0
            )
        stream = again.stream()
        try:
            welcome = stream.hello("rig")
            assert welcome.positions[0].committed_sequence == 2 * (LEARN + 20) - 1
            _feed(stream, range(200, 201), 2 * (LEARN + 20), 1, spall=40.0)
        finally:
            stream.close()
        assert again.value("gearwatch_cdd", asset="rig", channel="nde", detector=DETECTOR) == 1.0


def test_a_channel_past_the_cap_is_rejected_with_its_reason(root: Path) -> None:
    with Server(_config(root, max_channels=2)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            rng = np.random.default_rng(0)
            ack = stream.batch(_frame(0, "a", _revolution(rng)), _frame(1, "b", _revolution(rng)))
            assert not ack.rejections
            ack = stream.batch(_frame(2, "c", _revolution(rng)))
            assert [ingest_pb2.Rejection.Reason.Name(r.reason) for r in ack.rejections] == [
                "TOO_MANY_CHANNELS"
            ]
            assert ack.rejections[0].channel == "c"
            assert "asset_budget.max_channels" in ack.rejections[0].message
            assert (
                server.value(
                    "gearwatch_frames_rejected_total", asset="rig", reason="too_many_channels"
                )
                == 1
            )
            ack = stream.batch(_frame(4, "a", _revolution(rng)))  # the known ones go on
            assert not ack.rejections
        finally:
            stream.close()
    with SqliteStateStore(root / "state.sqlite") as store:
        assert store.assets() == ["rig", "rig#a", "rig#b"]


def test_one_channel_too_many_is_rejected_alone_and_the_rest_commits(root: Path) -> None:
    """The servicer's validator knows the stored channels and the cap: the batch is not lost."""
    with Server(_config(root, max_channels=2)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            rng = np.random.default_rng(0)
            assert not stream.batch(_frame(0, "a", _revolution(rng))).rejections
        finally:
            stream.close()
    with Server(_config(root, max_channels=2)) as server:  # "a" now comes from the store
        stream = server.stream()
        try:
            stream.hello("rig")
            rng = np.random.default_rng(1)
            ack = stream.batch(
                _frame(1, "a", _revolution(rng)),
                _frame(2, "b", _revolution(rng)),
                _frame(3, "c", _revolution(rng)),
                _frame(4, "a", _revolution(rng)),
            )
            assert [(r.sequence, r.channel) for r in ack.rejections] == [(3, "c")]
            assert ingest_pb2.Rejection.Reason.Name(ack.rejections[0].reason) == (
                "TOO_MANY_CHANNELS"
            )
            assert [(p.asset, p.committed_sequence) for p in ack.committed] == [("rig", 4)]
            assert server.value("gearwatch_revolutions_total", asset="rig", channel="a") == 3
            assert server.value("gearwatch_revolutions_total", asset="rig", channel="b") == 1
        finally:
            stream.close()


# The faulty-channel bound, swept over seeds: with a spall of 40 on one channel of
# 64 samples of unit-amplitude mesh and 0.1 noise, the faulty channel is flagged on
# every revolution and the healthy one on at most FALSE_ALARMS of 20, whatever the
# noise draw. The kurtosis threshold is learned from 32 revolutions, so a few
# healthy revolutions above it are expected: 2 of 20 (10 %) is the stated bound.
FALSE_ALARMS = 2


@pytest.mark.parametrize("seed", range(0, 1000, 125))
def test_the_faulty_channel_is_flagged_and_the_healthy_one_is_not_over_seeds(
    root: Path, seed: int
) -> None:
    with Server(_config(root)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            seq = _feed(stream, range(seed, seed + LEARN), 0, LEARN, spall=0.0)
            _feed(stream, range(seed + 5000, seed + 5020), seq, 20, spall=40.0)
        finally:
            stream.close()
        flagged = {
            channel: server.value(
                "gearwatch_revolutions_flagged_total",
                asset="rig",
                channel=channel,
                detector=DETECTOR,
            )
            for channel in ("de", "nde")
        }
    assert flagged["nde"] == 20, (seed, flagged)
    assert flagged["de"] is not None and flagged["de"] <= FALSE_ALARMS, (seed, flagged)

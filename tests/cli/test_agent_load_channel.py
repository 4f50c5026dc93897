"""Load from another analog channel: ``--load-channel`` on a real agent process to a real server.

A producer pipes interleaved float32 (vibration, load) into ``gearwatch agent
--source stdin``; the server's frames carry each revolution's mean load in
``Frame.load`` (field 7).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from gearwatch.server.grpc_service import build_grpc_server
from tests.cli.test_agent import NoAdmin, Sink

pytestmark = pytest.mark.integration

SPR = 64


class LoadSink(Sink):
    """Keeps each frame's load beside its sequence number."""

    def __init__(self) -> None:
        super().__init__()
        self.loads: dict[int, float | None] = {}

    def apply(self, asset, frames):  # type: ignore[no-untyped-def]
        for frame in frames:
            self.loads[frame.sequence] = frame.load
        return super().apply(asset, frames)


@pytest.fixture
def served() -> Iterator[tuple[LoadSink, int]]:
    sink = LoadSink()
    server, _, port = build_grpc_server(sink, NoAdmin(), "127.0.0.1:0", max_workers=8)
    server.start()
    try:
        yield sink, port
    finally:
        server.stop(0).wait(10)


@pytest.mark.parametrize("seed", range(3))
def test_each_frame_carries_its_revolutions_mean_load(
    served: tuple[LoadSink, int], seed: int
) -> None:
    sink, port = served
    rng = np.random.default_rng(seed)
    revolutions = 40
    vibration = rng.standard_normal(revolutions * SPR)
    levels = rng.uniform(10.0, 90.0, revolutions)  # one load a revolution, plus noise
    load = np.repeat(levels, SPR) + rng.normal(0.0, 0.5, revolutions * SPR)
    data = np.column_stack([load, vibration]).astype("<f4").tobytes()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gearwatch.cli.main",
            "agent",
            "--server",
            f"127.0.0.1:{port}",
            "--asset",
            "gb1",
            "--source",
            "stdin",
            "--channels",
            "2",
            "--channel",
            "1",
            "--load-channel",
            "0",
            "--samples-per-rev",
            str(SPR),
            "--connect-timeout",
            "20",
        ],
        input=data,
        capture_output=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr.decode()
    assert sorted(sink.loads) == list(range(revolutions))
    expected = load.astype("<f4").astype(np.float64).reshape(revolutions, SPR).mean(axis=1)
    got = np.array([sink.loads[i] for i in range(revolutions)])
    np.testing.assert_allclose(got, expected, rtol=1e-9)


def test_a_load_channel_on_the_vibrations_channel_is_refused(served: tuple[LoadSink, int]) -> None:
    _, port = served
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "gearwatch.cli.main",
            "agent",
            "--server",
            f"127.0.0.1:{port}",
            "--asset",
            "gb1",
            "--source",
            "stdin",
            "--channels",
            "2",
            "--load-channel",
            "0",
        ],
        input=b"",
        capture_output=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert "source.load_channel: expected another channel than the vibration's and tacho's" in (
        done.stderr.decode()
    )

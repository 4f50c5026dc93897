"""The acquisition ring, the live source over it, and overruns reaching the server as gaps."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.acquisition import UNKNOWN_LOSS, LiveSource, SampleRing
from gearwatch.agent.channels import VibrationChannel
from gearwatch.agent.disk_buffer import DiskBuffer
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.stream_framing import AngularCutter
from tests.agent.test_transport_delivery import SPR, Sink, client, run_bounded, serve


def test_the_ring_discards_what_does_not_fit_and_says_so_with_the_next_chunk() -> None:
    ring = SampleRing(10)
    assert ring.push(np.zeros((6, 1)))
    assert not ring.push(np.ones((6, 1)))  # full: discarded, never waits
    assert not ring.push(np.ones((5, 1)))
    assert ring.pop(timeout=0) is not None
    assert ring.push(np.full((4, 1), 2.0), lost=3)  # the device lost 3 more
    piece = ring.pop(timeout=0)
    assert piece is not None and piece.lost == 6 + 5 + 3
    assert (ring.overrun_frames, ring.device_lost_frames, ring.overruns) == (11, 3, 1)


def test_a_loss_of_unknown_size_stays_unknown() -> None:
    ring = SampleRing(100)
    ring.push(np.zeros((1, 1)), lost=UNKNOWN_LOSS)
    ring.push(np.zeros((1, 1)))
    first, second = ring.pop(timeout=0), ring.pop(timeout=0)
    assert first is not None and first.lost == UNKNOWN_LOSS
    assert second is not None and second.lost == 0


def test_a_loss_at_the_very_end_is_still_handed_over() -> None:
    ring = SampleRing(2)
    ring.push(np.zeros((5, 1)))
    ring.close()
    piece = ring.pop(timeout=0)
    assert piece is not None and piece.lost == 5 and piece.samples.size == 0
    assert ring.pop(timeout=0) is None and ring.closed


def device(
    chunks: list[tuple[np.ndarray, int]],
) -> Callable[[], tuple[SampleRing, Callable[[], None]]]:
    """A device that pushes ``chunks`` (samples, frames lost before) from its own thread."""

    def start() -> tuple[SampleRing, Callable[[], None]]:
        ring = SampleRing(1 << 20)

        def run() -> None:
            for samples, lost in chunks:
                ring.push(samples, lost=lost)
            ring.close()

        threading.Thread(target=run, daemon=True).start()
        return ring, ring.close

    return start


def encoder_source(chunks: list[tuple[np.ndarray, int]], **options: object) -> LiveSource:
    return LiveSource(
        "test-device",
        device(chunks),
        samples_per_rev=SPR,
        channels=(VibrationChannel("", 0),),
        tacho_channel=None,
        new_cutter=lambda: AngularCutter(SPR),
        revolution_frames=SPR,
        speed_rpm=600.0,
        **options,  # type: ignore[arg-type]
    )


def revolutions(first: int, count: int, offset: int = 0) -> np.ndarray:
    """``count`` revolutions whose samples all hold their revolution's number, 2 channels."""
    values = np.repeat(np.arange(first, first + count, dtype=np.float64), SPR)[offset:]
    return np.stack([values, -values], axis=1)


def test_after_a_loss_the_cutter_restarts_and_the_lost_revolutions_are_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # 3 revolutions, then 2.5 revolutions lost, then the rest of revolution 5 and 4 more.
    chunks = [(revolutions(0, 3), 0), (revolutions(5, 5, offset=SPR // 2), SPR * 5 // 2)]
    source = encoder_source(chunks)
    with caplog.at_level(logging.WARNING):
        got = list(source.blocks())
    rows = np.concatenate([b.samples for b in got])
    assert [b.lost_before for b in got] == [0, 3]  # ceil(2.5)
    # the half revolution after the hole is no revolution: the cutter restarted there,
    # so the next rows are cut from the hole on (here: misaligned, as a real loss would be)
    assert rows.shape == (3 + 4, SPR)
    assert rows[:3, 0].tolist() == [0, 1, 2]
    assert "acquisition overrun: 160 frames lost (about 3 revolutions)" in caplog.text
    assert source.lost_revolutions == 3 and "3 revolutions" in source.problems()[0]


def test_max_revolutions_stops_the_device() -> None:
    source = encoder_source([(revolutions(0, 10), 0)], max_revolutions=4)
    assert sum(len(b) for b in source.blocks()) == 4


def numbered(count: int, lost_after: dict[int, int]) -> Iterator[RevolutionBlock]:
    """Revolutions 0.. with ``lost_after[i]`` revolutions lost after revolution ``i``."""
    lost = 0
    for i in range(count):
        rows = np.full((1, SPR), float(i))
        yield RevolutionBlock(rows, np.array([1.7e9 + i]), 1000.0, lost_before=lost)
        lost = lost_after.get(i, 0)


def test_overruns_reach_a_real_server_as_gaps_between_the_frames() -> None:
    sink = Sink()
    with serve(sink) as (port, _):
        result = run_bounded(client(port), numbered(10, {2: 3, 6: 1}))
    assert sink.gaps == [(3, 5, "acquisition_overrun"), (10, 10, "acquisition_overrun")]
    assert sink.applied == [0, 1, 2, 6, 7, 8, 9, 11, 12, 13]
    assert result.acknowledged == 10 and result.overruns == 4 and result.unacknowledged == 0


def test_overruns_kept_in_a_disk_buffer_are_reported_after_a_restart(tmp_path: Path) -> None:
    port_holder: list[int] = []
    with serve(Sink()) as (port, _):
        port_holder.append(port)
    with DiskBuffer(tmp_path, max_bytes=1 << 20, owner="gb1") as store:
        dead = client(port_holder[0], store=store, connect_timeout_seconds=0.3)
        with pytest.raises(Exception, match="cannot stream"):
            run_bounded(dead, numbered(4, {1: 2}))
        assert store.held == 6
    sink = Sink()
    with serve(sink) as (port, _), DiskBuffer(tmp_path, max_bytes=1 << 20, owner="gb1") as store:
        result = run_bounded(client(port, store=store), iter(()))
    assert sink.gaps == [(2, 3, "acquisition_overrun")]
    assert sink.applied == [0, 1, 4, 5]
    assert result.acknowledged == 4 and result.overruns == 2


def test_a_closed_ring_takes_nothing_more() -> None:
    ring = SampleRing(10)
    ring.push(np.zeros((2, 1)))
    ring.close()
    assert not ring.push(np.zeros((2, 1)))  # the device's last callbacks after a stop
    assert ring.overruns == 0 and ring.pop(timeout=0) is not None and ring.pop(timeout=0) is None


def test_a_live_source_without_tacho_stamps_the_speed_estimated_from_the_mesh() -> None:
    from gearwatch.agent.speed import mesh_speed_estimator
    from gearwatch.agent.stream_framing import EdgeCutter, SteadyEdges
    from tests.agent.test_speed import FS, simulated

    signal, true = simulated(950.0, seconds=3.0)
    chunks = [(signal[i : i + 4096, None], 0) for i in range(0, signal.size, 4096)]
    source = LiveSource(
        "test-device",
        device(chunks),
        samples_per_rev=256,
        channels=(VibrationChannel("", 0),),
        tacho_channel=None,
        new_cutter=lambda: EdgeCutter(
            256, fs=FS, edges=SteadyEdges(fs=FS, rpm=1000.0, samples_per_rev=256), measured=False
        ),
        revolution_frames=FS * 60 / 1000.0,
        speed_rpm=1000.0,
        speed=mesh_speed_estimator(fs=FS, teeth=20, rpm=1000.0, band=0.25),
    )
    speeds = [s for block in source.blocks() for s in block.speeds()]
    assert speeds[0] == 1000.0 and speeds[-1] is not None
    assert abs(speeds[-1] - true) / true < 1e-4

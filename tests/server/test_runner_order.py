"""#13.2: the detector workers take the cheapest recent call first, without starving any."""

from __future__ import annotations

import threading
import time

import pytest

from gearwatch.server.detector_runner import SECONDS_PER_SAMPLE, DetectorRunner


def _queued(runner: DetectorRunner, count: int) -> None:
    deadline = time.monotonic() + 10
    while len(runner._queue) < count and time.monotonic() < deadline:
        time.sleep(0.001)
    assert len(runner._queue) >= count


@pytest.mark.parametrize("big", [1, 3, 6])
def test_a_small_call_overtakes_large_pieces_queued_just_before(big: int) -> None:
    runner = DetectorRunner(1)
    release, order = threading.Event(), []
    try:
        blocker = threading.Thread(
            target=runner.run, args=(lambda: release.wait(10),), kwargs={"deadline": 30}
        )
        blocker.start()
        time.sleep(0.05)  # the one worker is busy
        calls = [
            threading.Thread(
                target=runner.run,
                args=(lambda i=i: order.append(f"big-{i}"),),
                kwargs={"deadline": 30, "samples": 262_144},
            )
            for i in range(big)
        ]
        for t in calls:
            t.start()
        _queued(runner, big)
        small = threading.Thread(
            target=runner.run,
            args=(lambda: order.append("small"),),
            kwargs={"deadline": 30, "samples": 9_600},
        )
        small.start()
        _queued(runner, big + 1)
        release.set()
        for t in [blocker, small, *calls]:
            t.join(10)
        assert order[0] == "small"
        assert sorted(order[1:]) == [f"big-{i}" for i in range(big)]
    finally:
        runner.close()


def test_a_large_call_waits_at_most_its_own_cost_beyond_later_ones() -> None:
    runner = DetectorRunner(1)
    release, order = threading.Event(), []
    try:
        threading.Thread(
            target=runner.run, args=(lambda: release.wait(10),), kwargs={"deadline": 30}
        ).start()
        time.sleep(0.05)
        big = threading.Thread(
            target=runner.run,
            args=(lambda: order.append("big"),),
            kwargs={"deadline": 30, "samples": 20_000},  # a place 20 ms later than its arrival
        )
        big.start()
        _queued(runner, 1)
        time.sleep(20_000 * SECONDS_PER_SAMPLE + 0.03)  # later arrivals now queue behind it
        late = threading.Thread(
            target=runner.run, args=(lambda: order.append("late"),), kwargs={"deadline": 30}
        )
        late.start()
        _queued(runner, 2)
        release.set()
        big.join(10)
        late.join(10)
        assert order == ["big", "late"]
    finally:
        runner.close()

"""The detector runner: calls with a deadline; an overrunning call's worker is replaced."""

from __future__ import annotations

import threading
import time

import pytest

from gearwatch.server.detector_runner import (
    DeadlineExceededError,
    DeadlineNotStartedError,
    DetectorRunner,
)


def test_results_and_exceptions_come_back_to_the_caller() -> None:
    runner = DetectorRunner(1)
    try:
        assert runner.run(lambda: "done", deadline=1.0) == "done"
        with pytest.raises(ZeroDivisionError):
            runner.run(lambda: 1 / 0, deadline=1.0)
    finally:
        runner.close()


def test_an_overrunning_call_is_written_off_and_the_pool_keeps_its_size() -> None:
    release = threading.Event()
    runner = DetectorRunner(1)
    try:
        with pytest.raises(DeadlineExceededError, match="still running"):
            runner.run(lambda: release.wait(10), deadline=0.2)
        assert runner.written_off == 1
        started = time.monotonic()
        assert runner.run(lambda: 7, deadline=1.0) == 7  # a replacement took its place
        assert time.monotonic() - started < 0.5
    finally:
        release.set()
        runner.close()


def test_a_call_that_never_gets_a_worker_is_withdrawn_unrun() -> None:
    release, ran = threading.Event(), threading.Event()
    runner = DetectorRunner(1)
    blocker = threading.Thread(target=lambda: runner.run(lambda: release.wait(10), deadline=10))
    blocker.start()
    try:
        time.sleep(0.1)
        with pytest.raises(DeadlineNotStartedError):
            runner.run(ran.set, deadline=0.2)
    finally:
        release.set()
        blocker.join()
        runner.close()
    assert not ran.is_set()

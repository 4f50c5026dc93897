"""The agent's paced log lines: rejections once per reason per interval, and the summary."""

from __future__ import annotations

import logging
import re

import pytest

from gearwatch.agent.activity import ActivityCounts, RejectionLog, summary_line


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def counts_in(caplog: pytest.LogCaptureFixture, reason: str) -> list[int]:
    """The count each logged line of ``reason`` carries (1 for a single frame)."""
    found = []
    for record in caplog.records:
        message = record.getMessage()
        if f"rejected ({reason})" not in message:
            continue
        many = re.search(r"(\d+) frames rejected", message)
        found.append(int(many.group(1)) if many else 1)
    return found


@pytest.mark.parametrize("seed", range(5))
def test_each_reason_gets_at_most_one_line_per_interval_and_every_rejection_is_counted(
    caplog: pytest.LogCaptureFixture, seed: int
) -> None:
    import random

    rng = random.Random(seed)
    clock = Clock()
    rejections = RejectionLog("gb1", 10.0, clock=clock)
    totals = {"wrong_length": 0, "non_finite": 0}
    with caplog.at_level(logging.WARNING, logger="gearwatch.agent.activity"):
        for sequence in range(5000):
            clock.now += rng.uniform(0.0, 0.02)  # about 50 s in all
            reason = rng.choice(sorted(totals))
            totals[reason] += 1
            rejections.note(reason, sequence, "the server's message")
            if rng.random() < 0.01:
                rejections.flush()
        rejections.flush(final=True)
    for reason, total in totals.items():
        lines = counts_in(caplog, reason)
        assert sum(lines) == total
        assert len(lines) <= clock.now / 10.0 + 2  # one per interval, plus the final flush
        assert lines[0] == 1  # the first one at once, on its own


def test_the_summary_line_carries_every_count() -> None:
    counts = ActivityCounts(50, 2, 40, 7, {"wrong_length": 2, "non_finite": 1}, 3, 0, 4)
    line = summary_line("gb1", counts, sent_before=20, seconds=60.0)
    assert line == (
        "asset gb1: 50 revolutions sent (30 in the last 60.0 s), 40 acknowledged, 7 buffered, "
        "3 rejected (non_finite: 1, wrong_length: 2), 3 lost in acquisition, 4 reconnects, "
        "2 resent"
    )


@pytest.mark.parametrize("interval", [0.0, -1.0, float("nan"), float("inf")])
def test_an_interval_that_is_no_positive_number_is_refused(interval: float) -> None:
    with pytest.raises(ValueError, match="positive number of seconds"):
        RejectionLog("gb1", interval)

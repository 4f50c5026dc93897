"""What the streaming client logs: a connect, a reconnect with its downtime and resend count."""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from gearwatch.agent.sources import RevolutionBlock
from tests.agent.test_transport_delivery import SPR, Sink, client, free_port, run_bounded, serve


def test_connect_and_reconnect_are_logged_with_downtime_and_resent_count(
    caplog: pytest.LogCaptureFixture,
) -> None:
    port = free_port()
    sink = Sink()
    resume = threading.Event()

    def source() -> Iterator[RevolutionBlock]:
        for i in range(10):
            if i == 5:
                resume.wait(10)
            yield RevolutionBlock(np.full((1, SPR), float(i)), np.array([1.7e9 + i]), 900.0)

    outcome: dict[str, object] = {}

    def run() -> None:
        outcome["result"] = run_bounded(client(port), source())

    with caplog.at_level(logging.INFO, logger="gearwatch.agent"):
        with serve(sink, port=port):
            runner = threading.Thread(target=run, daemon=True)
            runner.start()
            deadline = time.monotonic() + 10
            while len(sink.applied) < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
        time.sleep(0.3)  # the server is down
        with serve(sink, port=port):
            resume.set()
            runner.join(20)
    assert sink.applied == list(range(10))
    messages = [r.getMessage() for r in caplog.records if r.name == "gearwatch.agent.transport"]
    assert any(
        m.startswith(f"asset gb1: connected to 127.0.0.1:{port}, committed nothing")
        for m in messages
    )
    reconnected = [m for m in messages if "reconnected" in m]
    assert len(reconnected) == 1, messages
    down = re.search(
        r"after ([0-9.]+) s down \(reconnect \d+\), committed 4; resending 0 ", reconnected[0]
    )
    assert down is not None and float(down.group(1)) >= 0.3, reconnected[0]

"""The agent behind a real HAProxy (``mode http``, ``proto h2`` both sides, routed by asset).

* A replica killed with SIGKILL: HAProxy resets the agent's stream as
  ``CANCELLED``. The agent (the real ``gearwatch-agent`` process) retries,
  rides out HAProxy's 503s while no replica is up, reconnects through the
  proxy once a new server listens on the same backend port, and exits 0 at
  the end, with every revolution committed once (the stored state equals an
  offline replay).
* A quiet stream: HAProxy ends a stream that carries nothing for ``timeout
  client``/``timeout server``. With the heartbeat well below that, a stream
  quiet for several times the timeout lives on; without it, the same stream
  is cut (the control: the test does exercise the cut).
* A replica hung behind the proxy (SIGSTOP): HAProxy still answers the
  agent's HTTP/2 PINGs, so only the missing acks show it. The agent gives the
  stream up at its ack bound (its heartbeats unanswered), and once the
  replica runs again delivers the rest, nothing twice.

Needs ``haproxy`` (Debian's package; ``tests/run.sh`` installs it as root):
skipped with the reason when it is absent, failed when ``CI=true``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.agent.transport import Backoff, StreamClient
from gearwatch.server.config import load_server_config
from gearwatch.server.store import SqliteStateStore
from gearwatch.tools.soak.check import check_asset
from gearwatch.tools.soak.processes import (
    AgentProcess,
    ServerProcess,
    free_port,
    write_revolutions,
)
from tests.agent.test_transport_liveness import Running, Sink, real_server, revolutions, wait_for

pytestmark = pytest.mark.integration

HAPROXY = shutil.which("haproxy")
if HAPROXY is None:
    if os.environ.get("CI") == "true":
        pytest.fail("haproxy is missing under CI (tests/run.sh installs it)", pytrace=False)
    pytest.skip("haproxy is not installed (apt-get install haproxy)", allow_module_level=True)

WAIT = 60.0


@contextlib.contextmanager
def haproxy(tmp: Path, backend: int, *, idle: str = "50s") -> Iterator[int]:
    """HAProxy in front of ``127.0.0.1:backend``; yields its frontend port."""
    front = free_port()
    config = tmp / f"haproxy-{front}.cfg"
    config.write_text(
        f"""global
  log stderr format raw local0 info
defaults
  mode http
  log global
  option httplog
  timeout connect 1s
  timeout client {idle}
  timeout server {idle}
frontend agents
  bind 127.0.0.1:{front} proto h2
  default_backend replicas
backend replicas
  balance hdr(gearwatch-asset)
  hash-type consistent
  server replica1 127.0.0.1:{backend} proto h2
"""
    )
    log = open(tmp / f"haproxy-{front}.log", "wb")  # noqa: SIM115 - closed below
    process = subprocess.Popen([str(HAPROXY), "-db", "-f", str(config)], stderr=log, stdout=log)
    try:
        deadline = time.monotonic() + WAIT
        while True:
            assert process.poll() is None, (tmp / f"haproxy-{front}.log").read_text()
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", front), 1):
                break
            assert time.monotonic() < deadline, "haproxy did not listen"
            time.sleep(0.05)
        yield front
    finally:
        process.terminate()
        try:
            process.wait(WAIT)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(WAIT)
        log.close()


def _pool(seed: int) -> np.ndarray:
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
    return sim.revolutions(61, 1.0).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_agent_rides_out_a_replica_killed_behind_haproxy(tmp_path: Path, seed: int) -> None:
    count, rate = 102, 17.0  # 6 s of revolutions
    config = tmp_path / "server.yaml"
    config.write_text("default_pipeline: {learn_revolutions: 30}\n")
    state, backend = tmp_path / "state.sqlite", free_port()
    pool = _pool(seed)
    first = ServerProcess(backend, state, config, tmp_path / "server-1.log")
    second = ServerProcess(backend, state, config, tmp_path / "server-2.log")
    with haproxy(tmp_path, backend) as front:
        agent = AgentProcess(
            f"127.0.0.1:{front}",
            "gearbox-1",
            write_revolutions(tmp_path / "gearbox-1.npy", pool, 0, count),
            tmp_path / "buffer",
            tmp_path / "agent.log",
            rate=rate,
        )
        try:
            first.start_serving()
            agent.start()
            least = 10 + 20 * seed  # kill at a different point of the stream per seed
            wait_for_committed(first, least)
            first.kill9()
            time.sleep(1.0)  # no replica: HAProxy answers 503, the agent keeps retrying
            assert agent.alive(), agent.log_text()[-2000:]
            second.start_serving()
            code = agent.wait(WAIT)
            assert code == 0, agent.log_text()[-3000:]
            assert second.terminate() == 0
        finally:
            for process in (agent, first, second):
                if process.alive():
                    process.kill9()
    log = agent.log_text()
    assert "reset by the server or a proxy (CANCELLED" in log, log[-3000:]  # HAProxy's reset
    assert "reconnected to" in log
    with SqliteStateStore(state) as store:
        record = store.load_all().get("gearbox-1")
    pipeline = load_server_config(config).default_pipeline
    check = check_asset(record, count, asset="gearbox-1", pool=pool, pipeline=pipeline)
    assert (check.committed, check.applied) == (count - 1, count), check  # committed = sent
    assert (check.lost, check.duplicated) == (0, 0), check  # none twice
    assert check.differences == (), check.differences[:5]


def wait_for_committed(server: ServerProcess, least: int) -> None:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        committed = server.committed().get("gearbox-1")
        if committed is not None and committed >= least:
            return
        time.sleep(0.05)
    raise AssertionError(f"the agent did not get going: {server.committed()}")


IDLE = 1.0  # HAProxy's timeout client/server in the quiet-stream tests
QUIET = 3.5  # how long the stream carries no revolution


def _quiet_run(front: int, sink: Sink, **options: Any) -> Any:
    c = StreamClient(
        f"127.0.0.1:{front}",
        "gb1",
        batch_revolutions=1,
        max_latency_seconds=0.01,
        connect_timeout_seconds=WAIT,
        handshake_timeout_seconds=WAIT,
        backoff=Backoff(base=0.02, cap=0.1, rng=random.Random(0)),
        **options,
    )
    resume = threading.Event()
    run = Running(c, revolutions(6, pause_after=3, resume=resume))
    wait_for(lambda: len(sink.applied) == 3, "the first revolutions")
    time.sleep(QUIET)
    resume.set()
    return run.result()


def test_the_heartbeat_keeps_a_quiet_stream_alive_through_haproxy(tmp_path: Path) -> None:
    sink = Sink()
    with real_server(sink) as backend, haproxy(tmp_path, backend, idle=f"{IDLE:g}s") as front:
        result = _quiet_run(front, sink, heartbeat_seconds=IDLE / 4, ack_timeout_seconds=IDLE * 2)
    assert sink.applied == list(range(6))
    assert result.reconnects == 0 and result.failed_attempts == 0  # never cut
    assert result.heartbeats >= 2


def test_without_the_heartbeat_haproxy_cuts_the_quiet_stream(tmp_path: Path) -> None:
    sink = Sink()
    with real_server(sink) as backend, haproxy(tmp_path, backend, idle=f"{IDLE:g}s") as front:
        result = _quiet_run(front, sink, heartbeat_seconds=None, ack_timeout_seconds=None)
    assert sink.applied == list(range(6))  # delivered all the same, after a reconnect
    assert result.reconnects >= 1 and result.heartbeats == 0


def test_a_replica_hung_behind_haproxy_is_given_up_by_its_missing_acks(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """SIGSTOP the replica: HAProxy still answers the agent's PINGs, only the acks stop."""
    bound = 1.5
    backend = free_port()
    server = ServerProcess(backend, tmp_path / "state.sqlite", None, tmp_path / "server.log")
    resume = threading.Event()
    with haproxy(tmp_path, backend) as front, caplog.at_level(logging.INFO, "gearwatch.agent"):
        try:
            server.start_serving()
            c = StreamClient(
                f"127.0.0.1:{front}",
                "gb1",
                batch_revolutions=1,
                max_latency_seconds=0.01,
                connect_timeout_seconds=WAIT,
                handshake_timeout_seconds=3.0,
                backoff=Backoff(base=0.05, cap=0.5, rng=random.Random(0)),
                heartbeat_seconds=0.3,
                ack_timeout_seconds=bound,
            )
            run = Running(c, revolutions(6, pause_after=3, resume=resume))
            wait_for(lambda: server.committed().get("gb1") == 2, "the first revolutions")
            assert server.pid is not None
            os.kill(server.pid, signal.SIGSTOP)  # hung: the stream stays open, quiet
            try:
                wait_for(lambda: bool(_gave_up(caplog, bound)), "the agent to give up")
            finally:
                os.kill(server.pid, signal.SIGCONT)
            resume.set()
            result = run.result()
            committed = server.committed().get("gb1")
        finally:
            if server.alive():
                server.terminate()
    assert "heartbeats sent on the stream" in _gave_up(caplog, bound)[0]
    assert result.acknowledged == 6 and result.rejected == {} and committed == 5
    assert result.reconnects >= 1 and result.heartbeats >= 1


def _gave_up(caplog: pytest.LogCaptureFixture, bound: float) -> list[str]:
    needle = f"no Ack within the bound of {bound:g} s (ack_timeout_seconds"
    return [r.getMessage() for r in caplog.records if needle in r.getMessage()]

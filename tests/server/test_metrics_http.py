"""The metrics endpoint's limits on real sockets: half-sent requests time out; a connection cap."""

from __future__ import annotations

import socket
import time
import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.metrics_http import (
    MAX_CONNECTIONS,
    READ_TIMEOUT_SECONDS,
    MetricsHttpServer,
    start_metrics_http,
)

READ_TIMEOUT = 0.3


@pytest.fixture
def served() -> Iterator[MetricsHttpServer]:
    metrics = ServerMetrics(CollectorRegistry())
    server, _ = start_metrics_http(
        "127.0.0.1:0", metrics.registry, read_timeout=READ_TIMEOUT, max_connections=3
    )
    try:
        yield server
    finally:
        server.stop()


def half_request(server: MetricsHttpServer) -> socket.socket:
    """A connection that sends the start of a request line and then nothing."""
    conn = socket.create_connection((server.host, server.port), timeout=5)
    conn.sendall(b"GET /metr")
    return conn


def closed_within(conn: socket.socket, seconds: float) -> bytes | None:
    """What the server sent before closing ``conn`` within ``seconds``; None if it did not close."""
    conn.settimeout(seconds)
    received = b""
    try:
        while chunk := conn.recv(4096):
            received += chunk
    except TimeoutError:
        return None
    except ConnectionResetError:
        pass
    return received


def test_the_defaults_are_prometheus_sized() -> None:
    assert READ_TIMEOUT_SECONDS == 10.0 and MAX_CONNECTIONS == 64


def test_a_half_sent_request_is_closed_after_the_read_timeout(served: MetricsHttpServer) -> None:
    started = time.monotonic()
    with half_request(served) as conn:
        assert closed_within(conn, 5.0) is not None
    assert time.monotonic() - started < 3.0


def test_connections_beyond_the_cap_are_closed_and_scrapes_answer_afterwards(
    served: MetricsHttpServer,
) -> None:
    held = [half_request(served) for _ in range(3)]
    try:
        time.sleep(0.05)  # let the three be accepted and their threads start
        with socket.create_connection((served.host, served.port), timeout=5) as extra:
            extra.sendall(b"GET /metrics HTTP/1.0\r\n\r\n")
            started = time.monotonic()
            assert closed_within(extra, 5.0) == b""  # closed unanswered
            assert time.monotonic() - started < READ_TIMEOUT  # refused, not timed out
    finally:
        for conn in held:
            conn.close()
    time.sleep(2 * READ_TIMEOUT)
    with urllib.request.urlopen(f"{served.url}metrics", timeout=5) as response:
        assert response.status == 200

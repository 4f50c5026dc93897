"""HTTPS for the metrics endpoint, and the gRPC credentials, with real certificates and sockets."""

from __future__ import annotations

import http.client
import socket
import ssl
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, Counter

from gearwatch.server import tls
from gearwatch.server.metrics_http import MetricsHttpServer, start_metrics_http
from gearwatch.server.security_config import TlsFiles
from gearwatch.server.tls import https_context
from tests.server.pki import Pki, make_pki

TIMEOUT = 10.0


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"), clients=("prometheus",))


def _registry() -> CollectorRegistry:
    registry = CollectorRegistry()
    Counter("gearwatch_test_scrapes", "A counter to find in the scrape.", registry=registry).inc()
    return registry


@pytest.fixture
def https(pki: Pki) -> Iterator[MetricsHttpServer]:
    context = https_context(TlsFiles(pki.server.cert, pki.server.key))
    server, _ = start_metrics_http("127.0.0.1:0", _registry(), tls=context)
    yield server
    server.stop()


@pytest.fixture
def mutual(pki: Pki) -> Iterator[MetricsHttpServer]:
    context = https_context(TlsFiles(pki.server.cert, pki.server.key, pki.ca))
    server, _ = start_metrics_http("127.0.0.1:0", _registry(), tls=context)
    yield server
    server.stop()


def _client_context(pki: Pki, *, cert: str | None = None, ca: Path | None = None) -> ssl.SSLContext:
    context = ssl.create_default_context(cafile=ca or pki.ca)
    if cert is not None:
        files = pki.files(cert)
        context.load_cert_chain(files.cert, files.key)
    return context


def _get(url: str, context: ssl.SSLContext | None) -> str:
    with urllib.request.urlopen(url, timeout=TIMEOUT, context=context) as response:
        return str(response.read().decode())


def test_https_scrape_with_the_ca(https: MetricsHttpServer, pki: Pki) -> None:
    assert https.url.startswith("https://")
    assert "gearwatch_test_scrapes_total 1.0" in _get(https.url + "metrics", _client_context(pki))


def test_plain_http_to_the_https_port_gets_no_metrics(https: MetricsHttpServer) -> None:
    connection = http.client.HTTPConnection(https.host, https.port, timeout=TIMEOUT)
    try:
        with pytest.raises((http.client.HTTPException, ConnectionError)):
            connection.request("GET", "/metrics")
            connection.getresponse()
    finally:
        connection.close()


def test_scraper_that_does_not_trust_the_certificate_refuses_it(
    https: MetricsHttpServer, pki: Pki
) -> None:
    with pytest.raises(urllib.error.URLError) as info:
        _get(https.url + "metrics", _client_context(pki, ca=pki.other_ca))
    assert isinstance(info.value.reason, ssl.SSLCertVerificationError)


def test_mutual_tls_needs_a_client_certificate_from_the_ca(
    mutual: MetricsHttpServer, pki: Pki
) -> None:
    scraped = _get(mutual.url + "metrics", _client_context(pki, cert="prometheus"))
    assert "gearwatch_test_scrapes_total" in scraped
    for refused in (_client_context(pki), _client_context(pki, cert="stranger")):
        with pytest.raises((urllib.error.URLError, ssl.SSLError, ConnectionError)):
            _get(mutual.url + "metrics", refused)


def test_a_client_that_never_handshakes_does_not_block_others(
    https: MetricsHttpServer, pki: Pki, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tls, "HANDSHAKE_SECONDS", 0.5)
    # The handshake runs in the request's thread, so a silent connection holds only that.
    with socket.create_connection((https.host, https.port), timeout=TIMEOUT) as silent:
        assert "gearwatch_test" in _get(https.url + "metrics", _client_context(pki))
        assert silent.recv(1) == b""  # the server gives up on it and closes

"""The metrics HTTP endpoint: ``/metrics`` for Prometheus and the status page at ``/``.

``/metrics`` is prometheus_client's own WSGI app, so content negotiation
(OpenMetrics when the scraper asks for it, gzip when it accepts it, ``name[]``
filters) behaves exactly as in any other Python exporter. Around it sits a
small router: the status page (`gearwatch.server.status_page`: the fleet at
``/``, one asset at ``/asset/ID``) so a person who opens the port in a
browser sees the fleet, and 404 for everything else instead of
prometheus_client's habit of serving metrics on every path. Both share the
TLS and client certificates of the port.

Each request runs in its own thread, so a slow scraper never blocks another.
The port answers without a credential, so a client that sends half a request
and waits must not keep its thread: every read on a connection times out
after `READ_TIMEOUT_SECONDS`, and at most `MAX_CONNECTIONS` are served at
once (more are closed on accept), which bounds the threads whatever arrives.
"""

from __future__ import annotations

import errno
import html
import io
import logging
import os
import socket
import ssl
import sys
import threading
import urllib.parse
from collections.abc import Callable, Iterable, Sequence
from socketserver import ThreadingMixIn
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, make_wsgi_app

from gearwatch.server.config import split_host_port
from gearwatch.server.metrics import VERSION, BoardCollector
from gearwatch.server.metrics_text import metrics_app
from gearwatch.server.status_page import StatusPage
from gearwatch.server.tls import TlsServerMixin, with_tls

__all__ = [
    "MAX_CONNECTIONS",
    "READ_TIMEOUT_SECONDS",
    "MetricsHttpServer",
    "cannot_listen",
    "start_metrics_http",
]

log = logging.getLogger(__name__)

READ_TIMEOUT_SECONDS = 10.0
"""How long one read on a connection may wait: Prometheus' own scrape timeout."""

MAX_CONNECTIONS = 64
"""Connections served at once; a scrape takes one, so this is room for many scrapers."""

_POLL_SECONDS = 0.1
"""How often the serving loop checks for `MetricsHttpServer.stop` (it bounds stop's wait)."""

_StartResponse = Callable[..., Any]
_Environ = dict[str, Any]
_WsgiApp = Callable[[_Environ, _StartResponse], Iterable[bytes]]


class _ThreadingWSGIServer(ThreadingMixIn, WSGIServer):
    """One thread per request, at most `MAX_CONNECTIONS`; daemon threads so exit never waits."""

    daemon_threads = True
    allow_reuse_address = True
    max_connections = MAX_CONNECTIONS

    def server_activate(self) -> None:
        """Listen, with the count of connections being served."""
        super().server_activate()
        self._room = threading.BoundedSemaphore(self.max_connections)

    def process_request(self, request: Any, client_address: Any) -> None:
        """Serve in a new thread if there is room; otherwise close the connection at once."""
        if not self._room.acquire(blocking=False):
            log.warning(
                "metrics: %d connections open, refusing %s", self.max_connections, client_address
            )
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._room.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        """Serve one connection and give its place back."""
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._room.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that timed out or went away is logged in one line, not a traceback."""
        exc = sys.exc_info()[1]
        if isinstance(exc, OSError):  # TimeoutError, ConnectionResetError, BrokenPipeError
            log.info("metrics: connection from %s ended: %r", client_address, exc)
            return
        super().handle_error(request, client_address)


class _IPv6WSGIServer(_ThreadingWSGIServer):
    """The same on an IPv6 socket (``[::1]:9109``)."""

    address_family = socket.AF_INET6


class _QuietHandler(WSGIRequestHandler):
    """Does not write a line to stderr per scrape; each read times out (`READ_TIMEOUT_SECONDS`)."""

    timeout = READ_TIMEOUT_SECONDS

    def log_message(self, format: str, *args: Any) -> None:
        """Log nothing."""


def _landing_page(version: str) -> bytes:
    name = html.escape(f"gearwatch {version}")
    return (
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8">'
        f"<title>{name}</title></head>\n<body><h1>{name}</h1>\n"
        "<p>Gearbox condition monitoring: decision C_dd, residual variance and thresholds "
        "per asset and detector.</p>\n"
        '<p><a href="/metrics">Metrics</a></p>\n</body></html>\n'
    ).encode()


def _router(metrics_app: _WsgiApp, version: str, status: StatusPage | None) -> _WsgiApp:
    """``/metrics`` to prometheus_client, ``/`` and ``/asset/ID`` to the status page, else 404.

    Without a status page, ``/`` is a one-line landing page.
    """
    page = _landing_page(version)

    def app(environ: _Environ, start_response: _StartResponse) -> Iterable[bytes]:
        path = environ.get("PATH_INFO", "")
        if path == "/metrics":
            return metrics_app(environ, start_response)
        if status is not None and status.handles(path):
            return status(environ, start_response)
        if path == "/":
            if environ.get("REQUEST_METHOD") != "GET":
                start_response("405 Method Not Allowed", [("Allow", "GET")])
                return [b""]
            start_response("200 OK", [("Content-Type", "text/html; charset=utf-8")])
            return [page]
        body = b"404 Not Found: see / and /metrics\n"
        start_response("404 Not Found", [("Content-Type", "text/plain; charset=utf-8")])
        return [body]

    return app


def cannot_listen(listen: str, purpose: str, exc: BaseException) -> OSError:
    """The error for a port that cannot be bound, naming the address, the port's use and why.

    ``exc`` is what the bind raised. When it carries no errno (gRPC's
    "Failed to bind" is a bare RuntimeError) the reason is found by binding
    the same address once more with a plain socket, which fails the same way
    while the address is taken, so the message says "address already in use"
    rather than gRPC's generic text.

    Examples
    --------
    >>> import errno
    >>> str(cannot_listen("127.0.0.1:9109", "metrics", OSError(errno.EADDRINUSE, "in use")))
    'cannot listen on 127.0.0.1:9109 for metrics: address already in use'
    """
    code = exc.errno if isinstance(exc, OSError) and exc.errno else _bind_errno(listen)
    if code:
        reason = os.strerror(code)
        reason = reason[:1].lower() + reason[1:]
    else:
        reason = str(exc).removeprefix(f"cannot listen on {listen}: ") or type(exc).__name__
    error = OSError(f"cannot listen on {listen} for {purpose}: {reason}")
    error.errno = code or errno.EADDRNOTAVAIL
    return error


def _bind_errno(listen: str) -> int | None:
    """The errno binding ``listen`` gives now (None: it binds, or the name does not resolve)."""
    try:
        host, port = split_host_port(listen)
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (ValueError, OSError):
        return None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as gRPC binds
        try:
            probe.bind(address)
        except OSError as exc:
            return exc.errno
    return None


def _exposition(metrics: _WsgiApp) -> Callable[[Sequence[str]], str]:
    """The text ``GET /metrics?name[]=...`` answers, asked of ``metrics`` in-process."""

    def read(names: Sequence[str]) -> str:
        environ: _Environ = {
            "REQUEST_METHOD": "GET",
            "PATH_INFO": "/metrics",
            "QUERY_STRING": urllib.parse.urlencode([("name[]", n) for n in names]),
            "HTTP_ACCEPT": "text/plain",
            "wsgi.input": io.BytesIO(),
        }
        answered: list[str] = []

        def start_response(status: str, headers: Any, exc_info: Any = None) -> None:
            answered.append(status)

        body = b"".join(metrics(environ, start_response))
        if not answered or not answered[0].startswith("200"):
            raise RuntimeError(f"/metrics answered {answered[:1]} to the status page")
        return body.decode("utf-8")

    return read


class MetricsHttpServer:
    """A running metrics endpoint; `stop` shuts it down and frees the port."""

    def __init__(self, server: WSGIServer, thread: threading.Thread) -> None:
        self._server = server
        self._thread = thread
        self.host = str(server.server_address[0])
        self.port = int(server.server_address[1])

    @property
    def url(self) -> str:
        """The base URL, e.g. ``http://127.0.0.1:9109/``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        scheme = "https" if isinstance(self._server, TlsServerMixin) else "http"
        return f"{scheme}://{host}:{self.port}/"

    def stop(self) -> None:
        """Stop serving, wait for the serving thread and close the socket; idempotent."""
        if self._thread.is_alive():
            self._server.shutdown()
            self._thread.join()
        self._server.server_close()


def start_metrics_http(
    listen: str,
    registry: CollectorRegistry,
    *,
    version: str = VERSION,
    tls: ssl.SSLContext | None = None,
    board: BoardCollector | None = None,
    status: StatusPage | None = None,
    read_timeout: float = READ_TIMEOUT_SECONDS,
    max_connections: int = MAX_CONNECTIONS,
) -> tuple[MetricsHttpServer, int]:
    """Serve ``registry`` over HTTP on ``listen`` from a background thread.

    Parameters
    ----------
    listen : str
        ``HOST:PORT`` (``[v6]:PORT`` for IPv6); port 0 picks a free port.
    registry : CollectorRegistry
        What ``/metrics`` exposes.
    version : str
        Shown on the landing page (default: the installed version).
    tls : ssl.SSLContext or None
        Serve HTTPS with it (``gearwatch.server.tls.https_context``); None: plain HTTP.
    board : BoardCollector or None
        The results board's collector registered in ``registry``: its part is
        served from each asset's lines rendered once per change
        (`gearwatch.server.metrics_text`), not rebuilt at every scrape.
    read_timeout : float
        Seconds one read on a connection may wait before it is closed.
    max_connections : int
        Connections served at once; more are closed as they arrive.

    Returns
    -------
    server : MetricsHttpServer
        Call ``server.stop()`` to shut it down.
    port : int
        The port actually bound (useful with port 0).

    Raises
    ------
    ValueError
        If ``listen`` is not ``HOST:PORT``.
    OSError
        If the address cannot be bound: ``cannot listen on HOST:PORT for
        metrics: address already in use`` (or the other reason).
    """
    host, port = split_host_port(listen)
    server_class = _IPv6WSGIServer if ":" in host else _ThreadingWSGIServer
    if tls is not None:
        server_class = with_tls(server_class, tls)
    metrics = (
        make_wsgi_app(registry)
        if board is None
        else metrics_app(registry, board.text, board.left_out)
    )
    if status is not None:
        status.read_metrics_from(_exposition(metrics))
    app = _router(metrics, version, status)
    capped: type[Any] = type(
        server_class.__name__, (server_class,), {"max_connections": max_connections}
    )
    handler = type("_TimedHandler", (_QuietHandler,), {"timeout": read_timeout})
    try:
        httpd = make_server(host, port, app, server_class=capped, handler_class=handler)
    except OSError as exc:
        raise cannot_listen(listen, "metrics", exc) from exc
    thread = threading.Thread(
        target=httpd.serve_forever,
        kwargs={"poll_interval": _POLL_SECONDS},
        name=f"metrics-http-{listen}",
        daemon=True,
    )
    thread.start()
    server = MetricsHttpServer(httpd, thread)
    return server, server.port

"""TLS for the server's two ports: gRPC credentials, and HTTPS for the metrics endpoint.

The files were checked when the configuration was read
(`gearwatch.server.security_config`); here they become what gRPC and the
standard library's HTTP server take.

gRPC: with ``client_ca`` every client must present a certificate signed by
it (mutual TLS), refused in the handshake otherwise; without, the server only
proves itself and identities come from bearer tokens. gRPC's Python API has no
"request but do not require" mode, so a port is either mutual TLS for all or
for none.

HTTPS: the TLS handshake runs in the request's own thread, not in the
accepting loop, so a client that connects and never speaks cannot stall the
endpoint for the others, and gives up after `HANDSHAKE_SECONDS`.
"""

from __future__ import annotations

import logging
import socket
import ssl
from typing import Any, ClassVar

import grpc

from gearwatch.server.security_config import TlsFiles

__all__ = [
    "HANDSHAKE_SECONDS",
    "TlsServerMixin",
    "grpc_server_credentials",
    "https_context",
    "with_tls",
]

log = logging.getLogger(__name__)

HANDSHAKE_SECONDS = 10.0
"""How long an HTTPS client may take to finish the TLS handshake."""


def grpc_server_credentials(files: TlsFiles) -> grpc.ServerCredentials:
    """Server credentials for ``add_secure_port``; mutual TLS when ``files.client_ca`` is set."""
    ca = None if files.client_ca is None else files.client_ca.read_bytes()
    return grpc.ssl_server_credentials(
        [(files.key.read_bytes(), files.cert.read_bytes())],
        root_certificates=ca,
        require_client_auth=ca is not None,
    )


def https_context(files: TlsFiles) -> ssl.SSLContext:
    """A server-side context (TLS 1.2 or later); client certificates required with ``client_ca``."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.load_cert_chain(files.cert, files.key)
    if files.client_ca is not None:
        context.load_verify_locations(cafile=files.client_ca)
        context.verify_mode = ssl.CERT_REQUIRED
    return context


class TlsServerMixin:
    """For a ``socketserver`` server: wraps each accepted connection in TLS, in its own thread.

    Put before ``ThreadingMixIn`` in the bases; `with_tls` builds such a class.
    """

    ssl_context: ClassVar[ssl.SSLContext]

    def finish_request(self, request: Any, client_address: Any) -> None:
        """Handshake (bounded), then serve; a failed handshake is logged, not raised."""
        assert isinstance(request, socket.socket)
        request.settimeout(HANDSHAKE_SECONDS)
        try:
            conn = self.ssl_context.wrap_socket(request, server_side=True)
        except (ssl.SSLError, OSError) as exc:
            log.info("metrics: TLS handshake with %s failed: %s", client_address, exc)
            request.close()
            return
        try:
            conn.settimeout(None)
            super().finish_request(conn, client_address)  # type: ignore[misc]
        finally:
            conn.close()


def with_tls(server_class: type[Any], context: ssl.SSLContext) -> type[Any]:
    """A subclass of ``server_class`` that serves TLS with ``context``."""
    return type(
        f"Tls{server_class.__name__}",
        (TlsServerMixin, server_class),
        {"ssl_context": context},
    )

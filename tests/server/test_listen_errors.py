"""A port that cannot be bound stops ``gearwatch server`` with the address and its use named.

Run as a user would: ``gearwatch server`` in a subprocess, with the metrics or
the gRPC address already held by another socket of this test.
"""

from __future__ import annotations

import errno
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.metrics_http import cannot_listen, start_metrics_http
from gearwatch.server.plugin_host import PluginHost
from tests.server.running import gearwatch


@contextmanager
def taken() -> Iterator[str]:
    """A loopback ``HOST:PORT`` held (listening) for the duration."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        yield f"127.0.0.1:{held.getsockname()[1]}"


@pytest.mark.parametrize(
    ("flag", "other", "purpose"),
    [
        ("--metrics-listen", "--grpc-listen", "metrics"),
        ("--grpc-listen", "--metrics-listen", "gRPC"),
    ],
)
def test_gearwatch_server_names_the_address_in_use(
    tmp_path: Path, flag: str, other: str, purpose: str
) -> None:
    with taken() as address:
        done = gearwatch(
            "server", "--state", str(tmp_path / "state.sqlite"), flag, address, other, "127.0.0.1:0"
        )
    assert done.returncode == 2, done.stderr
    line = (
        f"gearwatch server: error: cannot listen on {address} for {purpose}: address already in use"
    )
    assert line in done.stderr.splitlines(), done.stderr
    assert "Traceback" not in done.stderr


def test_server_app_raises_the_named_error_and_frees_what_it_opened(tmp_path: Path) -> None:
    with taken() as address:
        config = load_server_config(
            None,
            {
                "grpc_listen": "127.0.0.1:0",
                "metrics_listen": address,
                "state": tmp_path / "s.sqlite",
            },
        )
        app = ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False))
        with pytest.raises(OSError, match=f"cannot listen on {address} for metrics") as caught:
            app.start()
        assert caught.value.errno == errno.EADDRINUSE
    # the state file's lock was released: the same store opens again
    config = load_server_config(
        None,
        {
            "grpc_listen": "127.0.0.1:0",
            "metrics_listen": "127.0.0.1:0",
            "state": tmp_path / "s.sqlite",
        },
    )
    with ServerApp(config, registry=CollectorRegistry(), host=PluginHost(autoload=False)) as app:
        assert app.metrics_port > 0


def test_metrics_http_names_the_address_it_cannot_take() -> None:
    with taken() as address, pytest.raises(OSError) as caught:
        start_metrics_http(address, CollectorRegistry())
    assert str(caught.value) == f"cannot listen on {address} for metrics: address already in use"


def test_an_error_without_errno_is_explained_by_binding_again() -> None:
    with taken() as address:
        error = cannot_listen(
            address, "gRPC", OSError(f"cannot listen on {address}: Failed to bind")
        )
    assert str(error) == f"cannot listen on {address} for gRPC: address already in use"
    free = cannot_listen("127.0.0.1:0", "gRPC", RuntimeError("Failed to bind"))
    assert str(free) == "cannot listen on 127.0.0.1:0 for gRPC: Failed to bind"

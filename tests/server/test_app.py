"""Starting the server process: every configured pipeline is built before a port opens."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import ConfigError, load_server_config
from gearwatch.server.plugin_host import PluginHost


def config_file(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "server.yaml"
    path.write_text(
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: state.sqlite}}\n{body}"
    )
    return path


def app_for(path: Path) -> ServerApp:
    return ServerApp(
        load_server_config(path), registry=CollectorRegistry(), host=PluginHost(autoload=False)
    )


@pytest.mark.parametrize(
    ("body", "where"),
    [
        (
            "assets:\n  gb7:\n    detectors:\n"
            "      - {name: k, plugin: kurtosis, params: {bogus: 1}}\n",
            "assets.gb7: detector 'k' (plugin 'kurtosis')",
        ),
        (
            "default_pipeline:\n  detectors:\n    - {plugin: kurtosis, params: {bogus: 1}}\n",
            "default_pipeline: detector 'kurtosis' (plugin 'kurtosis')",
        ),
    ],
)
def test_bad_detector_parameters_stop_the_start_naming_file_asset_and_detector(
    tmp_path: Path, body: str, where: str
) -> None:
    path = config_file(tmp_path, body)
    app = app_for(path)
    with pytest.raises(ConfigError) as info:
        app.start()
    message = str(info.value)
    assert str(path) in message and where in message and "bogus" in message
    assert app.grpc_port == 0 and app.metrics_port == 0  # nothing listened
    assert not (tmp_path / "state.sqlite").exists()  # nor was the store created


def test_good_pipelines_start(tmp_path: Path) -> None:
    path = config_file(tmp_path, "assets:\n  gb7:\n    detectors: [kurtosis]\n")
    with app_for(path) as app, socket.create_connection(("127.0.0.1", app.grpc_port), timeout=5):
        pass

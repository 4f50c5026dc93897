"""A real server on loopback for the resource-budget tests, and frames to send it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry

from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import PROTOCOL_VERSION
from gearwatch.v1 import ingest_pb2


def server_config(tmp_path: Path, **extra: Any) -> Path:
    """A server config on ``tmp_path``: ports picked by the system, a light pipeline."""
    path = tmp_path / "server.yaml"
    path.write_text(
        json.dumps(
            {
                "grpc": {"listen": "127.0.0.1:0"},
                "metrics": {"listen": "127.0.0.1:0"},
                "state": {"path": str(extra.pop("state", tmp_path / "state.sqlite"))},
                "default_pipeline": {"learn_revolutions": 20, "detectors": ["kurtosis"]},
                **extra,
            }
        )
    )
    return path


def start(config: Path) -> ServerApp:
    """The server of ``config``, started."""
    return ServerApp(load_server_config(config, {}), registry=CollectorRegistry()).start()


def frame(asset: str, sequence: int, length: int, seed: int = 0) -> ingest_pb2.Frame:
    """One revolution of ``length`` random float32 samples."""
    rng = np.random.default_rng([seed, sequence, length])
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=length,
        timestamp_unix_nano=int(time.time() * 1e9),
        samples=rng.standard_normal(length).astype("<f4").tobytes(),
    )


def hello(*assets: str) -> ingest_pb2.AgentMessage:
    """The Hello of a stream for ``assets``."""
    return ingest_pb2.AgentMessage(
        hello=ingest_pb2.Hello(assets=assets, protocol_version=PROTOCOL_VERSION, agent_id="test")
    )


def batch(*frames: ingest_pb2.Frame) -> ingest_pb2.AgentMessage:
    """One FrameBatch message."""
    return ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames))

"""#13.8 (server): a full disk gives agents a retryable status, a metric and one log line.

Two real ways to fill the store: SQLite's own ``max_page_count`` (the store's
``max_bytes``, which any test can use), and a real 8 MiB tmpfs filled by a
file (needs root to mount; skipped otherwise), under a real server on loopback.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import ValidFrame
from gearwatch.server.grpc_errors import status_for
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore, StoreFullError
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.h2_serving import batch, frame, hello, server_config, start

HOST = PluginHost(autoload=False)
PIPELINE = PipelineConfig(
    detectors=(DetectorSpec("optimal_filter", "optimal_filter"),), learn_revolutions=400
)
TIMEOUT = 20.0


def rows(asset: str, first: int, count: int, length: int) -> list[ValidFrame]:
    rng = np.random.default_rng([first, length])
    data = rng.standard_normal((count, length)).astype(np.float32).astype(np.float64)
    return [ValidFrame(asset, first + i, 1.7e9 + first + i, None, r) for i, r in enumerate(data)]


@pytest.mark.parametrize("length", [512, 2048])
def test_a_full_store_is_retryable_counted_and_logged_once(
    tmp_path: Path, length: int, caplog: pytest.LogCaptureFixture
) -> None:
    counted: list[str] = []
    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path, exclusive=True, max_bytes=1 << 20) as store:
        ingest = Ingest(
            ServerConfig(default_pipeline=PIPELINE),
            store,
            ServerMetrics(CollectorRegistry(), version="test"),
            HOST,
            store_errors=counted.append,
        )
        ingest.open_assets(["filler", "gb"])
        ingest.apply("filler", rows("filler", 0, 10, length))
        caplog.set_level(logging.INFO)
        sequence, failures = 0, 0
        for _ in range(400):  # the learning buffer grows until the file is full
            try:
                sequence = ingest.apply("gb", rows("gb", sequence, 8, length)) + 1
            except StoreFullError as exc:
                failures += 1
                assert status_for(exc)[0] is grpc.StatusCode.UNAVAILABLE
                assert "disk is full" in status_for(exc)[1]
                assert str(path) not in status_for(exc)[1]  # the path stays in the log
                if failures == 3:
                    break
        assert failures == 3, "the store never filled up"
        assert counted == ["disk_full"] * 3
        full_lines = [r for r in caplog.records if "state store full" in r.getMessage()]
        assert len(full_lines) == 1  # one line per episode, not per commit
        # nothing acknowledged that was not committed: memory and disk agree on the last commit
        assert store.load("gb").last_sequence == sequence - 1  # type: ignore[union-attr]
        assert ingest.open_assets(["gb"]) == {"gb": sequence - 1}
        assert store.delete("filler")  # space freed
        assert ingest.apply("gb", rows("gb", sequence, 8, length)) == sequence + 7
        assert any("writable again" in r.getMessage() for r in caplog.records)


@contextlib.contextmanager
def _tmpfs(size: str) -> Iterator[Path]:
    where = Path(f"/tmp/gearwatch-full-{uuid.uuid4().hex[:8]}")
    where.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        check=False,
    )
    if mounted.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)
        where.rmdir()


def _fill(where: Path) -> Path:
    """A file taking every free byte of ``where``."""
    filler = where / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        for size in (65536, 512, 1):
            with contextlib.suppress(OSError):
                while os.write(fd, b"\0" * size):
                    pass
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_under_a_real_server_makes_agents_retry(tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    with _tmpfs("8m") as disk:
        config = server_config(
            tmp_path,
            state=disk / "state.sqlite",
            default_pipeline={"learn_revolutions": 400, "detectors": ["optimal_filter"]},
        )
        app = start(config)
        target = f"127.0.0.1:{app.grpc_port}"
        try:
            acked = _stream(target, 0, 4)
            assert acked == 3
            filler = _fill(disk)
            with pytest.raises(grpc.RpcError) as ended:
                for first in range(4, 400, 8):  # the WAL reuses its pages for a while
                    acked = _stream(target, first, 8)
            assert ended.value.code() is grpc.StatusCode.UNAVAILABLE  # retried, not fatal
            assert "disk is full" in (ended.value.details() or "")
            filler.unlink()
            position = _welcome(target)
            assert position == acked  # the last acknowledged is the last committed
            assert _stream(target, acked + 1, 8) == acked + 8
        finally:
            app.stop()


def _stream(target: str, first: int, count: int) -> int:
    """Frames ``first..first+count-1`` on a new stream; the committed position acked."""
    channel = grpc.insecure_channel(target)
    try:
        stub = ingest_pb2_grpc.IngestStub(channel)
        frames = [frame("gb", s, 4096) for s in range(first, first + count)]
        replies = list(stub.Stream(iter([hello("gb"), batch(*frames)]), timeout=TIMEOUT))
        ack = replies[-1].ack
        assert not ack.rejections
        return int(ack.committed[0].committed_sequence)
    finally:
        channel.close()


def _welcome(target: str) -> int | None:
    channel = grpc.insecure_channel(target)
    try:
        stub = ingest_pb2_grpc.IngestStub(channel)
        welcome: ingest_pb2.ServerMessage = next(
            iter(stub.Stream(iter([hello("gb")]), timeout=TIMEOUT))
        )
        (position,) = welcome.welcome.positions
        return int(position.committed_sequence) if position.has_committed else None
    finally:
        channel.close()

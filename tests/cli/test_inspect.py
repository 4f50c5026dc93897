"""``gearwatch inspect`` against a running server that took a faulty gearbox's life."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from gearwatch.server.app import ServerApp
from tests.offline.test_inspect import assert_png
from tests.server.running import gearwatch
from tests.server.test_evidence import FAULTY, faulty_server

pytestmark = pytest.mark.integration

pytest.importorskip("matplotlib")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerApp]:
    with faulty_server(tmp_path_factory.mktemp("inspect") / "state.sqlite") as app:
        yield app


def test_inspect_writes_the_three_figures_and_the_records(
    server: ServerApp, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    done = gearwatch(
        "inspect", FAULTY, "--server", f"127.0.0.1:{server.grpc_port}", "--out", str(out)
    )
    assert done.returncode == 0, done.stderr
    for name in ("tsa.png", "orders.png", "trends.png"):
        assert_png(out / name, at_least=30_000)
    records = json.loads((out / "evidence.json").read_text())
    assert records[0]["type"] == "summary" and records[0]["asset"] == FAULTY
    assert any(r["type"] == "flag" and r["evidence"] for r in records)
    assert f"{FAULTY}: " in done.stdout and "tsa.png" in done.stdout


def test_inspect_of_an_unknown_asset_fails_with_not_found(
    server: ServerApp, tmp_path: Path
) -> None:
    out = tmp_path / "none"
    done = gearwatch(
        "inspect", "nobody", "--server", f"127.0.0.1:{server.grpc_port}", "--out", str(out)
    )
    assert done.returncode == 1
    assert "NOT_FOUND" in done.stderr and "nobody" in done.stderr
    assert not out.exists()

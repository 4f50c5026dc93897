"""``gearwatch status`` of an asset of several channels: one asset, its channels' detectors.

A real server takes two channels of one asset over gRPC; ``gearwatch status``
runs as a subprocess against it and against its state file afterwards. The
``ASSET#CHANNEL`` rows of the state file are grouped under their asset, not
listed as assets, and both forms show the same channels and detectors.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tests.cli.test_status_view import _status
from tests.server.running import gearwatch
from tests.server.test_channels import DETECTOR, LEARN, Server, _config, _feed

pytestmark = pytest.mark.integration


def _channel_detectors(row: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(d["channel"], d["name"]): d for d in row["detectors"]}


def test_status_groups_channels_under_their_asset_online_and_from_the_state_file(
    tmp_path: Path,
) -> None:
    with Server(_config(tmp_path)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            seq = _feed(stream, range(LEARN), 0, LEARN, spall=0.0)
            _feed(stream, range(100, 105), seq, 5, spall=40.0)
        finally:
            stream.close()
        target = f"127.0.0.1:{server.app.grpc_port}"
        live = _status("--server", target, "--json")
        table = _status("--server", target)
    stored = _status("--state", str(tmp_path / "state.sqlite"), "--json")
    stored_table = _status("--state", str(tmp_path / "state.sqlite"))
    for done in (live, table, stored, stored_table):
        assert done.returncode == 0, done.stderr
    for rows in (json.loads(live.stdout), json.loads(stored.stdout)):
        assert [r["asset"] for r in rows] == ["rig"]  # not rig#de, rig#nde
        (row,) = rows
        assert row["channels"] == ["de", "nde"]
        assert (row["committed_sequence"], row["revolutions"]) == (2 * (LEARN + 5) - 1, LEARN + 5)
        detectors = _channel_detectors(row)
        assert set(detectors) == {("", DETECTOR), ("de", DETECTOR), ("nde", DETECTOR)}
        assert detectors[("", DETECTOR)]["phase"] == "learning"  # no default-channel frame
        assert detectors[("nde", DETECTOR)]["phase"] == "monitoring"
        assert detectors[("nde", DETECTOR)]["cdd"] == 1
        assert detectors[("de", DETECTOR)]["phase"] == "monitoring"
    for text in (table.stdout, stored_table.stdout):
        (line,) = text.splitlines()[1:]
        assert line.startswith("rig (de, nde) ")
        assert f"[nde] {DETECTOR} S_d=" in line and "C_dd=1 (monitoring)" in line
        assert f"[de] {DETECTOR} S_d=" in line


def test_relearn_of_a_stopped_server_forgets_every_channel(tmp_path: Path) -> None:
    """A relearn on the state file must not leave a channel monitoring on its old baseline."""
    with Server(_config(tmp_path)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            _feed(stream, range(LEARN), 0, LEARN, spall=0.0)
        finally:
            stream.close()
    state = str(tmp_path / "state.sqlite")
    relearn = gearwatch("relearn", "rig", "--yes", "--state", state)
    assert relearn.returncode == 0, relearn.stderr
    (row,) = json.loads(_status("--state", state, "--json").stdout)
    # nothing learned is left on any channel (no baseline at all, or every one learning)
    detectors = row["detectors"] or []
    assert {d["phase"] for d in detectors if d["channel"]} <= {"learning"}

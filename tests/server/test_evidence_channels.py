"""Evidence of an asset of several vibration channels: records name the asset and the channel.

The store keeps a ring per channel (keyed ``ASSET#CHANNEL``); a record names
the asset by its own id and the channel apart, and an asset's response holds
the newest flagged records of all its channels within one ring's byte budget.
Then through a real server and ``gearwatch inspect`` in a subprocess.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import grpc
import pytest

from gearwatch.server.evidence import EvidenceStore, decode_records
from gearwatch.server.pipeline import Scored
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.running import gearwatch
from tests.server.test_channels import LEARN, Server, _config, _feed
from tests.server.test_evidence import Flagging, _pipeline, _results

TIMEOUT = 10.0


def _interleaved(store: EvidenceStore, blocks: int, size: int = 100) -> None:
    """Flag every revolution of channels "" and "nde" of asset gb, sequences interleaved."""
    for b in range(blocks):
        for offset, key in enumerate(("gb", "gb#nde")):
            frames = [SimpleNamespace(sequence=2 * b + offset, timestamp=1.7e9 + b)]
            store.observe(
                key, _pipeline(Flagging(size), b + 1), [Scored("d", b, _results(1))], frames
            )


def test_records_name_the_asset_and_the_channel_apart() -> None:
    store = EvidenceStore(capture_every=1)
    _interleaved(store, 3)
    records = decode_records(store.records_of(["gb", "gb#nde"]))
    summaries = [r for r in records if r["type"] == "summary"]
    flags = [r for r in records if r["type"] == "flag"]
    trends = [r for r in records if r["type"] == "trend"]
    assert [(s["asset"], s["channel"], s["records"], s["sent"]) for s in summaries] == [
        ("gb", "", 3, 3),
        ("gb", "nde", 3, 3),
    ]
    assert all(r["asset"] == "gb" for r in records)
    assert [(f["sequence"], f["channel"]) for f in flags] == [
        (s, "" if s % 2 == 0 else "nde") for s in range(6)
    ]  # oldest first across the channels
    assert sorted(t["channel"] for t in trends) == ["", "nde"]


@pytest.mark.parametrize("blocks", [4, 9, 17])
def test_an_assets_response_holds_its_channels_to_one_byte_budget(blocks: int) -> None:
    store = EvidenceStore(capture_every=1, max_bytes=20_000, max_record_bytes=8_000)
    _interleaved(store, blocks, size=400)  # about 3-4 kB a record
    raw = store.records_of(["gb", "gb#nde"])
    flags = [r for r in raw if json.loads(r)["type"] == "flag"]
    summaries = [json.loads(r) for r in raw if json.loads(r)["type"] == "summary"]
    assert sum(map(len, flags)) <= 20_000
    sequences = [json.loads(r)["sequence"] for r in flags]
    assert sequences == list(range(2 * blocks - len(flags), 2 * blocks))  # the newest, in order
    assert sum(s["sent"] for s in summaries) == len(flags)
    assert all(s["sent"] <= s["records"] for s in summaries)


def test_evidence_and_inspect_of_a_two_channel_asset(root: Path) -> None:
    with Server(_config(root)) as server:
        stream = server.stream()
        try:
            stream.hello("rig")
            seq = _feed(stream, range(LEARN), 0, LEARN, spall=0.0)
            _feed(stream, range(100, 110), seq, 10, spall=40.0)
        finally:
            stream.close()
        target = f"127.0.0.1:{server.app.grpc_port}"
        with grpc.insecure_channel(target) as channel:
            stub = ingest_pb2_grpc.AdminStub(channel)
            response = stub.Evidence(ingest_pb2.EvidenceRequest(asset="rig"), timeout=TIMEOUT)
        records = decode_records(list(response.records))
        flags = [r for r in records if r["type"] == "flag"]
        assert flags and {(f["asset"], f["channel"]) for f in flags} == {("rig", "nde")}
        assert {(s["asset"], s["channel"]) for s in records if s["type"] == "summary"} == {
            ("rig", ""),
            ("rig", "de"),
            ("rig", "nde"),
        }
        out = root / "inspect"
        done = gearwatch("inspect", "rig", "--server", target, "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "rig channel nde: 1 flagged records kept" in done.stdout, done.stdout
    assert "rig channel de: 0 flagged records kept" in done.stdout, done.stdout
    written = json.loads((out / "evidence.json").read_text())
    assert {r.get("channel") for r in written if r["type"] == "flag"} == {"nde"}


@pytest.fixture
def root(tmp_path: Path) -> Path:
    return tmp_path

"""The inspection writer on synthetic records, and the offline collector on a simulated life."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.offline.inspect import EvidenceCollector, load_records, write_inspection
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost

pytest.importorskip("matplotlib")

PNG = b"\x89PNG\r\n\x1a\n"
P, TEETH = 720, 18


def assert_png(path: Path, *, at_least: int = 10_000) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG, f"{path} is not a PNG"
    assert len(data) >= at_least, f"{path} is only {len(data)} bytes"


def _evidence(fault_tooth: int) -> dict[str, Any]:
    angle = np.arange(P) / P
    tsa = np.cos(2 * np.pi * TEETH * angle) + 0.1 * np.cos(2 * np.pi * angle) + 2.0
    tsa[fault_tooth * P // TEETH] += 1.5
    difference = np.zeros(P)
    difference[fault_tooth * P // TEETH] = 1.5
    orders = np.abs(np.fft.rfft(tsa - tsa.mean())) * 2 / P
    mesh = list(range(TEETH, P // 2, TEETH))
    return {
        "kind": "tsa",
        "samples_per_rev": P,
        "decimation": 1,
        "window": 16,
        "hop": 16,
        "revolutions_averaged": 16,
        "teeth": TEETH,
        "shaft_harmonics": 10,
        "sidebands": 1,
        "tsa": tsa.tolist(),
        "residual": difference.tolist(),
        "difference": difference.tolist(),
        "orders": orders.tolist(),
        "shaft_orders": list(range(1, 11)),
        "mesh_orders": mesh,
        "sideband_orders": sorted(k + s for k in mesh for s in (-1, 1)),
        "indicators": {"fm4": 40.0, "tsa_crest": 2.5},
        "z": {"fm4": 30.0, "tsa_crest": 0.5},
        "healthy": {"fm4": 3.0, "tsa_crest": 2.4},
    }


def _records(with_tsa: bool = True) -> list[dict[str, Any]]:
    revolutions = list(range(0, 800, 16))
    score = [1.0 + (r > 400) * (r - 400) / 10 for r in revolutions]
    flag = {
        "type": "flag",
        "asset": "gb-synthetic",
        "detector": "gear_health",
        "plugin": "gear_health",
        "revolution": 784,
        "sequence": 784,
        "timestamp": 1.7e9,
        "score": 39.4,
        "threshold": 5.0,
        "severity": 7.9,
        "extras": {},
        "evidence_revolution": 789,
        "evidence": _evidence(5) if with_tsa else None,
        "evidence_omitted": None,
    }
    trend = {
        "type": "trend",
        "asset": "gb-synthetic",
        "detector": "gear_health",
        "plugin": "gear_health",
        "every": 16,
        "revolution": revolutions,
        "score": score,
        "threshold": [5.0] * len(revolutions),
        "cdd": [int(s >= 5.0) for s in score],
        "learning": [r < 64 for r in revolutions],
        "extras": {"fm4": [3.0 * s for s in score], "tsa_crest": [2.4] * len(revolutions)},
    }
    summary = {"type": "summary", "asset": "gb-synthetic", "records": 1}
    return [summary, flag, trend]


def test_synthetic_records_give_the_three_figures_and_the_json(tmp_path: Path) -> None:
    written = write_inspection(_records(), tmp_path / "out")
    names = [p.name for p in written]
    assert names == ["evidence.json", "tsa.png", "orders.png", "trends.png"]
    for path in written[1:]:
        assert_png(path)
    assert load_records(written[0]) == json.loads(json.dumps(_records()))


def test_encoded_records_are_accepted_as_the_server_sends_them(tmp_path: Path) -> None:
    encoded = [json.dumps(r).encode() for r in _records()]
    assert len(write_inspection(encoded, tmp_path)) == 4


def test_without_tsa_evidence_only_the_trends_are_drawn(tmp_path: Path) -> None:
    written = write_inspection(_records(with_tsa=False), tmp_path)
    assert [p.name for p in written] == ["evidence.json", "trends.png"]
    assert not (tmp_path / "tsa.png").exists()


def test_nothing_kept_writes_the_json_alone(tmp_path: Path) -> None:
    written = write_inspection([{"type": "summary", "asset": "gb", "records": 0}], tmp_path)
    assert [p.name for p in written] == ["evidence.json"]


def test_the_collector_keeps_what_the_server_would_from_a_replay(tmp_path: Path) -> None:
    config = PipelineConfig(
        detectors=(
            DetectorSpec("gear_health", "gear_health", {"teeth": 20}),
            DetectorSpec("rms", "rms"),
        ),
        learn_revolutions=50,
    )
    pipeline = AssetPipeline("replay", config, PluginHost(autoload=False))
    collector = EvidenceCollector("gb-replay")
    sim = GearboxSimulator(GearboxModel(), seed=0)
    for day in range(1, 10):
        collector(pipeline, pipeline.process(sim.revolutions(50, float(day))))
    records = collector.records()
    flags = [r for r in records if r["type"] == "flag"]
    assert flags and all(f["revolution"] >= 250 for f in flags)  # spall from day 6
    assert {r["detector"] for r in records if r["type"] == "trend"} == {"gear_health", "rms"}
    assert records[0]["capture_every"] == 16
    written = collector.write(tmp_path)
    assert [p.name for p in written] == ["evidence.json", "tsa.png", "orders.png", "trends.png"]
    assert_png(written[1], at_least=30_000)

"""The benchmark command runs and writes what it promises; no speed is ever asserted.

Each test runs ``benchmarks/run.py --quick`` on its smallest pieces in a real
subprocess, as a user would, and checks the structure of the JSON file, the
printed table and the files beside it. The figures themselves depend on the
machine and its load, so they are only checked to be numbers.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
RUN = ROOT / "benchmarks" / "run.py"
ROW_KEYS = {"benchmark", "figure", "baseline", "ratio", "target", "verdict"}


def _run(tmp_path: Path, only: str) -> tuple[dict[str, Any], str]:
    out = tmp_path / "results.json"
    done = subprocess.run(
        [sys.executable, str(RUN), "--quick", "--only", only, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    results: dict[str, Any] = json.loads(out.read_text())
    return results, done.stdout


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def test_detectors_and_memory_write_the_table_and_the_json(tmp_path: Path) -> None:
    results, stdout = _run(tmp_path, "detectors,memory")

    assert {"machine", "source", "detectors", "memory", "table"} <= results.keys()
    assert {"server", "latency", "scaling", "profile"}.isdisjoint(results)
    machine = results["machine"]
    assert {"cpu_model", "cores_usable", "python", "numpy", "load_average"} <= machine.keys()
    assert len(machine["load_average"]) == 3

    detectors = results["detectors"]
    rates = detectors["revolutions_per_cpu_second"]
    assert set(rates) == {
        "optimal_filter",
        "kurtosis",
        "cepstrum",
        "gear_health",
        "optimal_filter_residual",
        "kalman_loop",
    }
    assert all(_is_number(v) for v in rates.values())
    assert set(detectors["ratio_vs_kalman_loop"]) == set(rates) - {"kalman_loop"}
    # the loop baseline computes the same σ_r² as the fast filter, so the ratio is fair
    assert detectors["loop_vs_filter_max_relative_difference"] < 1e-6
    # the default pipeline's detectors against its budget, beside the previous default
    pipelines = detectors["pipelines"]
    assert pipelines["default"]["detectors"] == ["optimal_filter", "gear_health"]
    assert pipelines["previous"]["detectors"] == [
        "optimal_filter",
        "kurtosis",
        "cepstrum",
        "gear_health",
    ]
    for name in ("default", "previous"):
        for block in (16, 8):
            assert _is_number(pipelines[name][f"us_per_revolution_block_{block}"])
    assert isinstance(pipelines["target_met"], bool)

    memory = results["memory"]
    assert _is_number(memory["traced_bytes_per_asset"])
    assert _is_number(memory["persisted_state_bytes_per_asset"])
    assert memory["top_lines_bytes_per_asset"]

    table = results["table"]
    assert all(set(row) == ROW_KEYS for row in table)
    assert {row["benchmark"][0] for row in table} == {"1", "4"}
    assert "baseline (same run)" in stdout
    assert str(tmp_path / "results.json") in stdout
    assert not (tmp_path / "results_profile.txt").exists()


@pytest.mark.integration
def test_the_profile_runs_the_server_over_grpc_and_writes_its_listing(tmp_path: Path) -> None:
    results, stdout = _run(tmp_path, "profile")

    profile = results["profile"]
    assert profile["window"]["revolutions"] > 0
    assert profile["window"]["rejected"] == 0
    assert all(_is_number(share) for share in profile["shares"].values())
    listing = (tmp_path / "results_profile.txt").read_text()
    assert "top 30 by tottime" in listing
    assert "ingest_stream.py" in listing or "grpc_service.py" in listing  # the server's own code
    assert "Profile of the server" in stdout


def test_commit_reports_bytes_per_batch_and_assets_per_fsync(tmp_path: Path) -> None:
    results, stdout = _run(tmp_path, "commit")

    commit = results["commit"]
    assert set(commit["pipelines"]) == {"all", "optimal_filter", "noop"}
    for figures in commit["pipelines"].values():
        assert figures["records"] == figures["assets"] * figures["batches_per_asset"]
        assert 1 <= figures["records_per_transaction"] <= figures["assets"]
        assert _is_number(figures["bytes_per_asset_batch"])
        assert _is_number(figures["whole_record_bytes"])
    mid = commit["at_window_end"]
    assert mid["records"] == mid["assets"] * mid["batches_per_asset"]
    assert set(commit["detector_bytes_per_asset_batch"]) == {"as_fed", "at_window_end"}
    assert all(_is_number(v) for v in commit["detector_bytes_per_asset_batch"].values())
    assert {row["benchmark"][0] for row in results["table"]} == {"6"}
    assert "kB/asset·batch" in stdout

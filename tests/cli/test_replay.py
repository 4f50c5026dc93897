"""Bad input for replay: a clear message naming the file, and a documented outcome."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.cli.main import main


@pytest.fixture
def good(tmp_path: Path) -> list[Path]:
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=1)
    paths = []
    for day in (1, 2):
        path = tmp_path / f"day{day}.npy"
        np.save(path, sim.revolutions(30, float(day)).ravel())
        paths.append(path)
    return paths


LEARN = 25
"""Learning revolutions of these tests: the least every default detector can learn on."""

DEFAULTS = 7
"""Default detectors of replay and compare (`gearwatch.cli.replay.OFFLINE_PIPELINE`)."""


def _replay(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    code = main(["replay", "--quiet", "--learn-revolutions", str(LEARN), *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_jsonl_rows_carry_the_required_fields(
    good: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = _replay(capsys, *good)
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) == 60 * DEFAULTS
    first = rows[0]
    assert {"file", "revolution", "detector", "phase", "score", "threshold", "cdd"} <= set(first)
    of = [r for r in rows if r["detector"] == "optimal_filter"]
    assert [r["phase"] for r in of].count("learning") == LEARN
    assert all("residual_variance" in r for r in of)
    assert [r["revolution"] for r in of if r["file"] == str(good[1])] == list(range(30))
    cep = [r for r in rows if r["detector"] == "cepstrum"]
    assert cep[0]["score"] is None  # the window is not full yet: null, never NaN


def test_csv_output(good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "rows.csv"
    code, _, _ = _replay(capsys, *good, "--out", out, "--detector", "optimal_filter")
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 60
    assert rows[0].keys() >= {"file", "revolution", "phase", "score", "residual_variance"}


def test_plot_is_written(
    good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "replay.png"
    code, _, _ = _replay(capsys, *good, "--plot", png, "--out", tmp_path / "rows.jsonl")
    assert code == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _bad_files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "nan": tmp_path / "nan.npy",
        "empty": tmp_path / "empty.npy",
        "truncated": tmp_path / "truncated.npy",
        "unknown": tmp_path / "data.xyz",
        "short": tmp_path / "short.npy",
    }
    signal = np.random.default_rng(0).standard_normal(2400)
    signal[100] = np.nan
    np.save(files["nan"], signal)
    files["empty"].write_bytes(b"")
    np.save(files["truncated"], np.ones(5000))
    files["truncated"].write_bytes(files["truncated"].read_bytes()[:2000])
    files["unknown"].write_text("1,2,3\n")
    np.save(files["short"], np.ones(100))
    return files


@pytest.mark.parametrize("kind", ["nan", "empty", "truncated", "unknown"])
def test_unreadable_file_is_named_skipped_and_the_rest_replayed(
    kind: str, good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _bad_files(tmp_path)[kind]
    code, out, err = _replay(capsys, good[0], bad, good[1])
    assert code == 1
    assert f"skipped {bad}:" in err
    assert len(out.splitlines()) == 60 * DEFAULTS  # both good files were replayed


def test_stop_on_error_stops_at_the_bad_file(
    good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _bad_files(tmp_path)["nan"]
    code, out, err = _replay(capsys, good[0], bad, good[1], "--stop-on-error")
    assert code == 1
    assert str(bad) in err and "NaN" in err
    assert len(out.splitlines()) == 30 * DEFAULTS  # only the first file


def test_file_shorter_than_a_revolution_is_counted_not_fatal(
    good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    short = _bad_files(tmp_path)["short"]
    code, _, err = (
        main(["replay", "--learn-revolutions", str(LEARN), str(good[0]), str(short), str(good[1])]),
        *capsys.readouterr(),
    )
    assert code == 0
    assert f"{short}: 0 revolutions, 100 samples dropped" in err


def test_learning_period_longer_than_the_data(
    good: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["replay", "--quiet", "--learn-revolutions", "500", *map(str, good)])
    err = capsys.readouterr().err
    assert code == 1
    assert "learning period is 500 revolutions" in err and "only 60" in err


def test_missing_csv_column_and_mat_variable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from scipy.io import savemat

    table = tmp_path / "two.csv"
    np.savetxt(table, np.random.default_rng(0).standard_normal((2400, 2)), delimiter=",")
    code, _, err = _replay(capsys, table, "--channel", "5")
    assert code == 1 and str(table) in err and "column" in err
    mat = tmp_path / "rec.mat"
    savemat(mat, {"X097_DE_time": np.ones((2400, 1)), "X097_FE_time": np.ones((2400, 1))})
    code, _, err = _replay(capsys, mat, "--variable", "nope")
    assert code == 1 and str(mat) in err and "X097_DE_time" in err


def test_config_errors_name_the_file_and_key(
    tmp_path: Path, good: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "pipeline.yaml"
    config.write_text("learn_revolutions: many\n")
    code, _, err = _replay(capsys, *good, "--config", config)
    assert code == 2 and f"{config}.learn_revolutions" in err
    config.write_text("detectors: [{plugin: optimal_filter, params: {order: 0}}]\n")
    code, _, err = _replay(capsys, *good, "--config", config)
    assert code == 2 and "order" in err
    config.write_text("detectors: [\n")
    code, _, err = _replay(capsys, *good, "--config", config)
    assert code == 2 and "not valid YAML" in err and str(config) in err


def test_config_file_chooses_detectors_and_framing(
    tmp_path: Path, good: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "pipeline.yaml"
    config.write_text(
        "framing: {samples_per_rev: 1200}\nlearn_revolutions: 10\n"
        "detectors:\n  - name: of_fixed\n    plugin: optimal_filter\n    params: {fm: 1.21}\n"
    )
    code = main(["replay", "--quiet", "--config", str(config), *map(str, good)])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 0
    assert {r["detector"] for r in rows} == {"of_fixed"}
    assert sum(r["phase"] == "learning" for r in rows) == 10


# -- baselines: --baseline-out, --baseline ------------------------------------------------

TWO = ("--detector", "optimal_filter", "--detector", "kurtosis")


@pytest.fixture
def learned(good: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    """A baseline learned on the first day (20 revolutions learned, 10 monitored)."""
    path = tmp_path / "day1.baseline.json"
    code = main(
        ["replay", "--learn-revolutions", "20", *TWO, str(good[0]), "--baseline-out", str(path)]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"baseline written to {path}: detectors optimal_filter, kurtosis; 30 revolutions" in err
    return path


def test_a_saved_baseline_scores_the_next_day_as_one_replay_of_both(
    good: list[Path], learned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["replay", "--quiet", "--learn-revolutions", "20", *TWO, *map(str, good)])
    assert code == 0
    both = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    # no --learn-revolutions, no --samples-per-rev: both come from the baseline
    code = main(["replay", "--quiet", *TWO, str(good[1]), "--baseline", str(learned)])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 0
    assert {r["phase"] for r in rows} == {"monitoring"}
    assert rows == [r for r in both if r["file"] == str(good[1])]


def test_compare_from_a_baseline_learns_nothing(
    good: list[Path], learned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["compare", "--quiet", *TWO, str(good[1]), "--baseline", str(learned)])
    out = capsys.readouterr().out
    assert code == 0
    assert "learning" not in out and f"| {good[1]} |" in out


def test_a_damaged_baseline_is_refused_naming_the_file(
    good: list[Path], learned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = bytearray(learned.read_bytes())
    data[200] ^= 0x01
    learned.write_bytes(bytes(data))
    code = main(["replay", "--quiet", *TWO, str(good[1]), "--baseline", str(learned)])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert f"gearwatch replay: error: {learned}: fails its sha256 checksum" in err


@pytest.mark.parametrize(
    ("extra", "shown"),
    [
        (("--samples-per-rev", "1024"), "revolutions of 1024 samples here, the baseline was"),
        (("--learn-revolutions", "25"), "learn_revolutions 20 → 25"),
        (("--detector", "rms"), "detector 'rms' is not in the baseline"),
    ],
    ids=["revolution length", "learning length", "detector it lacks"],
)
def test_a_baseline_that_does_not_fit_is_refused_naming_what_differs(
    good: list[Path],
    learned: Path,
    capsys: pytest.CaptureFixture[str],
    extra: tuple[str, ...],
    shown: str,
) -> None:
    rows = learned.with_name("rows.jsonl")
    rows.write_text("kept\n")
    args = ["replay", "--quiet", *TWO, *extra, str(good[1]), "--baseline", str(learned)]
    code = main([*args, "--out", str(rows)])
    err = capsys.readouterr().err
    assert code == 2
    assert f"{learned} does not fit" in err and shown in err
    assert rows.read_text() == "kept\n"  # refused before the output was opened


def test_a_changed_parameter_in_the_config_is_refused_naming_it(
    good: list[Path], learned: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "pipeline.yaml"
    config.write_text(
        "detectors:\n  - {plugin: optimal_filter, params: {relative: true}}\n  - kurtosis\n"
    )
    code = main(
        ["compare", "--quiet", "--config", str(config), str(good[1]), "--baseline", str(learned)]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert f"{learned} does not fit" in err
    assert "detector 'optimal_filter': params.relative false → true" in err


def test_no_baseline_is_written_when_learning_cannot_finish(
    good: list[Path], learned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = learned.read_bytes()
    args = ["replay", "--quiet", "--learn-revolutions", "500", *TWO, *map(str, good)]
    code = main([*args, "--baseline-out", str(learned)])
    err = capsys.readouterr().err
    assert code == 1 and "learning period is 500 revolutions" in err
    assert learned.read_bytes() == before


def test_inspect_writes_the_evidence_of_the_flagged_revolutions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--inspect DIR``: what the server would keep for a spalled gear, and its plots."""
    files = []
    for day, seed in ((1, 4), (8, 4)):  # day 8 of a gear spalling from day 6
        sim = GearboxSimulator(GearboxModel(spall_onset_day=6.0), seed=seed)
        files.append(tmp_path / f"day{day}.npy")
        np.save(files[-1], sim.revolutions(60, float(day)).astype(np.float32).ravel())
    out = tmp_path / "inspect"
    code = main(
        ["compare", *map(str, files), "--detector", "optimal_filter", "--inspect", str(out)]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    records = json.loads((out / "evidence.json").read_text(encoding="utf-8"))
    flags = [r for r in records if r["type"] == "flag"]
    assert flags and {r["detector"] for r in flags} == {"optimal_filter"}
    assert min(r["revolution"] for r in flags) >= 60  # all from the spalled day
    assert (out / "trends.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"inspection written to {out}" in err

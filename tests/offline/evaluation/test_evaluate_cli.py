"""``gearwatch evaluate`` end to end on the quick simulated slice (two seeds), and its errors.

The assertions are on the report's shape (every detector in every table, each
at its own policy, no f_m for a detector without one) and on outcomes the
simulator makes certain (the spall's onset day for the paper's detector, no
alarm on a healthy twin), never on a figure read off a run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from gearwatch.cli import evaluate as cli
from gearwatch.offline.evaluation.datasets import (
    DETECTORS,
    SIM_DRIFT_GROUPS,
    SIM_TWIN_GROUP,
    SIM_VARIANTS,
)


def _evaluate(*args: str) -> int:
    parser = argparse.ArgumentParser(prog="gearwatch")
    cli.register(parser.add_subparsers(dest="command", required=True))
    parsed = parser.parse_args(["evaluate", *args])
    return int(parsed.func(parsed))


def _row(text: str, first_cell: str) -> list[str]:
    line = next(li for li in text.splitlines() if li.startswith(f"| {first_cell} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("evaluation")
    assert _evaluate("--quick", "--only", "simulated", str(out), "--quiet") == 0
    return out


def test_the_report_and_its_figures_are_written(report: Path) -> None:
    text = (report / "README.md").read_text(encoding="utf-8")
    assert text.startswith("# Evaluation")
    for figure in ("simulated.png", "simulated_seeds.png", "false_alarms.png"):
        assert (report / figure).stat().st_size > 1000
        assert f"]({figure})" in text


def _section(text: str, start: str, end: str) -> str:
    return text.split(start, 1)[1].split(end, 1)[0]


def _rows(section: str) -> dict[str, list[str]]:
    """Detector rows of the tables in ``section``, by detector (the first table wins)."""
    rows: dict[str, list[str]] = {}
    for line in section.splitlines():
        line = line.strip()
        if line.startswith("| `"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows.setdefault(cells[0].strip("`"), cells[1:])
    return rows


def test_the_first_seed_tables_have_every_detector_and_the_day_six_alarm(report: Path) -> None:
    text = (report / "README.md").read_text(encoding="utf-8")
    spall = _rows(_section(text, "**spall from day 6, seed 0**", "**healthy twin, seed 0**"))
    twin = _rows(_section(text, "**healthy twin, seed 0**", "![per-day"))
    assert list(spall) == list(twin) == list(DETECTORS)
    assert spall["optimal_filter"][-1] == "6"  # the paper's result
    assert spall["kurtosis"][-1] not in ("2", "3", "4", "5", "6")  # a baseline, later
    assert all(cells[-1] == "never" for cells in twin.values())
    assert all(cells[4] == "0 %" for cells in spall.values())  # day 5: before the spall


def test_the_seed_sweep_counts_every_seed_for_every_detector(report: Path) -> None:
    text = (report / "README.md").read_text(encoding="utf-8")
    sweep = _rows(_section(text, "**The spall run, 2 seeds**", "**The healthy twins**"))
    assert list(sweep) == list(DETECTORS)
    for cells in sweep.values():
        seeds = sum(int(part.split("×")[1]) for part in cells[1].split(" · "))
        assert seeds == 2
    assert sweep["optimal_filter"][1] == "6 ×2"
    assert sweep["gear_health"][0] == "pfa"
    assert sweep["rms"][0] == "max · f_m"
    twins = _rows(_section(text, "**The healthy twins**", "**spall from day 6, seed 0**"))
    assert list(twins) == list(DETECTORS)
    assert all(len(cells) == 7 for cells in twins.values())  # 3 × (rate, runs), response


def test_the_scorecard_judges_every_detector(report: Path) -> None:
    text = (report / "README.md").read_text(encoding="utf-8")
    card = _rows(_section(text, "## Scorecard", "## Method"))
    assert list(card) == list(DETECTORS)
    for cells in card.values():
        assert cells[0].startswith(("✓", "✗"))  # the simulated aim is measured
        assert cells[1] == "n/a"  # FEMTO did not run
    assert card["optimal_filter"][0] == "✓ 2/2 seeds"


def test_the_fm_table_holds_only_the_max_mean_detectors(report: Path) -> None:
    text = (report / "README.md").read_text(encoding="utf-8")
    by_fm = _rows(_section(text, "**By f_m,", "**By pfa,"))
    assert set(by_fm) == set(DETECTORS) - {"gear_health", "gear_health_default"}
    assert "| detector | data-derived f_m | f_m = 1.1 | f_m = 1.21 |" in text
    by_pfa = [r for r in text.splitlines() if r.startswith("| `gear_health` | S")]
    assert len(by_pfa) == 4  # the four simulated stretches
    assert sum(r.startswith("| `gear_health_default` | S") for r in text.splitlines()) == 4
    own = _rows(_section(text, "**At each detector's own threshold**", "**By f_m,"))
    assert set(own) == set(DETECTORS)


def test_the_findings_say_where_the_recommended_detector_loses(report: Path) -> None:
    findings = _section((report / "README.md").read_text(encoding="utf-8"), "## Findings", "##")
    assert "`gear_health` (the detector the README recommends for gearboxes) meets:" in findings
    assert "It misses:" in findings
    table = _rows(findings.split("Where each detector wins and loses", 1)[1])
    assert set(table) == set(DETECTORS)


def test_missing_data_asked_for_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = _evaluate("--only", "femto", "--data", str(tmp_path / "none"), str(tmp_path))
    assert code == 2
    assert "femto_pronostia" in capsys.readouterr().err
    assert not (tmp_path / "README.md").exists()


def test_an_unknown_data_set_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _evaluate("--only", "femto,nasa", "out")
    assert exc.value.code == 2
    assert "nasa" in capsys.readouterr().err


def test_default_data_dir_follows_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(cli.DATA_ENV, str(tmp_path))
    assert cli.default_data_dir() == tmp_path
    monkeypatch.delenv(cli.DATA_ENV)
    assert cli.default_data_dir().parts[-2:] == ("shared", "data")


def test_missing_data_not_asked_for_is_skipped_and_said(tmp_path: Path) -> None:
    empty = tmp_path / "no-data"
    empty.mkdir()
    assert _evaluate("--quick", "--data", str(empty), str(tmp_path), "--quiet") == 0
    text = (tmp_path / "README.md").read_text(encoding="utf-8")
    for key in ("femto", "cwru", "spectraquest"):
        assert f"**{key} not run**" in text
    assert "## Simulated CETIM-like bench" in text


def test_the_gain_response_is_the_physics_of_each_score(report: Path) -> None:
    """A level follows the gain, a variance its square, a ratio of the signal not at all."""
    text = (report / "README.md").read_text(encoding="utf-8")
    twins = _rows(_section(text, "**The healthy twins**", "**spall from day 6, seed 0**"))
    steady = SIM_VARIANTS[SIM_TWIN_GROUP].gain(12.0)
    gains = [SIM_VARIANTS[g].gain(12.0) / steady for g in SIM_DRIFT_GROUPS]

    def response(name: str) -> list[float]:
        cells = twins[name][-1].replace("−", "-").split(" / ")
        return [float(c.removesuffix(" %")) / 100 for c in cells]

    assert response("rms") == pytest.approx([g - 1 for g in gains], abs=0.002)
    assert response("optimal_filter") == pytest.approx([g * g - 1 for g in gains], abs=0.003)
    for scale_free in ("gear_health", "kurtosis", "optimal_filter_relative", "fm4"):
        assert response(scale_free) == [0.0, 0.0], scale_free
        assert len(set(twins[scale_free][0:6:2])) == 1  # the same flags under every drift

"""The report's FEMTO Bearing1_1 first alarm, recomputed from the recordings.

Reads the shared data (``../shared/data`` beside the repository, or
``$GEARWATCH_SHARED_DATA``). Without it the test is skipped, except in CI
(``CI`` set), where missing data is a failure: the number in the committed
report must always be checked somewhere.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from gearwatch.cli.evaluate import default_data_dir
from gearwatch.offline.evaluation.datasets import DETECTORS, DataMissingError, femto
from gearwatch.offline.evaluation.runner import run_case
from gearwatch.offline.evaluation.summaries import LifeSummary, life_summary
from gearwatch.server.plugin_host import PluginHost

REPORT = Path(__file__).resolve().parents[3] / "docs" / "evaluation" / "README.md"
EXPECTED = "1401"
"""optimal_filter's first sustained alarm on Bearing1_1 (original record number)."""


def _reported(bearing: str, detector: str) -> str:
    """The first-alarm cell of the report's FEMTO table for ``bearing`` × ``detector``."""
    pattern = rf"^\| {bearing} \| {detector} \| ([\w/]+) \|"
    match = re.search(pattern, REPORT.read_text(encoding="utf-8"), re.MULTILINE)
    assert match, f"{REPORT} has no FEMTO row for {bearing} × {detector}"
    return match.group(1)


def test_the_report_shows_the_expected_first_alarm() -> None:
    assert _reported("Bearing1_1", "optimal_filter") == EXPECTED


@pytest.fixture(scope="module")
def bearing1_1(tmp_path_factory: pytest.TempPathFactory) -> LifeSummary:
    try:
        data = femto(default_data_dir(), bearings=("Bearing1_1",))
    except DataMissingError as exc:
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the shared data: {exc}")
        pytest.skip(f"FEMTO data not available: {exc}")
    (case,) = data.cases
    result = run_case(case, tmp_path_factory.mktemp("femto"), host=PluginHost(autoload=False))
    return life_summary(result)


def test_bearing1_1_first_alarm_recomputed_from_the_recordings(bearing1_1: LifeSummary) -> None:
    life = bearing1_1
    alarm = life.alarms["optimal_filter"]
    assert alarm is not None
    assert life.records[alarm] == EXPECTED == _reported("Bearing1_1", "optimal_filter")
    assert life.rms_doubling is not None
    assert life.records[life.rms_doubling] == _reported_doubling("Bearing1_1")


def test_every_detector_in_the_report_is_what_a_replay_gives(bearing1_1: LifeSummary) -> None:
    """The committed report is current for every detector, the new ones included."""
    assert set(bearing1_1.alarms) == {d for d in DETECTORS if _reported("Bearing1_1", d) != "n/a"}
    for name, alarm in bearing1_1.alarms.items():
        expected = "never" if alarm is None else bearing1_1.records[alarm]
        assert _reported("Bearing1_1", name) == expected, name


def _reported_doubling(bearing: str) -> str:
    pattern = rf"^\| {bearing} \| optimal_filter \|.*\| (\w+) \|$"
    match = re.search(pattern, REPORT.read_text(encoding="utf-8"), re.MULTILINE)
    assert match, f"{REPORT} has no RMS-doubling cell for {bearing}"
    return match.group(1)

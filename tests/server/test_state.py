"""The typed asset record: round trips, strict reading, fingerprints and what differs."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import (
    AssetState,
    LatestResult,
    StateRecordError,
    capture,
    identify_pipeline,
    mismatches,
)
from gearwatch.server.state_summary import StateSummary

HOST = PluginHost(autoload=False)
LEARN = 10


def _pipeline(**params: Any) -> AssetPipeline:
    spec = DetectorSpec("optimal_filter", "optimal_filter", params)
    return AssetPipeline("gb", PipelineConfig((spec,), learn_revolutions=LEARN), HOST)


def _record(pipeline: AssetPipeline, revolutions: int) -> AssetState:
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=1).revolutions(revolutions, 1)
    pipeline.process(rows)
    latest = {"optimal_filter": LatestResult(cdd=1, score=2.0, threshold=1.5)}
    return capture(
        pipeline,
        identify_pipeline(pipeline, HOST.registrations()),
        latest=latest,
        samples_per_rev=rows.shape[1],
        last_timestamp=1.7e9,
    )


@pytest.mark.parametrize("revolutions", [LEARN // 2, LEARN + 3])
def test_a_captured_record_round_trips(revolutions: int) -> None:
    record = _record(_pipeline(), revolutions)
    again = AssetState.from_json("gb", record.to_json())
    assert again == record
    restored = _pipeline()
    restored.restore_state(again.pipeline_state())
    assert restored.save_state() == _pipeline_state_after(revolutions)


def _pipeline_state_after(revolutions: int) -> dict[str, Any]:
    pipeline = _pipeline()
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=1).revolutions(revolutions, 1)
    pipeline.process(rows)
    return pipeline.save_state()


def test_a_learning_slot_keeps_no_latest_results() -> None:
    (slot,) = _record(_pipeline(), LEARN // 2).slots
    assert (slot.phase.value, slot.learned, slot.latest) == ("learning", LEARN // 2, None)
    (slot,) = _record(_pipeline(), LEARN + 1).slots
    assert slot.phase.value == "monitoring" and slot.latest is not None


def _mutate(text: str, change: Any) -> str:
    data = json.loads(text)
    change(data)
    return json.dumps(data)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda d: d.update(version=1), "stored state version 1"),
        (lambda d: d.update(asset="other"), "is of asset 'other'"),
        (lambda d: d.update(extra=1), "unknown keys \\['extra'\\]"),
        (lambda d: d.pop("slots"), "missing keys \\['slots'\\]"),
        (lambda d: d.update(revolutions=-1), "revolutions: expected an integer"),
        (lambda d: d["slots"][0].update(fingerprint="abc"), "fingerprint: expected a sha256"),
        (lambda d: d["slots"][0].update(phase="sleeping"), "phase: expected"),
        (lambda d: d["slots"][0].update(phase="learning"), "latest: expected null while learning"),
        (lambda d: d["slots"][0]["latest"].update(cdd=2), "cdd: expected 0 or 1"),
    ],
)
def test_reading_is_strict_and_names_the_asset(change: Any, expected: str) -> None:
    text = _mutate(_record(_pipeline(), LEARN + 1).to_json(), change)
    with pytest.raises(StateRecordError, match=expected) as info:
        AssetState.from_json("gb", text)
    assert str(info.value).startswith("asset 'gb'")


def test_not_json_is_refused() -> None:
    with pytest.raises(StateRecordError, match="asset 'gb': stored state is not JSON"):
        AssetState.from_json("gb", "{")


_ROW_FAULTS = [
    lambda d: d.update(version=3),
    lambda d: d.update(asset="other"),
    lambda d: d.update(extra=1),
    lambda d: d.pop("last_timestamp"),
    lambda d: d.update(learn_revolutions=0),
    lambda d: d.update(revolutions=True),
    lambda d: d.update(samples_per_rev=0),
    lambda d: d.update(last_timestamp="noon"),
    lambda d: d.update(slots={}),
    lambda d: d["slots"].append(7),
    lambda d: d["slots"][0].update(name=""),
    lambda d: d["slots"][0].update(plugin=None),
    lambda d: d["slots"][0].update(plugin_version=2),
    lambda d: d["slots"][0].update(fingerprint="A" * 64),
    lambda d: d["slots"][0].update(phase="sleeping"),
    lambda d: d["slots"][0].update(learned=-1),
    lambda d: d["slots"][0].pop("latest"),
    lambda d: d["slots"][0].update(phase="learning"),
    lambda d: d["slots"][0]["latest"].update(cdd=True),
    lambda d: d["slots"][0]["latest"].update(score=float("inf")),
    lambda d: d["slots"][0]["latest"].update(threshold="high"),
    lambda d: d["slots"][0]["latest"].pop("residual_variance"),
]
"""Faults in the fields a row's summary reads: a start must refuse each as a restore does."""


@pytest.mark.parametrize("fault", range(len(_ROW_FAULTS)))
def test_a_summary_refuses_a_row_as_the_whole_record_does(fault: int) -> None:
    text = _mutate(_record(_pipeline(), LEARN + 1).to_json(), _ROW_FAULTS[fault])
    with pytest.raises(StateRecordError) as whole:
        AssetState.from_json("gb", text)
    with pytest.raises(StateRecordError) as summary:
        StateSummary.from_row_text("gb", text)
    assert str(summary.value) == str(whole.value)
    assert str(summary.value).startswith("asset 'gb'")


@pytest.mark.parametrize(
    "change",
    [
        lambda d: d["slots"][0].update(params=None),
        lambda d: d["slots"][0].update(state=[1]),
        lambda d: d.update(sensor_faults="none"),
    ],
)
def test_a_summary_leaves_the_bulk_to_the_restore(change: Any) -> None:
    """Parameters, detector state and sensor faults may be parts: a summary does not read them."""
    record = _record(_pipeline(), LEARN + 1)
    text = _mutate(record.to_json(), change)
    assert StateSummary.from_row_text("gb", text) == StateSummary.of(record)
    with pytest.raises(StateRecordError, match="asset 'gb'"):
        AssetState.from_json("gb", text)


@pytest.mark.parametrize("revolutions", [LEARN // 2, LEARN + 1, 3 * LEARN])
def test_a_summary_of_a_row_is_that_of_its_record(revolutions: int) -> None:
    record = _record(_pipeline(), revolutions)
    summary = StateSummary.from_row_text("gb", record.to_json())
    assert summary == StateSummary.of(record)
    assert summary.latest() == record.latest()


def test_the_summaries_import_alone_and_keep_their_old_names() -> None:
    """A fresh interpreter imports the summaries first (no import cycle with the record).

    The store modules import the summaries from `gearwatch.server.state`;
    those names must be the summary module's own classes.
    """
    code = (
        "import gearwatch.server.state_summary as summary\n"
        "import gearwatch.server.state as state\n"
        "names = ('StateSummary', 'RecordSummary', 'SlotSummary', 'LatestResult',\n"
        "         'StateRecordError', 'STATE_VERSION')\n"
        "assert all(getattr(state, n) is getattr(summary, n) for n in names)\n"
        "assert set(names) <= set(state.__all__)\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert (done.returncode, done.stdout.strip()) == (0, "ok"), done.stderr


def _fingerprint(**params: Any) -> str:
    pipeline = _pipeline(**params)
    (identity,) = identify_pipeline(pipeline, HOST.registrations())
    return identity.fingerprint


def test_the_fingerprint_is_of_the_resolved_parameters() -> None:
    plain = _fingerprint()
    assert _fingerprint(order=2, relative=False) == plain  # the defaults written out
    assert len({plain, _fingerprint(relative=True), _fingerprint(fm=1.5)}) == 3
    assert _fingerprint(measurement_noise_ratio=0.3) != plain
    longer = AssetPipeline("gb", replace(_pipeline().config, learn_revolutions=LEARN + 1), HOST)
    (identity,) = identify_pipeline(longer, HOST.registrations())
    assert identity.fingerprint != plain


def test_mismatches_name_each_differing_key_with_both_values() -> None:
    stored = _record(_pipeline(fm=1.21), LEARN + 1)
    now = _pipeline(fm=1.5, relative=True)
    (problem,) = mismatches(stored, identify_pipeline(now, HOST.registrations()))
    text = str(problem)
    assert text.startswith("asset 'gb', detector 'optimal_filter': ")
    assert "params.fm 1.21 → 1.5" in text and "params.relative false → true" in text
    same = identify_pipeline(_pipeline(fm=1.21), HOST.registrations())
    assert mismatches(stored, same) == []


def test_nan_in_a_detector_state_round_trips() -> None:
    record = _record(_pipeline(), LEARN // 2)
    (slot,) = record.slots
    odd = replace(record, slots=(replace(slot, detector_state={"x": [np.nan]}),))
    again = AssetState.from_json("gb", odd.to_json())
    assert np.isnan(again.slots[0].detector_state["x"][0])

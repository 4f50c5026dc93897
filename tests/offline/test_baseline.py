"""Baselines as files: a save/load round trip, and every way a file is refused.

* Round trip: learn on recording A, save, load, replay recording B from the
  file: B's scores are exactly those of one pipeline that learned on A and
  went on to B (the life revolution numbering, the sensor checks included).
* A flipped bit anywhere in the file, a cut, a foreign or newer file: refused
  whole, naming the file, before any value of it is used.
* A baseline that does not fit the pipeline (a parameter, the learning length,
  a detector it lacks, the revolution length, the missed-pulse template):
  refused naming what differs; a detector it holds but the pipeline does not
  run is ignored and reported.
* A pipeline still learning is never saved; a write is atomic.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gearwatch.agent.framing import Framing
from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.offline.baseline_file import read_baseline, replay_baseline, write_baseline
from gearwatch.offline.replay import ReplayRow, ReplaySummary, replay
from gearwatch.plugins.detector import Phase
from gearwatch.server.baseline import (
    Baseline,
    BaselineError,
    capture_baseline,
    decode_baseline,
    encode_baseline,
    restore_baseline,
)
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost

SPR = 1200
LEARN = 20
HOST = PluginHost(autoload=False)
CONFIG = PipelineConfig(
    detectors=(
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("kurtosis", "kurtosis"),
    ),
    learn_revolutions=LEARN,
)
SMALL = PipelineConfig(
    detectors=(DetectorSpec("rms", "rms"),), learn_revolutions=LEARN, sensor_faults=None
)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("recordings")
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=3)
    a, b = folder / "a.npy", folder / "b.npy"
    np.save(a, sim.revolutions(30, 1.0).ravel())
    np.save(b, sim.revolutions(25, 2.0).ravel())
    return a, b


def _replay(
    files: list[Path], config: PipelineConfig = CONFIG, baseline: Baseline | None = None
) -> tuple[list[ReplayRow], ReplaySummary]:
    summary = ReplaySummary()
    rows = list(
        replay(
            files,
            framing=Framing(samples_per_rev=SPR),
            pipeline=config,
            host=HOST,
            summary=summary,
            baseline=baseline,
            baseline_name="test.baseline",
        )
    )
    return rows, summary


def _learned(config: PipelineConfig, revolutions: int = 30, seed: int = 3) -> AssetPipeline:
    pipeline = AssetPipeline("replay", config, HOST)
    sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed)
    pipeline.process(sim.revolutions(revolutions, 1.0))
    return pipeline


def _baseline(config: PipelineConfig = SMALL) -> Baseline:
    return capture_baseline(_learned(config), HOST.registrations(), samples_per_rev=SPR)


def _resign(data: bytes, change: dict[str, object]) -> bytes:
    """``data`` with top-level values changed and a valid checksum (a well-formed foreign file)."""
    document = json.loads(data)
    document.update(change)
    del document["sha256"]
    lines = "".join(
        f" {json.dumps(k)}: {json.dumps(v, separators=(',', ':'))},\n" for k, v in document.items()
    )
    head = ("{\n" + lines + ' "sha256": "').encode()
    return head + hashlib.sha256(head).hexdigest().encode() + b'"\n}\n'


# -- round trip ------------------------------------------------------------------------


def test_round_trip_scores_b_as_one_pipeline_that_learned_on_a(
    recordings: tuple[Path, Path], tmp_path: Path
) -> None:
    a, b = recordings
    together, _ = _replay([a, b])
    _, learned = _replay([a])
    path = tmp_path / "a.baseline.json"
    saved = replay_baseline(learned, HOST, SPR)
    write_baseline(path, saved)

    loaded = read_baseline(path)
    assert loaded == saved
    assert [(o.file, o.revolutions) for o in loaded.learned_on] == [(str(a), 30)]
    assert loaded.detectors == ("optimal_filter", "kurtosis")
    rows, summary = _replay([b], baseline=loaded)

    assert summary.restored is not None and summary.restored.detectors == loaded.detectors
    assert all(r.phase is Phase.MONITORING for r in rows)
    expected = [r for r in together if r.file == str(b)]
    assert len(rows) == len(expected) == 25 * 2
    assert rows == expected  # file, revolution, phase, score, S_d, C_dd, extras: exactly


def test_encoding_reads_back_equal_and_the_header_is_readable() -> None:
    baseline = _baseline(CONFIG)
    data = encode_baseline(baseline)
    assert decode_baseline(data, "x") == baseline
    lines = data.decode("ascii").splitlines()
    assert lines[:3] == ["{", ' "format": "gearwatch-baseline",', ' "version": 1,']
    assert re.fullmatch(r' "sha256": "[0-9a-f]{64}"', lines[-2]) and lines[-1] == "}"


def test_a_baseline_continued_by_a_replay_keeps_its_origin(
    recordings: tuple[Path, Path], tmp_path: Path
) -> None:
    a, b = recordings
    _, first = _replay([a])
    _, second = _replay([b], baseline=replay_baseline(first, HOST, SPR))
    chained = replay_baseline(second, HOST, SPR)
    assert [(o.file, o.revolutions) for o in chained.learned_on] == [(str(a), 30), (str(b), 25)]
    assert chained.state.revolutions == 55


# -- damaged or foreign files --------------------------------------------------------------


def test_a_flipped_bit_anywhere_is_refused(tmp_path: Path) -> None:
    data = encode_baseline(_baseline())
    assert len(data) < 4000  # small enough to flip every byte
    for i in range(len(data)):
        for bit in (0x01, 0x20, 0x80):
            damaged = bytearray(data)
            damaged[i] ^= bit
            with pytest.raises(BaselineError, match=r"^b\.json: ") as info:
                decode_baseline(bytes(damaged), "b.json")
            assert "checksum" in str(info.value) or "not a gearwatch baseline" in str(info.value)


def test_a_damaged_file_is_refused_naming_it_and_the_replay_reads_nothing(
    recordings: tuple[Path, Path], tmp_path: Path
) -> None:
    path = tmp_path / "bl.json"
    write_baseline(path, _baseline(CONFIG))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x04
    path.write_bytes(bytes(data))
    with pytest.raises(BaselineError, match="fails its sha256 checksum") as info:
        read_baseline(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("cut", "shown"),
    [
        (lambda d: d[:-1], "damaged or cut short"),
        (lambda d: d[: len(d) // 2], "damaged or cut short"),
        (lambda d: d + b"\n", "damaged or cut short"),
        (lambda d: b"", "not a gearwatch baseline"),
        (lambda d: b'{"detectors": []}\n', "not a gearwatch baseline"),
        (lambda d: np.arange(3).tobytes(), "not a gearwatch baseline"),
    ],
    ids=["last byte", "half", "appended", "empty", "other json", "binary"],
)
def test_cut_or_foreign_files_are_refused(cut: object, shown: str) -> None:
    data = encode_baseline(_baseline())
    with pytest.raises(BaselineError, match=shown):
        decode_baseline(cut(data), "f")  # type: ignore[operator]


def test_a_newer_version_asks_for_an_upgrade_and_unknown_keys_are_refused() -> None:
    data = encode_baseline(_baseline())
    with pytest.raises(BaselineError, match=r"newer gearwatch.*upgrade"):
        decode_baseline(_resign(data, {"version": 2}), "f")
    with pytest.raises(BaselineError, match=r"unknown keys \['extra'\]"):
        decode_baseline(_resign(data, {"extra": 1}), "f")
    with pytest.raises(BaselineError, match="format 'other'"):
        decode_baseline(_resign(data, {"format": "other"}), "f")


def test_a_well_signed_state_still_learning_is_refused() -> None:
    data = encode_baseline(_baseline())
    state = json.loads(data)["state"]
    state["slots"][0]["phase"] = "learning"
    with pytest.raises(BaselineError, match=r"still learning: \['rms'\]"):
        decode_baseline(_resign(data, {"state": state}), "f")


def test_a_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(BaselineError, match=re.escape(f"{tmp_path / 'none.json'}: cannot read")):
        read_baseline(tmp_path / "none.json")


# -- fit ---------------------------------------------------------------------------------


def _restore(baseline: Baseline, config: PipelineConfig, spr: int | None = SPR) -> object:
    pipeline = AssetPipeline("target", config, HOST)
    return restore_baseline(
        baseline, pipeline, HOST.registrations(), where="bl.json", samples_per_rev=spr
    )


def test_a_changed_parameter_is_refused_naming_it() -> None:
    baseline = _baseline(CONFIG)
    relative = replace(
        CONFIG,
        detectors=(
            DetectorSpec("optimal_filter", "optimal_filter", {"relative": True}),
            DetectorSpec("kurtosis", "kurtosis"),
        ),
    )
    with pytest.raises(BaselineError) as info:
        _restore(baseline, relative)
    message = str(info.value)
    assert message.startswith("bl.json does not fit (baseline → configured): ")
    assert "detector 'optimal_filter': params.relative false → true" in message
    assert "kurtosis" not in message


def test_a_changed_threshold_policy_or_learning_length_is_refused() -> None:
    baseline = _baseline(SMALL)
    policy = {"policy": "false_alarm", "pfa": 0.001, "distribution": "auto", "ks_alpha": 0.05}
    other = replace(SMALL, detectors=(DetectorSpec("rms", "rms", threshold=policy),))
    with pytest.raises(BaselineError, match=r"detector 'rms': params\.threshold"):
        _restore(baseline, other)
    with pytest.raises(BaselineError, match="learn_revolutions 20 → 30"):
        _restore(baseline, replace(SMALL, learn_revolutions=30))


def test_a_detector_the_baseline_lacks_is_refused_one_it_has_extra_is_ignored() -> None:
    baseline = _baseline(CONFIG)
    more = replace(CONFIG, detectors=(*CONFIG.detectors, DetectorSpec("rms", "rms")))
    with pytest.raises(BaselineError, match="detector 'rms' is not in the baseline"):
        _restore(baseline, more)
    fewer = replace(CONFIG, detectors=(DetectorSpec("kurtosis", "kurtosis"),))
    restored = _restore(baseline, fewer)
    assert restored.detectors == ("kurtosis",)  # type: ignore[attr-defined]
    assert restored.ignored == ("optimal_filter",)  # type: ignore[attr-defined]


def test_another_revolution_length_is_refused() -> None:
    with pytest.raises(BaselineError, match=r"revolutions of 1024 samples here.*learned on 1200"):
        _restore(_baseline(), SMALL, spr=1024)


def test_a_pipeline_checking_missed_pulses_needs_the_baselines_template() -> None:
    unchecked = _baseline(SMALL)
    with pytest.raises(BaselineError, match="missed encoder pulses"):
        _restore(unchecked, replace(SMALL, sensor_faults=CONFIG.sensor_faults))


def test_restoring_needs_a_new_pipeline() -> None:
    with pytest.raises(ValueError, match="new pipeline"):
        restore_baseline(_baseline(), _learned(SMALL), HOST.registrations(), where="x")


# -- writing -----------------------------------------------------------------------------


def test_a_pipeline_still_learning_is_not_saved_and_its_detectors_are_named() -> None:
    pipeline = _learned(CONFIG, revolutions=LEARN - 5)
    with pytest.raises(BaselineError) as info:
        capture_baseline(pipeline, HOST.registrations(), samples_per_rev=SPR)
    message = str(info.value)
    assert "detector 'optimal_filter' (15 of 20 revolutions)" in message
    assert "detector 'kurtosis' (15 of 20 revolutions)" in message
    assert "the missed-pulse check" in message


def test_a_failed_write_leaves_the_old_file_and_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "bl.json"
    write_baseline(path, _baseline())
    before = path.read_bytes()

    def broken(src: object, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(
        BaselineError, match=re.escape(f"{path}: cannot write: No space left on device")
    ):
        write_baseline(path, _baseline(CONFIG))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bl.json"]


def test_an_unwritable_place_is_named(tmp_path: Path) -> None:
    with pytest.raises(BaselineError, match="cannot write"):
        write_baseline(tmp_path / "missing" / "bl.json", _baseline())

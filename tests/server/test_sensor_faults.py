"""Clipping and flat-line checks, the fault report, the configuration and the check's state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import StateError
from gearwatch.server.sensor_faults import (
    DEFAULT_SENSOR_FAULTS,
    FaultReport,
    SensorFault,
    SensorFaultCheck,
    SensorFaultConfig,
    parse_sensor_faults,
    static_faults,
)

SPR = 1200
CONFIG = SensorFaultConfig()
CLEAN, FLAT, CLIP = 0, SensorFault.FLAT_LINE.code, SensorFault.CLIPPING.code


@pytest.fixture(scope="module")
def healthy() -> np.ndarray:
    """Simulated revolutions over a life with a spall: impacts, drift, jitter (600 rows)."""
    sim = GearboxSimulator(GearboxModel(), seed=3)
    return np.vstack([sim.revolutions(200, day) for day in (1.0, 6.0, 12.0)])


def quantise(rows: np.ndarray, levels: int) -> np.ndarray:
    """The rows as a converter with ``levels`` steps over the smallest row's range reads them."""
    step = float((rows.max(axis=1) - rows.min(axis=1)).min()) / levels
    return np.round(rows / step) * step


def test_healthy_revolutions_have_no_fault_whatever_the_resolution(healthy: np.ndarray) -> None:
    # float64 as replay sees them, float32 as they cross the wire, and converters from
    # 8 bits of range (where the z mesh peaks share a code) to 16 bits
    variants = {
        "float64": healthy,
        "float32": healthy.astype(np.float32).astype(np.float64),
        **{f"{levels} levels": quantise(healthy, levels) for levels in (256, 1024, 4096, 65536)},
    }
    for name, rows in variants.items():
        assert not static_faults(rows, CONFIG).any(), name


@pytest.mark.parametrize("codes", [6, 26, 60])
def test_a_signal_of_a_few_converter_codes_is_not_called_clipped(
    healthy: np.ndarray, codes: int
) -> None:
    # a quiet machine on a wide-range sensor: its z mesh peaks share the top code
    rows = np.round(healthy / np.abs(healthy).max() * codes)
    assert not static_faults(rows, CONFIG).any()
    held = np.full((1, SPR), float(codes))  # a constant is flat at any resolution
    assert static_faults(held, CONFIG).tolist() == [FLAT]


@pytest.mark.parametrize("share", [0.015, 0.02, 0.05, 0.2])
@pytest.mark.parametrize("levels", [1500, 4096, 65536])
def test_clipping_above_one_percent_of_samples_is_found(
    healthy: np.ndarray, share: float, levels: int
) -> None:
    rows = quantise(healthy, levels)
    rail = np.quantile(np.abs(rows), 1 - share, axis=1, keepdims=True)
    clipped = np.clip(rows, -rail, rail)
    assert (static_faults(clipped, CONFIG) == CLIP).all()


def test_clipping_below_the_threshold_is_not_a_fault(healthy: np.ndarray) -> None:
    rows = healthy[:50].copy()
    need = CONFIG.clip_samples(SPR)  # 12 at p = 1200
    order = np.argsort(rows, axis=1)
    for i, row in enumerate(rows):
        top = order[i, -need:]  # need samples on the rail: need - 1 beyond the extreme
        row[top] = row[top[0]]
    assert (static_faults(rows, CONFIG) == CLEAN).all()
    for i, row in enumerate(rows):
        row[order[i, -need - 1]] = row[order[i, -need]]  # one more: need beyond the extreme
    assert (static_faults(rows, CONFIG) == CLIP).all()


def test_one_sided_rail_is_clipping(healthy: np.ndarray) -> None:
    rows = healthy[:20]
    rail = np.quantile(rows, 0.97, axis=1, keepdims=True)
    assert (static_faults(np.minimum(rows, rail), CONFIG) == CLIP).all()


def test_constant_revolutions_are_flat_lines() -> None:
    rows = np.vstack(
        [np.zeros(SPR), np.full(SPR, 3.25), np.full(SPR, -7.0) + 1e-9 * np.arange(SPR)]
    )
    assert (static_faults(rows, CONFIG) == FLAT).all()


def test_a_held_value_is_a_flat_line_from_five_percent_of_the_revolution(
    healthy: np.ndarray,
) -> None:
    run = CONFIG.flat_run(SPR)  # 60 samples
    rows = healthy[:30].copy()
    rows[:, 400 : 400 + run - 1] = rows[:, 399:400]  # the sample at 399 held: run samples equal
    assert (static_faults(rows, CONFIG) == FLAT).all()
    rows = healthy[:30].copy()
    rows[:, 400 : 400 + run - 2] = rows[:, 399:400]  # one short
    assert (static_faults(rows, CONFIG) == CLEAN).all()


def test_a_long_rail_is_clipping_not_a_flat_line(healthy: np.ndarray) -> None:
    rows = healthy[:10].copy()
    high = rows.max(axis=1, keepdims=True)
    rows[:, 100:300] = high  # 200 samples pinned on the maximum, in one run
    assert (static_faults(rows, CONFIG) == CLIP).all()


def test_few_samples_per_revolution_need_three_pinned() -> None:
    rng = np.random.default_rng(0)
    rows = rng.standard_normal((100, 64))
    assert CONFIG.clip_samples(64) == 3
    assert not static_faults(rows, CONFIG).any()
    rows[:, :4] = rows.max(axis=1, keepdims=True) + 1.0  # 4 on the rail: 3 beyond the extreme
    assert (static_faults(rows, CONFIG) == CLIP).all()


def test_report_counts_reasons_and_mask() -> None:
    codes = np.array([0, FLAT, CLIP, 0, SensorFault.MISSED_PULSE.code, CLIP], dtype=np.uint8)
    report = FaultReport(first=100, codes=codes)
    assert len(report) == 6 and report.faulty == 4
    assert report.mask.tolist() == [False, True, True, False, True, True]
    assert report.counts() == {"flat_line": 1, "clipping": 2, "missed_pulse": 1}
    assert [report.reason(i) for i in (0, 1, 4)] == [None, SensorFault.FLAT_LINE, "missed_pulse"]
    clean = FaultReport(first=0, codes=np.zeros(3, dtype=np.uint8))
    assert clean.counts() == dict.fromkeys(("flat_line", "clipping", "missed_pulse"), 0)


def test_screen_takes_faulty_rows_out_and_says_where_the_rest_came_from(
    healthy: np.ndarray,
) -> None:
    check = SensorFaultCheck(CONFIG, learn_revolutions=50)
    block = healthy[:6].copy()
    block[1] = 0.0
    block[4] = np.clip(block[4], -0.5, 0.5)
    screened = check.screen(block, first=40)
    assert screened.report.codes.tolist() == [0, FLAT, 0, 0, CLIP, 0]
    assert screened.index is not None and screened.index.tolist() == [40, 42, 43, 45]
    np.testing.assert_array_equal(screened.block, block[[0, 2, 3, 5]])
    untouched = check.screen(healthy[6:9], first=46)
    assert untouched.index is None and untouched.block.shape == (3, SPR)
    assert not untouched.report.faulty


def test_check_refuses_a_block_that_is_not_revolutions() -> None:
    check = SensorFaultCheck(CONFIG, learn_revolutions=10)
    with pytest.raises(ValueError, match="2-D"):
        check.check(np.zeros(10))


def test_parse_sensor_faults_reads_off_defaults_and_overrides() -> None:
    assert parse_sensor_faults(False) is None
    assert parse_sensor_faults(None) is DEFAULT_SENSOR_FAULTS
    assert parse_sensor_faults(True) is DEFAULT_SENSOR_FAULTS
    tuned = parse_sensor_faults({"clip_fraction": 0.02, "missed_pulse": False})
    assert tuned is not None and tuned.clip_fraction == 0.02 and not tuned.missed_pulse


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ("yes", "expected false, true or a mapping"),
        ({"clip_fractoin": 0.02}, "unknown keys \\['clip_fractoin'\\]"),
        ({"clip_fraction": 0}, "clip_fraction"),
        ({"clip_fraction": 1.5}, "clip_fraction"),
        ({"tolerance": float("nan")}, "tolerance"),
        ({"flat_min_run": True}, "flat_min_run"),
        ({"min_levels": 0}, "min_levels"),
        ({"pulse_window": 2.5}, "pulse_window"),
        ({"missed_pulse": "on"}, "missed_pulse"),
        ({1: 2}, "unknown keys"),
    ],
)
def test_bad_sensor_fault_settings_are_named(data: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_sensor_faults(data)


def test_state_is_plain_json_and_round_trips(healthy: np.ndarray) -> None:
    check = SensorFaultCheck(CONFIG, learn_revolutions=40)
    check.check(healthy[:25])  # mid-learning: the sums travel
    state = json.loads(json.dumps(check.save_state(), allow_nan=False))
    restored = SensorFaultCheck(CONFIG, learn_revolutions=40)
    restored.restore_state(state)
    assert restored.save_state() == check.save_state()
    rest = healthy[25:200]
    np.testing.assert_array_equal(restored.check(rest).codes, check.check(rest).codes)
    assert restored.save_state() == check.save_state()


def test_a_foreign_state_is_refused() -> None:
    check = SensorFaultCheck(CONFIG, learn_revolutions=10)
    with pytest.raises(StateError, match="version"):
        check.restore_state({"version": 99})
    with pytest.raises(StateError):
        check.restore_state({"version": 1, "missed_pulse": {"version": 1}})


def test_the_example_configuration_shows_the_defaults() -> None:
    from pathlib import Path

    from gearwatch.server.config import load_server_config

    example = Path(__file__).resolve().parents[2] / "configs" / "server.example.yaml"
    assert load_server_config(example).default_pipeline.sensor_faults == DEFAULT_SENSOR_FAULTS

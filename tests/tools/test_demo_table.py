"""The demo's live table shows both detectors the shipped alert pages on."""

from __future__ import annotations

from gearwatch.tools.demo import format_table


def _key(**labels: str) -> tuple[tuple[str, str], ...]:
    return tuple(sorted(labels.items()))


def test_table_shows_the_optimal_filter_and_gear_health_decisions() -> None:
    of = {"asset": "gb", "detector": "optimal_filter"}
    gh = {"asset": "gb", "detector": "gear_health"}
    samples = {
        "gearwatch_learning_progress_ratio": {_key(**of): 1.0},
        "gearwatch_revolutions_total": {_key(asset="gb"): 500.0},
        "gearwatch_cdd": {_key(**of): 0.0, _key(**gh): 1.0},
        "gearwatch_residual_variance": {_key(**of): 2.5e-4},
        "gearwatch_threshold": {_key(**of): 3.0e-4},
        "gearwatch_revolutions_flagged_total": {_key(**of): 2.0, _key(**gh): 37.0},
        "gearwatch_severity_ratio": {_key(**gh): 1.75},
    }
    header, row = format_table(samples, ["gb"]).splitlines()
    assert "gear_health" in header
    fields = row.split()
    assert fields[:3] == ["gb", "500", "monitoring"]
    # optimal filter: C_dd 0, 2 flagged; gear_health: severity, FAULT, 37 flagged
    assert fields[5:] == ["0", "2", "1.75", "FAULT", "37"]


def test_a_missing_gear_health_shows_as_unknown_not_as_healthy() -> None:
    of = {"asset": "gb", "detector": "optimal_filter"}
    samples = {"gearwatch_learning_progress_ratio": {_key(**of): 0.5}}
    row = format_table(samples, ["gb"]).splitlines()[1]
    assert "learning" in row
    assert row.split()[-3:] == ["nan", "-", "nan"]

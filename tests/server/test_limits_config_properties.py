"""Property-based tests: admission and asset_budget sections load as documented or name the key.

For any value of either section (a mapping of its keys with values at,
around and far outside their documented ranges or of another type, unknown
keys, or no mapping at all), written to a real YAML file and loaded:

* if every key is an integer in its documented range (``max_samples_per_rev``
  may also be null: derive it), the configuration loads and holds exactly
  those values, the others at their defaults;
* otherwise loading raises `ConfigError` whose message starts with the file
  and names the section and the offending key (``admission.max_assets``), or
  the unknown keys, or says the section is not a mapping.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, example, given, settings

from gearwatch.server.budget import AssetBudget
from gearwatch.server.config import AdmissionConfig, ConfigError, load_server_config
from tests.server.limits_strategies import BOUNDS, limit_sections

PROPERTIES = settings(
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
DEFAULTS: dict[str, Any] = {"admission": AdmissionConfig(), "asset_budget": AssetBudget()}


def _problem(name: str, value: Any) -> str | None:
    """What the message must name if ``value`` is refused; None if it is valid."""
    if value is None:
        return None
    if not isinstance(value, dict):
        return f"{name}: expected a mapping"
    unknown = set(value) - set(BOUNDS[name])
    if unknown:
        return f"{name}: unknown keys"
    for key, (low, high) in BOUNDS[name].items():
        if key not in value or (key == "max_samples_per_rev" and value[key] is None):
            continue
        item = value[key]
        if isinstance(item, bool) or not isinstance(item, int) or not low <= item <= high:
            return f"{name}.{key}: expected an integer from {low} to {high}"
    return None


def _loads_as_documented(name: str, value: Any) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "server.yaml"
        path.write_text(yaml.safe_dump({name: value}), encoding="utf-8")
        problem = _problem(name, value)
        try:
            config = load_server_config(path)
        except ConfigError as exc:
            assert problem is not None, f"refused a valid {name}: {exc}"
            assert str(exc).startswith(f"{path}: {problem}"), (str(exc), problem)
            return
    assert problem is None, f"accepted {value!r}: expected a refusal naming {problem!r}"
    section = getattr(config, name)
    default = DEFAULTS[name]
    for key in BOUNDS[name]:
        given_value = (value or {}).get(key)
        expected = getattr(default, key) if given_value is None else given_value
        assert getattr(section, key) == expected, key


@PROPERTIES
@given(value=limit_sections("admission"))
@example(value={"max_assets": True})
@example(value={"max_assets": 0})
@example(value={"max_assets_per_identity": 2**31})
def test_any_admission_section_is_taken_as_documented_or_refused_by_key(value: Any) -> None:
    _loads_as_documented("admission", value)


@PROPERTIES
@given(value=limit_sections("asset_budget"))
@example(value={"memory_bytes": (1 << 20) - 1})
@example(value={"max_samples_per_rev": None, "state_bytes": 2**40})
@example(value={"max_samples_per_rev": 2**20 + 1})
@example(value={"max_samples_per_rev": 7})
def test_any_asset_budget_section_is_taken_as_documented_or_refused_by_key(value: Any) -> None:
    _loads_as_documented("asset_budget", value)

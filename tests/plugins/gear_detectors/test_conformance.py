"""Every gear detector passes the conformance kit, built and registered as configured."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from gearwatch.plugins import Detector
from gearwatch.plugins.gear_detectors import INDICATOR_DETECTORS, GearHealthDetector
from gearwatch.plugins.testing import CHECKS
from gearwatch.server.plugin_host import PluginHost

# The kit's synthetic gear meshes at order 16 and learns 40 revolutions: a
# 4-revolution TSA computed every 2 leaves it room to see its impacts.
FACTORIES: dict[str, Callable[[], Detector]] = {
    cls.kind: (lambda cls=cls: cls(window=4, hop=2, teeth=16)) for cls in INDICATOR_DETECTORS
}
FACTORIES["fm4_no_teeth"] = lambda: INDICATOR_DETECTORS[1](window=4, hop=2)
FACTORIES["na4_running"] = lambda: INDICATOR_DETECTORS[4](window=4, hop=2, na4_running=True)
FACTORIES["gear_health"] = lambda: GearHealthDetector(window=4, hop=2, teeth=16)
FACTORIES["gear_health_no_teeth"] = lambda: GearHealthDetector(window=4, hop=2, teeth=None)
FACTORIES["gear_health_auto"] = lambda: GearHealthDetector(window=4, hop=2, teeth="auto")
FACTORIES["gear_health_na4"] = lambda: GearHealthDetector(
    window=4, hop=2, teeth=16, indicators=["fm4", "na4", "tsa_rms"]
)


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_gear_detectors_conform(name: str, check: Callable[..., None]) -> None:
    check(FACTORIES[name])


def test_registered_under_their_kind() -> None:
    host = PluginHost(autoload=False)
    names = set(host.names())
    expected = {"gear_health"} | {cls.kind for cls in INDICATOR_DETECTORS}
    assert expected <= names
    for name in expected:
        assert host.create(name, {"teeth": 20}).kind == name


@pytest.mark.parametrize(
    "cls",
    [c for c in INDICATOR_DETECTORS if c.kind in {"fm0", "energy_ratio", "sideband_level", "nb4"}],
)
def test_mesh_indicators_need_teeth(cls: type) -> None:
    with pytest.raises(ValueError, match="set teeth"):
        cls()


def test_gear_health_mesh_indicators_need_teeth() -> None:
    with pytest.raises(ValueError, match="set teeth"):
        GearHealthDetector(indicators=["fm4", "fm0"])
    with pytest.raises(ValueError, match="unknown indicators"):
        GearHealthDetector(indicators=["fm4", "rmss"])

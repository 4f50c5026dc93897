from __future__ import annotations

import types
from pathlib import Path

import pytest

from gearwatch.plugins import DetectorRegistry, hookimpl
from gearwatch.plugins.kurtosis import KurtosisDetector
from gearwatch.server.plugin_host import PluginError, PluginHost
from tests.plugin_packages import gearwatch, install_privately, run_tests

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "plugins" / "examples" / "gearwatch-rms"


def _plugin(name: str, detector_name: str) -> types.SimpleNamespace:
    @hookimpl
    def gearwatch_register_detectors(register: DetectorRegistry) -> None:
        register(detector_name, KurtosisDetector, description="test")

    return types.SimpleNamespace(
        __name__=name, gearwatch_register_detectors=gearwatch_register_detectors
    )


def test_builtins_are_registered_through_the_hook() -> None:
    host = PluginHost(autoload=False)
    assert host.names() == ["cepstrum", "kurtosis", "optimal_filter"]
    assert {r.source for r in host.registrations()} == {"built-in"}


def test_in_process_plugin_is_found_with_its_source() -> None:
    host = PluginHost(autoload=False, extra_plugins=[_plugin("mine", "spiky")])
    (reg,) = [r for r in host.registrations() if r.name == "spiky"]
    assert reg.source.startswith("plugin ")
    assert host.create("spiky").phase.value == "learning"


def test_a_name_registered_twice_is_an_error_naming_both() -> None:
    with pytest.raises(PluginError, match=r"registered twice.*built-in"):
        PluginHost(autoload=False, extra_plugins=[_plugin("dup", "kurtosis")])


def test_unknown_detector_and_bad_parameters() -> None:
    host = PluginHost(autoload=False)
    with pytest.raises(PluginError, match=r"unknown detector .nope.*optimal_filter"):
        host.create("nope")
    with pytest.raises(PluginError, match=r"optimal_filter.*order"):
        host.create("optimal_filter", {"order": -1})
    with pytest.raises(PluginError, match="bad parameters"):
        host.create("kurtosis", {"no_such_option": 1})


def test_invalid_detector_name_is_refused() -> None:
    with pytest.raises(ValueError, match="lower case"):
        PluginHost(autoload=False, extra_plugins=[_plugin("bad", "Bad-Name")])


def test_example_package_is_found_through_its_entry_point(tmp_path: Path) -> None:
    """Install the example plugin into a private folder; a fresh process finds it."""
    env = install_privately(EXAMPLE, tmp_path / "site")
    listing = gearwatch(env, "plugins")
    line = next(line for line in listing.splitlines() if line.startswith("rms "))
    assert "entry point gearwatch-rms==0.1.0" in line
    builtin = next(line for line in listing.splitlines() if line.startswith("optimal_filter"))
    assert "built-in" in builtin
    disabled = gearwatch({**env, "GEARWATCH_DISABLE_PLUGIN_AUTOLOAD": "1"}, "plugins")
    assert "rms" not in disabled
    kit = run_tests(env, EXAMPLE / "tests", tmp_path)
    assert kit.returncode == 0, kit.stdout + kit.stderr

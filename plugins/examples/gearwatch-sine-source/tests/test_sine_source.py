import pytest

from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.source_plugins import SourceHost


def test_the_sine_source_is_found_and_makes_revolutions() -> None:
    host = SourceHost()
    config = SourceConfig("sine", {"type": "sine", "max_revolutions": 70}, "test.yaml")
    source = host.build(config, FramingConfig(samples_per_rev=256))
    assert sum(len(b) for b in source.blocks()) == 70


def test_a_bad_key_is_named() -> None:
    config = SourceConfig("sine", {"type": "sine", "noise": 50}, "test.yaml")
    with pytest.raises(ConfigError, match=r"source\.noise: expected at most 10"):
        SourceHost().build(config, FramingConfig())

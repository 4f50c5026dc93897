"""The agent's YAML configuration: defaults, the example file, and errors that locate the value."""

from __future__ import annotations

from pathlib import Path

import pytest

from gearwatch.agent.config import (
    AgentConfig,
    BatchConfig,
    BufferConfig,
    ConfigError,
    FramingConfig,
    load_config,
    parse_config,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[2]
MINIMAL = {"server": "localhost:50051", "asset": "gb1", "source": {"type": "simulator"}}


def test_example_file_loads() -> None:
    config = load_config(ROOT / "configs" / "agent.example.yaml")
    assert config.server == "localhost:50051"
    assert config.asset == "gearbox-1"
    assert config.source.type == "simulator"
    assert config.source.options["spall_onset_day"] == 6.0
    assert config.framing == FramingConfig(1200, None, 1000.0)
    assert config.batch == BatchConfig(16, 0.5)
    assert config.buffer == BufferConfig(4096)
    assert config.connect_timeout_seconds == 30.0
    assert config.heartbeat_seconds == 10.0 and config.ack_timeout_seconds == 30.0


def test_defaults() -> None:
    config = parse_config(MINIMAL, "a.yaml")
    assert config == AgentConfig(
        server="localhost:50051",
        asset="gb1",
        source=config.source,
        origin="a.yaml",
    )
    with pytest.raises(AttributeError):
        config.asset = "other"  # type: ignore[misc]
    with pytest.raises(TypeError):
        config.source.options["type"] = "x"  # type: ignore[index]


def test_heartbeat_and_ack_bound_defaults_sit_between_the_server_and_the_proxy() -> None:
    config = parse_config(MINIMAL, "a.yaml")
    haproxy_example_timeout = 50.0  # Debian's haproxy.cfg: timeout client/server 50000 ms
    server_batch_deadline = 5.0  # gearwatch.server.detector_runner.DEFAULT_DEADLINE_SECONDS
    assert config.heartbeat_seconds is not None and config.ack_timeout_seconds is not None
    assert config.heartbeat_seconds <= haproxy_example_timeout / 3
    assert config.ack_timeout_seconds >= 6 * server_batch_deadline


def test_heartbeat_and_ack_bound_are_read_and_null_turns_them_off() -> None:
    config = parse_config({**MINIMAL, "heartbeat_seconds": 2.5, "ack_timeout_seconds": 12}, "a")
    assert (config.heartbeat_seconds, config.ack_timeout_seconds) == (2.5, 12.0)
    off = parse_config({**MINIMAL, "heartbeat_seconds": None, "ack_timeout_seconds": None}, "a")
    assert off.heartbeat_seconds is None and off.ack_timeout_seconds is None


def test_null_connect_timeout_retries_for_ever() -> None:
    config = parse_config({**MINIMAL, "connect_timeout_seconds": None}, "a.yaml")
    assert config.connect_timeout_seconds is None


@pytest.mark.parametrize(
    ("change", "key", "expected"),
    [
        ({"server": "localhost"}, "server", "HOST:PORT"),
        ({"server": "host:99999"}, "server", "HOST:PORT"),
        ({"asset": "has space"}, "asset", "letters, digits"),
        ({"asset": 12}, "asset", "string"),
        ({"source": {"rate": "max"}}, "source.type", "missing"),
        ({"source": "simulator"}, "source", "a mapping"),
        ({"framing": {"samples_per_rev": 4}}, "framing.samples_per_rev", "integer >= 8"),
        ({"framing": {"samples_per_rev": True}}, "framing.samples_per_rev", "integer"),
        ({"framing": {"fs": -1}}, "framing.fs", "positive number"),
        ({"framing": {"rpm": "fast"}}, "framing.rpm", "positive number"),
        ({"framing": {"rmp": 1000}}, "framing", "unknown key"),
        ({"batch": {"revolutions": 0}}, "batch.revolutions", "integer >= 1"),
        ({"batch": {"max_latency_seconds": 0}}, "batch.max_latency_seconds", "positive"),
        ({"buffer": {"max_revolutions": 8}}, "buffer.max_revolutions", "batch.revolutions"),
        ({"connect_timeout_seconds": "soon"}, "connect_timeout_seconds", "positive"),
        ({"agent_id": 5}, "agent_id", "string"),
        ({"heartbeat_seconds": 0}, "heartbeat_seconds", "positive"),
        ({"heartbeat_seconds": "10s"}, "heartbeat_seconds", "positive"),
        ({"heartbeat_seconds": True}, "heartbeat_seconds", "positive"),
        ({"ack_timeout_seconds": -1}, "ack_timeout_seconds", "positive"),
        ({"ack_timeout_seconds": float("inf")}, "ack_timeout_seconds", "positive"),
        ({"heartbeat": 10}, "the top level", "unknown key"),
        ({"sever": "x:1"}, "the top level", "unknown key"),
    ],
)
def test_errors_name_the_file_the_key_and_the_expectation(
    change: dict[str, object], key: str, expected: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({**MINIMAL, **change}, "agent.yaml")
    message = str(info.value)
    assert message.startswith("agent.yaml: ")
    assert key in message and expected in message


def test_missing_required_key() -> None:
    with pytest.raises(ConfigError, match=r"^agent\.yaml: server: required key is missing"):
        parse_config({"asset": "gb1", "source": {"type": "file"}}, "agent.yaml")


def test_top_level_must_be_a_mapping() -> None:
    with pytest.raises(ConfigError, match="mapping at the top level"):
        parse_config(["server"], "agent.yaml")


def test_yaml_errors_name_the_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "agent.yaml"
    bad.write_text("server: [unclosed\n")
    with pytest.raises(ConfigError, match=r"agent\.yaml: not valid YAML \(line"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")


def test_only_safe_yaml_is_loaded(tmp_path: Path) -> None:
    hostile = tmp_path / "agent.yaml"
    hostile.write_text("server: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(hostile)


def test_with_overrides_sets_dotted_keys_without_touching_the_original() -> None:
    base = {"server": "a:1", "framing": {"samples_per_rev": 1200, "rpm": 1000}}
    merged = with_overrides(base, {"framing.rpm": 1500.0, "source.type": "file"}, "a.yaml")
    assert merged["framing"] == {"samples_per_rev": 1200, "rpm": 1500.0}
    assert merged["source"] == {"type": "file"}
    assert base["framing"] == {"samples_per_rev": 1200, "rpm": 1000}
    assert with_overrides(None, {"asset": "gb1"}, "x") == {"asset": "gb1"}
    with pytest.raises(ConfigError, match="mapping"):
        with_overrides("text", {}, "a.yaml")

"""Property-based tests: a random agent configuration fails only with a ConfigError naming the file.

The same documents as the server's properties (`tests.server.config_strategies`),
over the agent's top-level keys: whatever the file holds, `load_config` returns
an `AgentConfig` or raises `ConfigError` whose message starts with the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gearwatch.agent.config import AgentConfig, ConfigError, load_config
from tests.server.config_strategies import documents, single_values

PROPERTIES = settings(
    # GEARWATCH_PROPERTY_EXAMPLES=20000 for a long search (CI keeps the default)
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
AGENT_TOP = (
    "server",
    "asset",
    "agent_id",
    "source",
    "framing",
    "batch",
    "buffer",
    "connect_timeout_seconds",
    "heartbeat_seconds",
    "ack_timeout_seconds",
    "tls",
    "token_file",
)
VALID = {"server": "127.0.0.1:50051", "asset": "gb1", "source": {"type": "simulator"}}


def _loads_or_names_the_file(config_file: Path, document: Any) -> None:
    config_file.write_text(yaml.safe_dump(document, allow_unicode=True), encoding="utf-8")
    try:
        config = load_config(config_file)
    except ConfigError as exc:
        assert str(exc).startswith(str(config_file)), exc
        return
    assert isinstance(config, AgentConfig)


@PROPERTIES
@given(document=documents(AGENT_TOP))
def test_any_agent_document_loads_or_names_the_file(tmp_path: Path, document: Any) -> None:
    _loads_or_names_the_file(tmp_path / "agent.yaml", document)


@PROPERTIES
@given(change=single_values(AGENT_TOP))
@example(change={"asset": "gb1\n"})
@example(change={"framing": {"samples_per_rev": 2**70}})
def test_one_bad_value_in_a_good_file_names_the_file(tmp_path: Path, change: Any) -> None:
    # the rest of the file is valid, so the parse reaches the changed key
    _loads_or_names_the_file(tmp_path / "agent.yaml", {**VALID, **change})


def test_a_trailing_newline_is_not_part_of_an_asset_id(tmp_path: Path) -> None:
    config_file = tmp_path / "agent.yaml"
    config_file.write_text(yaml.safe_dump({**VALID, "asset": "gb1\n"}), encoding="utf-8")
    try:
        load_config(config_file)
    except ConfigError as exc:
        assert "asset" in str(exc)
    else:
        raise AssertionError("an asset id with a newline was accepted")


@PROPERTIES
@given(text=st.text(max_size=200))
def test_any_text_loads_or_names_the_file(tmp_path: Path, text: str) -> None:
    config_file = tmp_path / "agent.yaml"
    config_file.write_text(text, encoding="utf-8")
    try:
        load_config(config_file)
    except ConfigError as exc:
        assert str(exc).startswith(str(config_file)), exc

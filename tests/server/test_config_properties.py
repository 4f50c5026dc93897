"""Property-based tests: random server and pipeline configurations fail only with ConfigError.

Whatever a configuration file holds (any YAML document, or text that is not
YAML at all), loading it either gives a configuration or raises `ConfigError`
whose message starts with the file (or the section) it is about; never a
``TypeError``, ``KeyError``, ``RuntimeError`` or a bare ``ValueError`` from deep
inside.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gearwatch.server.config import ConfigError, ServerConfig, load_server_config
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, PipelineConfig, parse_pipeline
from tests.server.config_strategies import documents, single_values, yaml_values

PROPERTIES = settings(
    # GEARWATCH_PROPERTY_EXAMPLES=20000 for a long search (CI keeps the default)
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
SERVER_TOP = (
    "grpc",
    "metrics",
    "state",
    "default_pipeline",
    "unknown_assets",
    "assets",
    "tls",
    "detector_work",
)
PIPELINE_TOP = ("learn_revolutions", "detectors", "sensor_faults")


def _write(path: Path, document: Any) -> None:
    path.write_text(yaml.safe_dump(document, allow_unicode=True), encoding="utf-8")


def _loads_or_names_the_file(config_file: Path, document: Any) -> None:
    _write(config_file, document)
    try:
        config = load_server_config(config_file)
    except ConfigError as exc:
        assert str(exc).startswith(str(config_file)), exc
        return
    assert isinstance(config, ServerConfig)


@PROPERTIES
@given(document=documents(SERVER_TOP))
def test_any_server_document_loads_or_names_the_file(tmp_path: Path, document: Any) -> None:
    _loads_or_names_the_file(tmp_path / "server.yaml", document)


@PROPERTIES
@given(document=single_values(SERVER_TOP))
@example(document={"state": {"path": "~nobody_gearwatch/state.sqlite"}})
@example(document={"state": {"path": "a\x00b"}})
@example(document={"default_pipeline": {"detectors": [{1: "x", "a": 2}]}})
def test_every_server_key_meets_the_hard_values_of_its_type(tmp_path: Path, document: Any) -> None:
    _loads_or_names_the_file(tmp_path / "server.yaml", document)


@pytest.mark.parametrize("where", ["tls", "metrics"])
def test_tls_file_of_an_unknown_users_home_names_the_file(tmp_path: Path, where: str) -> None:
    tls = {"cert": "~nobody_gearwatch/server.crt", "key": "server.key"}
    document = {"tls": tls} if where == "tls" else {"metrics": {"tls": tls}}
    _loads_or_names_the_file(tmp_path / "server.yaml", document)


@PROPERTIES
@given(text=st.text(max_size=200))
def test_any_text_loads_or_names_the_file(tmp_path: Path, text: str) -> None:
    config_file = tmp_path / "server.yaml"
    config_file.write_text(text, encoding="utf-8")
    try:
        load_server_config(config_file)
    except ConfigError as exc:
        assert str(exc).startswith(str(config_file)), exc


@PROPERTIES
@given(data=st.binary(max_size=64))
def test_bytes_that_are_not_utf8_name_the_file(tmp_path: Path, data: bytes) -> None:
    config_file = tmp_path / "server.yaml"
    config_file.write_bytes(data)
    try:
        load_server_config(config_file)
    except ConfigError as exc:
        assert str(exc).startswith(str(config_file)), exc


@PROPERTIES
@given(document=st.one_of(documents(PIPELINE_TOP), yaml_values()))
def test_any_pipeline_section_parses_or_names_its_place(document: Any) -> None:
    where = "replay.yaml: default_pipeline"
    try:
        pipeline = parse_pipeline(document, where, DEFAULT_PIPELINE)
    except ConfigError as exc:
        assert str(exc).startswith(where), exc
        return
    assert isinstance(pipeline, PipelineConfig)
    assert pipeline.learn_revolutions >= 1 and pipeline.detectors

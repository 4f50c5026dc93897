"""Source options schemas: every type the schema knows, and errors that name the key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest

from gearwatch.agent.config import ConfigError
from gearwatch.agent.source_plugins import OptionError, bounds, describe_keys, read_options
from gearwatch.agent.source_plugins.schema import check_schema


@dataclass(frozen=True, kw_only=True)
class Opts:
    path: Path = field(metadata=bounds(help="where"))
    rate: Literal["max"] | float = field(default="max", metadata=bounds(above=0))
    gains: tuple[float, ...] = (1.0,)
    names: list[str] | None = None
    enabled: bool = True
    count: int = field(default=1, metadata=bounds(minimum=1))
    extra: Any = None

    def __post_init__(self) -> None:
        if self.count > 10 and not self.enabled:
            raise OptionError("count", "at most 10 when disabled")


def read(**section: Any) -> Opts:
    return read_options(Opts, {"type": "x", **section}, origin="a.yaml")


def test_values_are_converted_to_the_declared_types() -> None:
    opts = read(path="/d", rate=3, gains=[1, 2.5], names=["a"], enabled=False, extra={"k": 1})
    assert opts == Opts(
        path=Path("/d"), rate=3.0, gains=(1.0, 2.5), names=["a"], enabled=False, extra={"k": 1}
    )
    assert read(path="p", rate=None, names=None) == Opts(path=Path("p"))  # null: the default


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({}, "a.yaml: source.path: required key is missing"),
        ({"path": ""}, "a.yaml: source.path: expected a path, got ''"),
        ({"path": "p", "rate": "fast"}, "source.rate: expected 'max' or a number, got 'fast'"),
        ({"path": "p", "rate": 0}, "source.rate: expected a number > 0, got 0.0"),
        ({"path": "p", "gains": [1, "x"]}, "source.gains: expected a list of a number"),
        ({"path": "p", "enabled": 1}, "source.enabled: expected true or false, got 1"),
        ({"path": "p", "count": True}, "source.count: expected an integer, got True"),
        ({"path": "p", "count": 0}, "source.count: expected an integer >= 1, got 0"),
        ({"path": "p", "count": 11, "enabled": False}, "source.count: expected at most 10 when"),
        ({"path": "p", "cuont": 2}, "unknown key(s) in source: cuont (known: path, rate, gains"),
    ],
)
def test_errors_name_the_file_and_the_key(section: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        read(**section)
    assert message in str(info.value)


def test_keys_are_described_for_documentation() -> None:
    rows = describe_keys(Opts)
    assert rows[0] == ("path", "a path, required", "where")
    assert rows[1][1] == "'max' or a number, default 'max'"


def test_a_schema_must_be_a_dataclass() -> None:
    with pytest.raises(TypeError, match="must be a dataclass type"):
        check_schema(dict)

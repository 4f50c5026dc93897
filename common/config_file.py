"""Reading a YAML configuration file safely, and the error every configuration raises.

Agent and server configurations, and replay's pipeline files, all go through
`load_yaml` and raise `ConfigError`, so a user who catches one error type
catches every configuration problem. It lives in ``common`` because every part
reads configuration files and none may depend on another for it.

Parsing is ``yaml.safe_load``'s (the same `yaml.SafeLoader`: plain data, no
tags that build objects), with one rule added: a key may appear once in a
mapping. YAML itself says keys are unique, but PyYAML keeps the last value,
so a second ``auth:`` further down a server file would silently replace the
first, and a reviewer reading the first would approve what never runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node

__all__ = ["ConfigError", "load_yaml"]

_MERGE_TAG = "tag:yaml.org,2002:merge"


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the file, the key and the expectation."""


class _DuplicateKeyError(yaml.YAMLError):
    """A mapping names a key twice: where each one is, for `ConfigError`'s message."""

    def __init__(self, key: object, line: int, first_line: int) -> None:
        super().__init__(f"duplicate key {key!r}")
        self.key = key
        self.line = line
        self.first_line = first_line


class _UniqueKeyLoader(yaml.SafeLoader):
    """`yaml.SafeLoader` that refuses a key repeated in one mapping.

    Merge keys (``<<: *defaults``) are left to PyYAML: overriding what a merge
    brings in is their purpose, not a mistake.
    """

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        """Check the mapping's own keys, then build it as `yaml.SafeLoader` does."""
        if isinstance(node, MappingNode):
            _check_unique(self, node.value)
        return super().construct_mapping(node, deep=deep)


def _check_unique(loader: yaml.SafeLoader, pairs: list[tuple[Node, Node]]) -> None:
    """Raise `_DuplicateKeyError` at the second occurrence of a key (lines counted from 1)."""
    seen: dict[object, int] = {}
    for key_node, _ in pairs:
        if key_node.tag == _MERGE_TAG:
            continue
        key = loader.construct_object(key_node, deep=True)
        line = key_node.start_mark.line + 1
        try:
            if key in seen:
                raise _DuplicateKeyError(key, line, seen[key])
            seen[key] = line
        except TypeError:  # an unhashable key: SafeLoader's own error names it
            continue


def load_yaml(path: Path) -> Any:
    """Parse ``path`` as ``yaml.safe_load`` does, refusing repeated keys.

    Raises
    ------
    ConfigError
        Naming the file and the problem: unreadable, not UTF-8, not valid YAML
        (with line and column), or a key repeated in a mapping (with the key
        and both lines).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text: {exc}") from exc
    loader: _UniqueKeyLoader | None = None
    try:
        loader = _UniqueKeyLoader(text)  # a SafeLoader: plain data only (as yaml.load does)
        return loader.get_single_data()
    except _DuplicateKeyError as exc:
        raise ConfigError(
            f"{path}: line {exc.line}: key {exc.key!r} appears again (first on line "
            f"{exc.first_line}); YAML keys are unique and a second one would replace the "
            "first: keep one"
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{path}: not valid YAML{where}: {problem}") from exc
    finally:
        if loader is not None:
            loader.dispose()

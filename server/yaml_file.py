"""Reading a YAML configuration file safely, with errors that name the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from gearwatch.server.pipeline_config import ConfigError

__all__ = ["load_yaml"]


def load_yaml(path: Path) -> Any:
    """Parse ``path`` with ``yaml.safe_load``; `ConfigError` names the file and the problem."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text: {exc}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{path}: not valid YAML{where}: {problem}") from exc

"""The ``asset_budget`` section of the server config: read, defaulted, and refused when wrong."""

from __future__ import annotations

from pathlib import Path

import pytest

from gearwatch.server.budget import DEFAULT_MEMORY_BYTES, DEFAULT_STATE_BYTES
from gearwatch.server.config import ConfigError, load_server_config


def _load(tmp_path: Path, text: str):  # type: ignore[no-untyped-def]
    path = tmp_path / "server.yaml"
    path.write_text(text)
    return load_server_config(path)


def test_the_budget_defaults_and_reads_each_key(tmp_path: Path) -> None:
    default = _load(tmp_path, "{}\n").asset_budget
    assert (default.memory_bytes, default.state_bytes) == (
        DEFAULT_MEMORY_BYTES,
        DEFAULT_STATE_BYTES,
    )
    assert default.max_samples_per_rev is None
    read = _load(
        tmp_path,
        "asset_budget:\n  memory_bytes: 268435456\n  state_bytes: 67108864\n"
        "  max_samples_per_rev: 100000\n",
    ).asset_budget
    assert (read.memory_bytes, read.state_bytes, read.max_samples_per_rev) == (
        256 << 20,
        64 << 20,
        100_000,
    )


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("asset_budget: {memory_bytes: 1000}\n", "asset_budget.memory_bytes"),
        ("asset_budget: {state_bytes: -1}\n", "asset_budget.state_bytes"),
        ("asset_budget: {max_samples_per_rev: 2000000}\n", "asset_budget.max_samples_per_rev"),
        ("asset_budget: {max_samples: 5}\n", "unknown keys ['max_samples']"),
    ],
)
def test_a_wrong_budget_names_the_file_and_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError, match=r"server\.yaml") as refused:
        _load(tmp_path, text)
    assert key in str(refused.value)

"""Configuration files: a key repeated in a mapping is refused, naming the file, line and key."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from gearwatch.agent.config import load_config
from gearwatch.common.config_file import ConfigError, load_yaml
from gearwatch.server.config import load_server_config

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ("agent", "common", "server", "plugins", "offline", "tools", "cli")
NOT_CONFIGURATION = {
    ROOT / "common" / "config_file.py": "the one reader",
    ROOT / "cli" / "rules.py": "reads Prometheus rules files (promtool checks those)",
}


def _write(tmp_path: Path, text: str, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_a_second_auth_section_is_refused_by_the_server(tmp_path: Path) -> None:
    """The attack of issue 13: a second ``auth:`` further down replaced the first."""
    path = _write(
        tmp_path,
        "grpc_listen: 127.0.0.1:0\n"
        "auth:\n"
        "  tokens_file: /etc/gearwatch/tokens.yaml\n"
        "metrics_listen: 127.0.0.1:0\n"
        "auth: {}\n",
        "server.yaml",
    )
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}: line 5: key 'auth' appears again (first on line 2)")


def test_a_repeated_key_is_refused_by_the_agent(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "server: 127.0.0.1:50051\nasset: gb1\nframing:\n  rpm: 1000\n  rpm: 3000\n",
        "agent.yaml",
    )
    with pytest.raises(ConfigError, match=r"line 5: key 'rpm' appears again \(first on line 4\)"):
        load_config(path)


@pytest.mark.parametrize(
    ("text", "line", "key"),
    [
        ("a: 1\nb: 2\na: 3\n", 3, "'a'"),
        ("outer:\n  - {x: 1, y: 2, x: 3}\n", 2, "'x'"),
        ("1: one\n1.0: again\n", 2, "1.0"),  # equal keys, as the dict would merge them
        ("deep:\n  deeper:\n    k: 1\n    k: 1\n", 4, "'k'"),  # even with the same value
    ],
)
def test_every_repeated_key_is_named_with_its_lines(
    tmp_path: Path, text: str, line: int, key: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=rf"^{path}: line {line}: key {key} appears again"):
        load_yaml(path)


def test_merge_keys_may_still_be_overridden(tmp_path: Path) -> None:
    """Overriding what ``<<:`` brings in is the point of a merge, not a repeated key."""
    path = _write(tmp_path, "base: &b {x: 1, y: 2}\nuse:\n  <<: *b\n  x: 3\n")
    assert load_yaml(path) == {"base": {"x": 1, "y": 2}, "use": {"x": 3, "y": 2}}


def test_the_same_key_in_different_mappings_is_fine(tmp_path: Path) -> None:
    path = _write(tmp_path, "a: {k: 1}\nb: {k: 2}\nlist: [{k: 1}, {k: 2}]\n")
    assert load_yaml(path)["list"] == [{"k": 1}, {"k": 2}]


def test_tags_that_build_objects_are_still_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, "x: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_yaml(path)


def _yaml_calls(path: Path) -> list[str]:
    """``yaml.<name>`` attributes a module uses (loading, dumping, anything)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id == "yaml"
        and node.attr.startswith(("load", "safe_load", "full_load", "unsafe_load"))
    ]


def test_every_config_reader_goes_through_load_yaml() -> None:
    """A reader calling PyYAML itself would accept repeated keys again."""
    found = [
        where
        for part in PRODUCT
        for path in sorted((ROOT / part).rglob("*.py"))
        for where in _yaml_calls(path)
        if path not in NOT_CONFIGURATION
    ]
    assert found == []

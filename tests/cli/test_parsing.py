"""Every command: its own usage on a wrong flag, and ``--version`` (issue #15, item 6)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from gearwatch.cli.main import build_parser
from gearwatch.cli.parsing import package_version
from tests.server.running import gearwatch

COMMANDS = sorted(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]


def test_every_command_is_covered() -> None:
    assert {"replay", "compare", "demo", "rules", "status", "certs", "server"} <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_prints_its_version(command: str) -> None:
    result = gearwatch(command, "--version")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"gearwatch {command} {package_version()}"


def test_nested_commands_and_the_server_script_print_their_version() -> None:
    assert gearwatch("certs", "ca", "--version").stdout.startswith("gearwatch certs ca ")
    assert gearwatch("--version").stdout.startswith("gearwatch ")
    server = subprocess.run(
        [sys.executable, "-c", "import sys; from gearwatch.cli.server import main; "
         "sys.argv[0] = 'gearwatch-server'; sys.exit(main(['--version']))"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert server.stdout.strip() == f"gearwatch-server {package_version()}"


@pytest.mark.parametrize(
    "argv",
    [
        ("replay", "day1.npy", "--bogus"),
        ("compare", "day1.npy", "--no-such-flag"),
        ("demo", "--duratoin", "5"),
        ("rules", "--time-scale", "0.01", "--bogus"),
        ("status", "--bogus"),
        ("certs", "ca", "--out-dir", "x", "--bogus"),
    ],
    ids=lambda argv: " ".join(argv[:2]),
)
def test_a_wrong_flag_prints_the_subcommands_own_usage(argv: tuple[str, ...]) -> None:
    result = gearwatch(*argv)
    assert result.returncode == 2
    command = " ".join(a for a in argv[:2] if not a.startswith("-") and "." not in a)
    prefix = command if argv[0] == "certs" else argv[0]
    assert result.stderr.startswith(f"usage: gearwatch {prefix} "), result.stderr
    assert f"gearwatch {prefix}: error: unrecognized arguments: " in result.stderr

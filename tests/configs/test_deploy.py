"""The deployment files: systemd units (hardening, commands), sysusers, example configs."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from gearwatch.agent.config import load_config, parse_config
from gearwatch.agent.sources import build_source
from gearwatch.server.config import UnknownAssets, load_server_config
from tests.configs.dashboards import REPO

DEPLOY = REPO / "deploy"
SERVER_UNIT = DEPLOY / "systemd" / "gearwatch-server.service"
REPLICA_UNIT = DEPLOY / "systemd" / "gearwatch-server@.service"
AGENT_UNIT = DEPLOY / "systemd" / "gearwatch-agent@.service"
SYSUSERS = DEPLOY / "sysusers.d" / "gearwatch.conf"
AGENT_EXAMPLE = DEPLOY / "agents" / "gearbox-01.example.yaml"
SERVER_EXAMPLE = DEPLOY / "server.yaml"

Unit = dict[str, list[tuple[str, str]]]

HARDENING = {
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "PrivateDevices": "yes",
    "NoNewPrivileges": "yes",
    "CapabilityBoundingSet": "",
}


def parse_unit(path: Path) -> Unit:
    """Sections of a unit file, each a list of (key, value) in order (keys may repeat)."""
    sections: Unit = {}
    current: list[tuple[str, str]] | None = None
    for number, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"{path}:{number}: a key outside any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path}:{number}: not KEY=VALUE: {raw!r}"
        assert not raw.rstrip().endswith("\\"), f"{path}:{number}: keep keys on one line"
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: Unit, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def value(unit: Unit, section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}: expected once, found {found}"
    return found[0]


@pytest.mark.parametrize("path", [SERVER_UNIT, REPLICA_UNIT, AGENT_UNIT], ids=lambda p: p.name)
def test_unit_is_hardened(path: Path) -> None:
    unit = parse_unit(path)
    assert {"Unit", "Service", "Install"} <= set(unit)
    for key, expected in HARDENING.items():
        assert value(unit, "Service", key) == expected, key
    user = values(unit, "Service", "User")
    assert user == ["gearwatch"] or values(unit, "Service", "DynamicUser") == ["yes"]
    assert value(unit, "Service", "Restart") in {"on-failure", "always"}
    assert value(unit, "Service", "RestartSec")
    assert value(unit, "Install", "WantedBy") == "multi-user.target"


def test_server_writes_only_its_state_directory() -> None:
    unit = parse_unit(SERVER_UNIT)
    assert value(unit, "Service", "StateDirectory") == "gearwatch"
    assert value(unit, "Service", "ReadWritePaths").split() == ["/var/lib/gearwatch"]
    config = load_server_config(SERVER_EXAMPLE)
    assert config.state.path.parent == Path("/var/lib/gearwatch")


def test_agent_writes_only_its_disk_buffer() -> None:
    # Its one writable path is its own buffer folder, not the server's state directory.
    unit = parse_unit(AGENT_UNIT)
    assert value(unit, "Service", "StateDirectory") == "gearwatch-agent/%i"
    assert value(unit, "Service", "ReadWritePaths").split() == ["/var/lib/gearwatch-agent/%i"]
    for key in ("LogsDirectory", "CacheDirectory"):
        assert not values(unit, "Service", key), key
    config = load_config(AGENT_EXAMPLE)
    assert config.buffer.type == "disk"
    assert config.buffer.path == Path("/var/lib/gearwatch-agent") / config.asset


def test_server_unit_runs_the_server_with_its_config() -> None:
    argv = shlex.split(value(parse_unit(SERVER_UNIT), "Service", "ExecStart"))
    assert Path(argv[0]).is_absolute() and Path(argv[0]).name == "gearwatch-server"
    assert argv[1:] == ["--config", "/etc/gearwatch/server.yaml"]


def test_replica_unit_is_the_server_unit_with_its_own_addresses_and_state() -> None:
    """``gearwatch-server@N``: replica N reads its addresses and state from ``N.env``."""
    unit, server = parse_unit(REPLICA_UNIT), parse_unit(SERVER_UNIT)
    env_file = "/etc/gearwatch/replicas/%i.env"
    assert value(unit, "Service", "EnvironmentFile") == env_file
    assert value(unit, "Unit", "AssertPathExists") == env_file
    assert "%i" in value(unit, "Unit", "Description")
    argv = shlex.split(value(unit, "Service", "ExecStart"))
    assert argv[:3] == shlex.split(value(server, "Service", "ExecStart"))
    assert argv[3:] == [
        "--grpc-listen",
        "${GEARWATCH_GRPC_LISTEN}",
        "--metrics-listen",
        "${GEARWATCH_METRICS_LISTEN}",
        "--state",
        "${GEARWATCH_STATE}",
    ]
    assert value(unit, "Service", "StateDirectory") == "gearwatch/replica-%i"
    assert value(unit, "Service", "ReadWritePaths").split() == ["/var/lib/gearwatch/replica-%i"]
    # Everything else, hardening included, is the single server's.
    own = {"EnvironmentFile", "ExecStart", "StateDirectory", "ReadWritePaths"}
    assert [kv for kv in unit["Service"] if kv[0] not in own] == [
        kv for kv in server["Service"] if kv[0] not in own
    ]


def test_replica_env_files_fill_the_unit(tmp_path: Path) -> None:
    """Each example env file sets exactly what the unit reads, its state in its own directory."""
    names = sorted(path.stem for path in (DEPLOY / "replicas").glob("*.env"))
    assert len(names) >= 2
    used = set(re.findall(r"\$\{(\w+)\}", value(parse_unit(REPLICA_UNIT), "Service", "ExecStart")))
    listens = []
    for name in names:
        text = (DEPLOY / "replicas" / f"{name}.env").read_text(encoding="utf-8")
        env = dict(
            line.split("=", 1) for line in text.splitlines() if line and not line.startswith("#")
        )
        assert set(env) == used, name
        state = Path(env["GEARWATCH_STATE"])
        assert state.parent == Path(f"/var/lib/gearwatch/replica-{name}"), state
        listens += [env["GEARWATCH_GRPC_LISTEN"], env["GEARWATCH_METRICS_LISTEN"]]
    assert len(listens) == len(set(listens)), "two replicas on one address"


def test_agent_unit_is_a_template_on_the_asset_id() -> None:
    unit = parse_unit(AGENT_UNIT)
    argv = shlex.split(value(unit, "Service", "ExecStart"))
    assert Path(argv[0]).is_absolute() and Path(argv[0]).name == "gearwatch-agent"
    assert argv[1:] == ["--config", "/etc/gearwatch/agents/%i.yaml"]
    assert value(unit, "Unit", "AssertPathExists") == "/etc/gearwatch/agents/%i.yaml"
    assert "%i" in value(unit, "Unit", "Description")


def test_sysusers_defines_the_unit_user() -> None:
    entries = [
        shlex.split(line)
        for line in SYSUSERS.read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    users = {entry[1]: entry for entry in entries if entry[0] == "u"}
    assert "gearwatch" in users
    assert users["gearwatch"][4] == "/var/lib/gearwatch"


def _units_with_fake_binaries(tmp_path: Path) -> list[Path]:
    """Copies of the units whose ExecStart points at stand-in executables in tmp_path."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in ("gearwatch-server", "gearwatch-agent"):
        (bin_dir / name).write_text("#!/bin/sh\nexit 0\n")
        (bin_dir / name).chmod(0o755)
    for source in (SERVER_UNIT, REPLICA_UNIT, AGENT_UNIT):
        text = re.sub(
            r"^ExecStart=\S*/(gearwatch-\w+)",
            lambda m: f"ExecStart={bin_dir}/{m.group(1)}",
            source.read_text(encoding="utf-8"),
            flags=re.MULTILINE,
        )
        (tmp_path / source.name).write_text(text, encoding="utf-8")
    return [
        tmp_path / SERVER_UNIT.name,
        tmp_path / "gearwatch-server@1.service",
        tmp_path / "gearwatch-agent@gearbox-01.service",
    ]


def _systemd_analyze() -> str:
    path = shutil.which("systemd-analyze")
    if path is None:
        pytest.skip("systemd-analyze not found (usual in containers); unit checks done by parsing")
    return path


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    """Systemd's own check; the binaries are stand-ins (the package is not installed here)."""
    analyze = _systemd_analyze()
    units = _units_with_fake_binaries(tmp_path)
    result = subprocess.run(
        [analyze, "verify", *map(str, units)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "gearwatch" not in result.stderr, result.stderr


@pytest.mark.parametrize(
    "unit",
    [
        "gearwatch-server.service",
        "gearwatch-server@1.service",
        "gearwatch-agent@gearbox-01.service",
    ],
)
def test_systemd_exposure_is_low(tmp_path: Path, unit: str) -> None:
    """`systemd-analyze security` scores the sandbox; 0 is locked down, 10 is exposed."""
    analyze = _systemd_analyze()
    _units_with_fake_binaries(tmp_path)
    result = subprocess.run(
        [analyze, "security", "--offline=yes", str(tmp_path / unit)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    if "--offline" in result.stderr and "unrecognized" in result.stderr:
        pytest.skip("systemd-analyze too old for --offline (systemd < 250)")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr
    found = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout)
    assert found, result.stdout[-2000:]
    assert float(found.group(1)) <= 3.0, result.stdout


# --- example configurations ---------------------------------------------------


def test_agent_example_config() -> None:
    """The example loads with the agent's own loader and builds its source."""
    config = load_config(AGENT_EXAMPLE)
    assert config.server == "127.0.0.1:50051"
    # The file is installed as /etc/gearwatch/agents/ASSET.yaml: its name is the asset.
    assert config.asset == AGENT_EXAMPLE.name.removesuffix(".example.yaml") == "gearbox-01"
    assert config.source.type in {"simulator", "file", "tacho"}
    assert build_source(config.source, config.framing) is not None
    framing = config.framing
    assert framing.samples_per_rev == 1200
    assert framing.fs is not None and framing.rpm is not None
    # Synchronous sampling: fs = samples_per_rev · rpm / 60.
    assert framing.fs == pytest.approx(framing.samples_per_rev * framing.rpm / 60)
    assert (config.batch.revolutions, config.batch.max_latency_seconds) == (16, 0.5)
    assert config.connect_timeout_seconds is None  # under systemd, retry for ever


def test_server_example_config() -> None:
    """The example loads with the server's own loader and serves the example agent's asset."""
    config = load_server_config(SERVER_EXAMPLE)
    assert config.grpc.listen == "127.0.0.1:50051"
    assert config.metrics.listen == "127.0.0.1:9109"
    assert config.unknown_assets is UnknownAssets.REFUSE
    agent = yaml.safe_load(AGENT_EXAMPLE.read_text(encoding="utf-8"))
    assert agent["asset"] in config.assets
    assert config.default_pipeline.detectors[0].name == "optimal_filter"
    assert config.default_pipeline.learn_revolutions == 50


def test_agent_config_shown_in_the_docs_loads() -> None:
    doc = (REPO / "docs" / "deployment.md").read_text(encoding="utf-8")
    section = doc.split("## Deploying agents, one per gearbox", 1)[1]
    (snippet,) = re.findall(r"```yaml\n(.*?)```", section.split("\n## ", 1)[0], flags=re.DOTALL)
    config = parse_config(yaml.safe_load(snippet), "docs/deployment.md")
    assert config.asset == "gearbox-01"
    assert config.source.type == "tacho"

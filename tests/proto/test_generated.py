"""The wire contract: generated code matches the proto, and every field is documented."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "proto" / "generate.sh"
PROTO = ROOT / "proto" / "gearwatch" / "v1" / "ingest.proto"


def check(script: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(script), "--check"], capture_output=True, text=True, timeout=120, check=False
    )


def test_generated_code_matches_the_proto() -> None:
    result = check(SCRIPT)
    assert result.returncode == 0, result.stdout + result.stderr


def test_check_mode_reports_drift(tmp_path: Path) -> None:
    copy = tmp_path / "proto"
    shutil.copytree(ROOT / "proto", copy, ignore=shutil.ignore_patterns("__pycache__"))
    generated = copy / "gearwatch" / "v1" / "ingest_pb2.pyi"
    generated.write_text(generated.read_text() + "\n# edited by hand\n")
    result = check(copy / "generate.sh")
    assert result.returncode == 1
    assert "out of date" in result.stderr


def test_every_field_and_enum_value_is_documented() -> None:
    lines = PROTO.read_text().splitlines()
    member = re.compile(r"^\s+(optional |repeated )?([\w.]+ )?\w+ = \d+;")
    bare = [
        f"line {i + 1}: {line.strip()}"
        for i, line in enumerate(lines)
        if member.match(line) and not lines[i - 1].strip().startswith("//")
    ]
    assert not bare


def test_package_and_services_are_the_contract() -> None:
    assert ingest_pb2.DESCRIPTOR.package == "gearwatch.v1"
    ingest = ingest_pb2.DESCRIPTOR.services_by_name["Ingest"].methods_by_name["Stream"]
    assert ingest.client_streaming and ingest.server_streaming
    admin = ingest_pb2.DESCRIPTOR.services_by_name["Admin"]
    assert set(admin.methods_by_name) == {
        "Relearn",
        "Status",
        "ImportBaseline",
        "Evidence",
        "UndoRelearn",
        "History",
        "ResetNumbering",
    }
    assert hasattr(ingest_pb2_grpc, "IngestStub") and hasattr(ingest_pb2_grpc, "AdminStub")
    assert ingest_pb2.Frame.DESCRIPTOR.fields_by_name["speed_rpm"].has_presence

"""``gearwatch relearn`` / ``relearn --undo`` / ``reset-numbering``: confirmed, or refused.

The commands run in real subprocesses against a real gRPC server whose Admin
handler is a small in-process one (`Handler`) wrapped in the audit
(`gearwatch.server.audited_admin.AuditedAdmin`). A terminal is a real pty.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from gearwatch.server.admin_service import AssetStatusData, DetectorStatusData
from gearwatch.server.audit import Action, AuditStore, Outcome
from gearwatch.server.audited_admin import AuditedAdmin
from gearwatch.server.grpc_service import build_grpc_server
from tests.server.running import gearwatch
from tests.server.test_grpc_service import FakeSink

TIMEOUT = 30.0


@dataclass
class Handler:
    """Two assets: ``flagged`` (C_dd = 1) and ``healthy``; records what it was asked."""

    calls: list[tuple[str, str]] = field(default_factory=list)
    positions: dict[str, int | None] = field(default_factory=lambda: {"flagged": 41, "healthy": 7})

    def _detectors(self, asset: str) -> tuple[DetectorStatusData, ...]:
        cdd = 1 if asset == "flagged" else 0
        return (
            DetectorStatusData("optimal_filter", "monitoring", 1.0, 2.5, cdd),
            DetectorStatusData("kurtosis", "learning", 0.4, float("nan"), 0),
        )

    def status(self) -> list[AssetStatusData]:
        return [
            AssetStatusData(a, p, 100, self._detectors(a))
            for a, p in sorted(self.positions.items())
        ]

    def relearn(self, asset: str) -> bool:
        self.calls.append(("relearn", asset))
        return asset in self.positions

    def reset_numbering(self, asset: str) -> bool:
        self.calls.append(("reset_numbering", asset))
        if asset not in self.positions:
            return False
        self.positions[asset] = None
        return True

    def import_baseline(self, asset: str, baseline: bytes) -> Sequence[str]:
        self.calls.append(("import_baseline", asset))
        return ("optimal_filter",)

    def export_baseline(self, asset: str) -> bytes | None:
        return b"the learned baseline of " + asset.encode()

    def evidence(self, asset: str) -> list[bytes] | None:
        return []


@dataclass
class Served:
    handler: Handler
    audit: AuditStore
    target: str


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    handler = Handler()
    audit = AuditStore(tmp_path / "state.sqlite.audit")
    server, _, port = build_grpc_server(
        FakeSink(), AuditedAdmin(handler, audit), "127.0.0.1:0", max_workers=8
    )
    server.start()
    try:
        yield Served(handler, audit, f"127.0.0.1:{port}")
    finally:
        server.stop(0).wait(TIMEOUT)
        audit.close()


def _on_pty(args: Sequence[str], answer: str | None) -> tuple[int, str]:
    """Run ``gearwatch ARGS`` on a terminal; type ``answer`` once it asks. Status, all output."""
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gearwatch.cli.main", *args],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        close_fds=True,
    )
    os.close(slave)
    output = b""
    deadline = time.monotonic() + TIMEOUT
    answered = answer is None
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(master, 4096)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not chunk:
                    break
                output += chunk
            if not answered and (b"[y/N]" in output or b"anyway: " in output):
                os.write(master, answer.encode() + b"\n")  # type: ignore[union-attr]
                answered = True
            if proc.poll() is not None and not ready:
                break
        status = proc.wait(TIMEOUT)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    return status, output.decode(errors="replace").replace("\r\n", "\n")


@pytest.mark.parametrize(
    "command",
    [
        ["relearn", "healthy"],
        ["relearn", "--undo", "healthy"],
        ["reset-numbering", "healthy"],
        ["relearn", "healthy", "--state", "/nonexistent/state.sqlite"],
    ],
)
def test_without_a_terminal_or_yes_the_command_refuses_and_changes_nothing(
    served: Served, command: list[str]
) -> None:
    target = [] if "--state" in command else ["--server", served.target]
    done = subprocess.run(
        [sys.executable, "-m", "gearwatch.cli.main", *command, *target],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert "not a terminal" in done.stderr and "--yes" in done.stderr
    # the status command it proposes reaches the same server (or state file)
    where = "--state" if "--state" in command else f"--server {served.target}"
    assert f"`gearwatch status {where}" in done.stderr
    assert served.handler.calls == []
    assert served.audit.records("healthy") == []


def test_on_a_terminal_a_healthy_asset_asks_y_or_n(served: Served) -> None:
    status, output = _on_pty(["relearn", "healthy", "--server", served.target], "n")
    assert status == 1 and "Nothing changed" in output
    assert "S_d=2.5" in output and "kurtosis" in output and "learning (40 %)" in output
    assert "FLAGGED" not in output
    assert served.handler.calls == []
    status, output = _on_pty(["relearn", "healthy", "--server", served.target], "y")
    assert status == 0, output
    assert served.handler.calls == [("relearn", "healthy")]


@pytest.mark.parametrize("answer", ["y", "yes", "", "flag"])
def test_a_flagged_asset_says_so_loudly_and_needs_its_id_typed(served: Served, answer: str) -> None:
    status, output = _on_pty(["relearn", "flagged", "--server", served.target], answer)
    assert "FLAGGED NOW (C_dd = 1 from optimal_filter)" in output
    assert "learns the fault as its baseline" in output
    assert status == 1 and "Nothing changed" in output
    assert served.handler.calls == []
    status, output = _on_pty(["relearn", "flagged", "--server", served.target], "flagged")
    assert status == 0, output
    assert served.handler.calls == [("relearn", "flagged")]


def test_yes_skips_the_question_and_the_action_is_audited(served: Served) -> None:
    done = gearwatch("relearn", "flagged", "--yes", "--server", served.target)
    assert done.returncode == 0, done.stderr
    (entry,) = served.audit.records("flagged")
    assert (entry.action, entry.outcome, entry.undoable) == (Action.RELEARN, Outcome.DONE, True)
    assert entry.identity.startswith("peer ipv4:127.0.0.1:")
    assert [(d.name, d.threshold, d.cdd) for d in entry.detectors] == [
        ("optimal_filter", 2.5, 1),
        ("kurtosis", None, 0),
    ]
    kept = served.audit.kept("flagged")
    assert kept is not None and kept.body == b"the learned baseline of flagged"


def test_reset_numbering_is_confirmed_audited_and_reports_the_old_position(
    served: Served,
) -> None:
    status, output = _on_pty(["reset-numbering", "healthy", "--server", served.target], "y")
    assert status == 0, output
    assert "committed sequence (7)" in output and "was sequence 7" in output
    assert served.handler.calls == [("reset_numbering", "healthy")]
    (entry,) = served.audit.records("healthy")
    assert entry.action is Action.RESET_NUMBERING and entry.detail == "committed sequence was 7"
    assert served.audit.kept("healthy") is None  # a reset replaces no baseline
    unknown = gearwatch("reset-numbering", "nope", "--yes", "--server", served.target)
    assert unknown.returncode == 1 and "NOT_FOUND" in unknown.stderr
    assert served.audit.records("nope") == []  # nothing happened: nothing recorded


def test_undo_restores_the_kept_baseline_once_then_fails_precondition(served: Served) -> None:
    nothing = gearwatch("relearn", "--undo", "healthy", "--yes", "--server", served.target)
    assert nothing.returncode == 1
    assert "FAILED_PRECONDITION" in nothing.stderr and "no previous baseline" in nothing.stderr
    assert gearwatch("relearn", "healthy", "--yes", "--server", served.target).returncode == 0
    undo = gearwatch("relearn", "--undo", "healthy", "--yes", "--server", served.target)
    assert undo.returncode == 0, undo.stderr
    assert served.handler.calls[-1] == ("import_baseline", "healthy")
    again = gearwatch("relearn", "--undo", "healthy", "--yes", "--server", served.target)
    assert again.returncode == 1 and "already restored" in again.stderr
    history = gearwatch("status", "--history", "healthy", "--server", served.target)
    assert history.returncode == 0, history.stderr
    lines = history.stdout.splitlines()
    assert "healthy: 2 operator actions" in lines[0]
    assert [line.split()[2:4] for line in lines if line.startswith("#")] == [
        ["relearn", "done"],
        ["undo-relearn", "done"],
    ]
    assert "restored the baseline replaced by record" in history.stdout

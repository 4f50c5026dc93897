"""Run code of gearwatch as it was before several channels per asset, beside today's.

`old_tree` unpacks commit `BEFORE_CHANNELS` (``git archive``, no change to the
working tree or its git state) into a temporary folder laid out as the
``gearwatch.*`` namespace (the package-dir mapping, as ``tests/typecheck.sh``
does), and `run_old` runs a script with it first on ``PYTHONPATH`` in a fresh
interpreter. Tests use it to write a disk buffer or a state file with the old
code and read it with today's: the compatibility claims are checked against
the real old code, not against a description of it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

__all__ = ["BEFORE_CHANNELS", "old_tree", "run_old"]

BEFORE_CHANNELS = "c5b0769"
"""The last commit before ``Frame.channel`` (#11 item 5)."""

_ROOT = Path(__file__).resolve().parents[1]
_PARTS = ("common", "agent", "server", "plugins", "offline", "tools", "cli")


def old_tree(where: Path) -> Path:
    """The namespace folder of `BEFORE_CHANNELS` under ``where`` (skips without git history)."""
    if shutil.which("git") is None:
        pytest.skip("git is needed to unpack the pre-channel code")
    archive = where / "old.tar"
    with archive.open("wb") as out:
        done = subprocess.run(
            ["git", "-C", str(_ROOT), "archive", BEFORE_CHANNELS],
            stdout=out,
            stderr=subprocess.PIPE,
            check=False,
        )
    if done.returncode != 0:
        pytest.skip(f"commit {BEFORE_CHANNELS} is not in this checkout: {done.stderr!r}")
    src = where / "src"
    with tarfile.open(archive) as tar:
        tar.extractall(src, filter="data")
    namespace = where / "ns" / "gearwatch"
    namespace.mkdir(parents=True)
    for part in _PARTS:
        (namespace / part).symlink_to(src / part)
    (namespace / "v1").symlink_to(src / "proto" / "gearwatch" / "v1")
    return namespace.parent


def run_old(tree: Path, script: str, *args: str) -> str:
    """Run ``script`` with the old tree as ``gearwatch``; its stdout (fails the test on failure)."""
    check = (
        "import gearwatch.v1.ingest_pb2 as pb, sys\n"
        "assert 'channel' not in pb.Frame.DESCRIPTOR.fields_by_name, 'not the old tree'\n"
    )
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, "-c", check + script, *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout

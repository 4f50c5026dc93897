"""A throwaway PostgreSQL cluster for tests: ``initdb`` in a temporary folder, a unix socket there.

Debian's ``postgresql`` package provides the binaries (``tests/run.sh``
installs it when run as root). As root, the cluster runs as the
``postgres`` system user (PostgreSQL refuses to run as root). Without
PostgreSQL the tests that need it skip with the reason, except under
``CI=true``, where a missing database is a broken set-up and fails.

Use the ``postgres_url`` fixture (a fresh, empty database per test) by
importing it into a test module::

    from tests.server.postgres_cluster import postgres_cluster, postgres_url
"""

from __future__ import annotations

import glob
import itertools
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

__all__ = ["Cluster", "find_bin", "postgres_cluster", "postgres_url", "start_cluster"]

_START_TIMEOUT_S = 60
"""``pg_ctl -w`` waits this long for the server to accept connections (a slow CI disk)."""


def find_bin() -> Path | None:
    """The folder of ``initdb``/``pg_ctl`` (Debian's newest version first), or None."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=_version, reverse=True)
    if found:
        return Path(found[0]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _version(path: str) -> int:
    try:
        return int(Path(path).parts[4])
    except (IndexError, ValueError):
        return 0


@dataclass
class Cluster:
    """A running cluster: its folder, socket folder and superuser; `url` makes databases."""

    bin: Path
    folder: Path
    user: str
    _names: itertools.count[int]

    @property
    def socket_dir(self) -> Path:
        """The unix socket's folder (the cluster listens on no TCP port)."""
        return self.folder / "socket"

    def url(self, dbname: str = "postgres") -> str:
        """The URL of ``dbname`` over the cluster's unix socket."""
        return f"postgresql://{self.user}@/{dbname}?host={self.socket_dir}"

    def new_database(self) -> str:
        """Create an empty database; its name (`url` gives its URL)."""
        name = f"gw_test_{next(self._names)}"
        self.psql(f"CREATE DATABASE {name}")
        return name

    def psql(self, sql: str, dbname: str = "postgres") -> str:
        """Run ``sql`` through ``psql`` (a separate client: what an operator would type)."""
        done = subprocess.run(
            [str(self.bin / "psql"), "-X", "-q", "-A", "-t", "-v", "ON_ERROR_STOP=1",
             "-d", self.url(dbname), "-c", sql],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        if done.returncode != 0:
            raise RuntimeError(f"psql failed: {done.stderr.strip()}")
        return done.stdout.strip()


def _as_cluster_user(argv: list[str]) -> list[str]:
    """``argv`` run as ``postgres`` when we are root (PostgreSQL will not run as root)."""
    if os.geteuid() != 0:
        return argv
    return ["runuser", "-u", "postgres", "--", *argv]


def _unavailable(reason: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"PostgreSQL is required under CI=true: {reason}")
    pytest.skip(f"PostgreSQL tests skipped: {reason} (Debian: apt-get install postgresql)")


def start_cluster(folder: Path) -> Cluster:
    """``initdb`` and start a cluster in ``folder``, an empty folder the cluster's user can reach.

    As root, ``folder`` is given to ``postgres``; its parent must let that
    user through (``tempfile.mkdtemp()``'s own folder does, under ``/tmp``).
    """
    bin_dir = find_bin()
    if bin_dir is None:
        _unavailable("initdb not found (no /usr/lib/postgresql/*/bin, none on PATH)")
        raise AssertionError("unreachable")
    if os.geteuid() == 0:
        try:
            import pwd

            pwd.getpwnam("postgres")
        except KeyError:
            _unavailable("running as root and there is no 'postgres' system user")
    user = "postgres" if os.geteuid() == 0 else os.environ.get("USER", "postgres")
    data, sockets = folder / "data", folder / "socket"
    folder.mkdir(parents=True, exist_ok=True)
    sockets.mkdir(exist_ok=True)
    if os.geteuid() == 0:
        shutil.chown(folder, "postgres")
        shutil.chown(sockets, "postgres")
    subprocess.run(
        _as_cluster_user([str(bin_dir / "initdb"), "-D", str(data), "-U", user,
                          "--auth=trust", "--encoding=UTF8", "--no-instructions"]),
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    options = f"-k {sockets} -c listen_addresses='' -c max_connections=40"
    subprocess.run(
        _as_cluster_user([str(bin_dir / "pg_ctl"), "-D", str(data), "-o", options,
                          "-l", str(folder / "log"), "-w", "-t", str(_START_TIMEOUT_S), "start"]),
        check=True, capture_output=True, timeout=_START_TIMEOUT_S + 30,
    )  # fmt: skip
    return Cluster(bin_dir, folder, user, itertools.count(1))


def stop_cluster(cluster: Cluster) -> None:
    """Stop the cluster (fast shutdown) and remove its folder."""
    subprocess.run(
        _as_cluster_user([str(cluster.bin / "pg_ctl"), "-D", str(cluster.folder / "data"),
                          "-m", "fast", "-w", "stop"]),
        check=False, capture_output=True, timeout=120,
    )  # fmt: skip
    shutil.rmtree(cluster.folder, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[Cluster]:
    """One cluster for the test session (in a temporary folder the cluster's user can reach)."""
    folder = Path(tempfile.mkdtemp(prefix="gearwatch-pg-"))
    try:
        cluster = start_cluster(folder)
    except subprocess.CalledProcessError as exc:
        shutil.rmtree(folder, ignore_errors=True)
        log = exc.stderr.decode(errors="replace") if exc.stderr else ""
        raise RuntimeError(f"the test PostgreSQL cluster did not start: {log}") from exc
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    try:
        yield cluster
    finally:
        stop_cluster(cluster)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def postgres_url(postgres_cluster: Cluster) -> str:
    """The URL of a fresh, empty database of the session's cluster."""
    return postgres_cluster.url(postgres_cluster.new_database())

"""Real processes on loopback for the integration test: start, wait, stop, report.

Every process runs in its own session (its own process group), logs to a file
in a temporary folder and is stopped by signalling its whole group: SIGTERM,
then SIGKILL after a grace time. `ProcessGroup` stops what it started in
reverse order, so a fixture holding one cannot leak a process::

    with ProcessGroup(tmp_path / "logs") as procs:
        server = start_gearwatch_server(procs, state=tmp_path / "state.sqlite")
        ...

`WebhookReceiver` is an Alertmanager webhook receiver inside the test: an
HTTP server on 127.0.0.1, port 0, that keeps every notification posted to it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import pytest

__all__ = [
    "GearwatchServer",
    "ManagedProcess",
    "Notification",
    "ProcessGroup",
    "PrometheusApi",
    "WebhookReceiver",
    "console_script",
    "free_port",
    "http_get",
    "http_json",
    "start_alertmanager",
    "start_gearwatch_server",
    "start_prometheus",
    "wait_for",
]

LOOPBACK = "127.0.0.1"

T = TypeVar("T")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (bound to port 0, then released).

    For the servers that cannot report the port they bound (Prometheus,
    Alertmanager); the gearwatch server binds port 0 itself and says which.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        port: int = sock.getsockname()[1]
        return port


def http_get(url: str, *, timeout: float = 5.0) -> str:
    """The body of a GET as text."""
    with urllib.request.urlopen(url, timeout=timeout) as response:
        text: str = response.read().decode("utf-8")
        return text


def http_json(url: str, *, timeout: float = 5.0) -> Any:
    """The body of a GET, parsed as JSON."""
    return json.loads(http_get(url, timeout=timeout))


def wait_for(
    condition: Callable[[], T | None],
    *,
    what: str,
    timeout: float = 60.0,
    step: float = 0.5,
    diagnose: Callable[[], str] | None = None,
) -> T:
    """Poll ``condition`` until it returns something truthy, and return that.

    A connection error or bad JSON counts as "not yet" (a server still
    starting). Past ``timeout`` seconds it fails the test with ``what``, the
    last error and the text of ``diagnose()``.
    """
    deadline = time.monotonic() + timeout
    last_error: Exception | None = None
    while True:
        try:
            result = condition()
        except (OSError, ValueError) as exc:
            last_error = exc
        else:
            if result:
                return result
        if time.monotonic() >= deadline:
            message = f"timed out after {timeout:.0f} s waiting for {what}"
            if last_error is not None:
                message += f" (last error: {last_error!r})"
            if diagnose is not None:
                message += "\n" + diagnose()
            pytest.fail(message, pytrace=False)
        time.sleep(step)


def console_script(name: str) -> str:
    """The installed command ``name``: beside this Python first, else on ``PATH``."""
    beside = Path(sys.executable).parent / name
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed: run `pip install -e .` first")
    return found


@dataclass
class ManagedProcess:
    """A process started by `ProcessGroup`, its output going to ``log``."""

    name: str
    argv: tuple[str, ...]
    popen: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        """The process id (also its process group id)."""
        return self.popen.pid

    def running(self) -> bool:
        """Whether it has not exited yet."""
        return self.popen.poll() is None

    def output(self) -> str:
        """Everything it has written so far (stdout and stderr)."""
        return self.log.read_text(encoding="utf-8", errors="replace")

    def tail(self, lines: int = 25) -> str:
        """Its last ``lines`` lines of output."""
        return "\n".join(self.output().splitlines()[-lines:])

    def stop(self, *, grace: float = 10.0) -> int:
        """SIGTERM to its process group, SIGKILL after ``grace`` seconds; the exit status."""
        self._signal_group(signal.SIGTERM)
        try:
            return self.popen.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            self._signal_group(signal.SIGKILL)
            return self.popen.wait(timeout=10)
        finally:
            # Children that outlived the leader go with it.
            self._signal_group(signal.SIGKILL)

    def _signal_group(self, signum: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signum)


class ProcessGroup:
    """Processes started for one test, each in its own session, all stopped on exit."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.processes: list[ManagedProcess] = []

    def start(self, name: str, argv: Sequence[str | Path]) -> ManagedProcess:
        """Start ``argv`` in a new session, stdout and stderr to ``LOG_DIR/NAME.log``."""
        log = self.log_dir / f"{name}.log"
        args = tuple(str(a) for a in argv)
        with log.open("wb") as out:
            popen = subprocess.Popen(
                args,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        process = ManagedProcess(name, args, popen, log)
        self.processes.append(process)
        return process

    def stop_all(self) -> None:
        """Stop every process still running, the last started first."""
        for process in reversed(self.processes):
            process.stop()

    def report(self, lines: int = 15) -> str:
        """The exit state and last lines of output of every process."""
        parts = []
        for p in self.processes:
            state = "running" if p.running() else f"exited {p.popen.returncode}"
            parts.append(f"--- {p.name} ({state}): {' '.join(p.argv)}\n{p.tail(lines)}")
        return "\n".join(parts)

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop_all()


def _wait_ready(process: ManagedProcess, url: str, *, timeout: float = 60.0) -> None:
    def ready() -> bool:
        if not process.running():
            pytest.fail(
                f"{process.name} exited with {process.popen.returncode}:\n{process.tail()}",
                pytrace=False,
            )
        http_get(url, timeout=2)
        return True

    wait_for(ready, what=f"{process.name} at {url}", timeout=timeout, diagnose=process.tail)


@dataclass(frozen=True)
class GearwatchServer:
    """A running ``gearwatch-server`` and the ports it bound."""

    process: ManagedProcess
    grpc_port: int
    metrics_port: int

    @property
    def grpc_target(self) -> str:
        """``HOST:PORT`` for the agents."""
        return f"{LOOPBACK}:{self.grpc_port}"

    @property
    def metrics_target(self) -> str:
        """``HOST:PORT`` for Prometheus."""
        return f"{LOOPBACK}:{self.metrics_port}"


_SERVER_READY = re.compile(r"\(port (\d+)\), metrics http://[^\s/]+:(\d+)/metrics")


def start_gearwatch_server(
    procs: ProcessGroup,
    *,
    state: Path,
    name: str = "gearwatch-server",
    config: Path | None = None,
) -> GearwatchServer:
    """``gearwatch-server`` on ports 0 of 127.0.0.1; waits for the line naming its ports.

    ``config`` is a server configuration file (``--config``; e.g. assets with
    their own pipelines); its addresses and state path are overridden by the
    flags, so the ports are still the system's choice.
    """
    process = procs.start(
        name,
        [
            console_script("gearwatch-server"),
            *(["--config", str(config)] if config is not None else []),
            "--grpc-listen",
            f"{LOOPBACK}:0",
            "--metrics-listen",
            f"{LOOPBACK}:0",
            "--state",
            state,
            "--grace",
            "2",
        ],
    )

    def ports() -> tuple[int, int] | None:
        if not process.running():
            pytest.fail(f"{name} exited:\n{process.tail()}", pytrace=False)
        match = _SERVER_READY.search(process.output())
        return (int(match.group(1)), int(match.group(2))) if match else None

    grpc_port, metrics_port = wait_for(ports, what=f"{name} to listen", diagnose=process.tail)
    server = GearwatchServer(process, grpc_port, metrics_port)
    _wait_ready(process, f"http://{server.metrics_target}/metrics")
    return server


def start_prometheus(
    procs: ProcessGroup, binary: str, *, config: Path, storage: Path, port: int
) -> PrometheusApi:
    """Prometheus on 127.0.0.1:``port``, its TSDB in ``storage``; waits until ready."""
    process = procs.start(
        "prometheus",
        [
            binary,
            f"--config.file={config}",
            f"--storage.tsdb.path={storage}",
            f"--web.listen-address={LOOPBACK}:{port}",
            "--log.level=info",
        ],
    )
    api = PrometheusApi(f"http://{LOOPBACK}:{port}")
    _wait_ready(process, f"{api.url}/-/ready")
    return api


def start_alertmanager(
    procs: ProcessGroup, binary: str, *, config: Path, storage: Path, port: int
) -> str:
    """Alertmanager on 127.0.0.1:``port``, clustering off; waits until ready, returns its URL."""
    process = procs.start(
        "alertmanager",
        [
            binary,
            f"--config.file={config}",
            f"--storage.path={storage}",
            f"--web.listen-address={LOOPBACK}:{port}",
            "--cluster.listen-address=",
        ],
    )
    url = f"http://{LOOPBACK}:{port}"
    _wait_ready(process, f"{url}/-/ready")
    return url


class PrometheusApi:
    """The few calls of Prometheus' HTTP API the test makes."""

    def __init__(self, url: str) -> None:
        self.url = url

    def _get(self, path: str, **params: str) -> Any:
        query = f"?{urllib.parse.urlencode(params)}" if params else ""
        body = http_json(f"{self.url}{path}{query}")
        if body.get("status") != "success":
            raise ValueError(f"{path}: {body}")
        return body["data"]

    def query(self, expr: str) -> list[dict[str, Any]]:
        """An instant query's result (a list of series, empty if none)."""
        data = self._get("/api/v1/query", query=expr)
        if data["resultType"] in ("scalar", "string"):
            return [{"metric": {}, "value": data["result"]}]
        result: list[dict[str, Any]] = data["result"]
        return result

    def alerts(self) -> list[dict[str, Any]]:
        """Active (pending or firing) alerts."""
        alerts: list[dict[str, Any]] = self._get("/api/v1/alerts")["alerts"]
        return alerts

    def targets(self) -> list[dict[str, Any]]:
        """Active scrape targets with their health, last scrape and last error."""
        targets: list[dict[str, Any]] = self._get("/api/v1/targets")["activeTargets"]
        return targets


@dataclass(frozen=True)
class Notification:
    """One webhook notification: the path it was posted to and its JSON payload."""

    path: str
    payload: dict[str, Any]

    def alerts(self) -> list[dict[str, Any]]:
        """The alerts it carries."""
        alerts: list[dict[str, Any]] = self.payload.get("alerts", [])
        return alerts


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def do_POST(self) -> None:
        length = int(self.headers.get("Content-Length", "0"))
        body = self.rfile.read(length)
        try:
            payload = json.loads(body)
        except ValueError:
            self.send_error(400, "expected JSON")
            return
        with self.server.lock:
            self.server.received.append(Notification(self.path, payload))
        self.send_response(200)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, format: str, *args: Any) -> None:
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self) -> None:
        super().__init__((LOOPBACK, 0), _Handler)
        self.lock = threading.Lock()
        self.received: list[Notification] = []


class WebhookReceiver:
    """An Alertmanager webhook receiver on 127.0.0.1 (port 0), in a thread."""

    def __init__(self) -> None:
        self._server = _Server()
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True
        )

    @property
    def netloc(self) -> str:
        """``127.0.0.1:PORT``, for the receiver URLs."""
        return f"{LOOPBACK}:{self._server.server_address[1]}"

    def notifications(self) -> list[Notification]:
        """Every notification received so far, in order."""
        with self._server.lock:
            return list(self._server.received)

    def __enter__(self) -> WebhookReceiver:
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

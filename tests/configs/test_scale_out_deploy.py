"""The scale-out deployment files (issue #14, item 7), checked by the tools that run them.

- ``deploy/haproxy/haproxy.cfg``: ``haproxy -c`` accepts it, and a real HAProxy
  running it in front of two real ``gearwatch-server`` replicas routes every
  asset to one replica by its ``gearwatch-asset`` header, marks down a replica
  whose gRPC health service says NOT_SERVING, and, when a replica hangs
  (SIGSTOP), marks it down and resets its open streams (``on-marked-down
  shutdown-sessions``) well before the 60 s stream timeouts would, the next
  call of its assets reaching the replica left;
- the replicas' env files, HAProxy's server lines and Prometheus' file_sd
  targets name the same replicas and addresses, and a real Prometheus loads
  the file_sd example with the labels the rules expect.

HAProxy comes from the Debian package ``haproxy``; without it these tests skip,
except in CI (``CI`` set) where they fail.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import threading
from collections.abc import Iterator
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path

import grpc
import pytest
import yaml
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from tests.configs.dashboards import REPO, RULES_FILE, require_tool
from tests.configs.realservers import (
    LOOPBACK,
    GearwatchServer,
    ProcessGroup,
    free_port,
    start_gearwatch_server,
    start_prometheus,
    wait_for,
)

DEPLOY = REPO / "deploy"
HAPROXY_CFG = DEPLOY / "haproxy" / "haproxy.cfg"
REPLICA_ENVS = sorted((DEPLOY / "replicas").glob("*.env"))
FILE_SD = DEPLOY / "prometheus" / "gearwatch-replicas.yml"
PROMETHEUS_REPLICAS = DEPLOY / "prometheus" / "prometheus-replicas.example.yml"
STREAM_TIMEOUT_S = 60.0
"""The shipped ``timeout client``/``timeout server``: an HTTP/2 stream idle this long is cut."""


@pytest.fixture(scope="module")
def haproxy() -> str:
    return require_tool("haproxy", "haproxy")


# --- the file itself ------------------------------------------------------------


def _directives(text: str) -> list[str]:
    """The configuration's lines without comments and indentation."""
    lines = (line.split("#", 1)[0].strip() for line in text.splitlines())
    return [line for line in lines if line]


def test_haproxy_accepts_the_config(haproxy: str) -> None:
    result = subprocess.run(
        [haproxy, "-c", "-f", str(HAPROXY_CFG)], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Configuration file is valid" in result.stdout + result.stderr


def test_haproxy_routes_by_asset_with_checks_and_timeouts_above_the_heartbeat() -> None:
    lines = _directives(HAPROXY_CFG.read_text(encoding="utf-8"))
    for wanted in (
        "mode http",
        "balance hdr(gearwatch-asset)",
        "hash-type consistent",
        "option tcp-check",
        "default-server proto h2 check inter 1s fall 2 rise 2 on-marked-down shutdown-sessions",
    ):
        assert wanted in lines, wanted
    (bind,) = (line for line in lines if line.startswith("bind "))
    assert bind.endswith("proto h2"), bind
    timeouts = dict(
        line.removeprefix("timeout ").split() for line in lines if line.startswith("timeout ")
    )
    assert timeouts["client"] == timeouts["server"] == f"{STREAM_TIMEOUT_S:g}s", timeouts
    assert "tunnel" not in timeouts  # does not apply to HTTP/2 streams: not a knob here
    doc = (REPO / "docs" / "scale-out.md").read_text(encoding="utf-8")
    assert f"below {STREAM_TIMEOUT_S:g} s" in doc  # the heartbeat's bound, said where it is set


def _hpack_literal(index: int, value: str) -> bytes:
    """A header field, literal without indexing, its name from the static table (RFC 7541)."""
    prefix = bytes([index]) if index < 15 else bytes([15, index - 15])
    encoded = value.encode()
    return prefix + bytes([len(encoded)]) + encoded


def _h2_frame(kind: int, flags: int, stream: int, payload: bytes) -> bytes:
    return (
        len(payload).to_bytes(3, "big") + bytes([kind, flags]) + stream.to_bytes(4, "big") + payload
    )


def grpc_health_check_request() -> bytes:
    """The bytes of an HTTP/2 ``grpc.health.v1.Health/Check`` call with an empty request."""
    headers = (
        bytes([0x83, 0x86])  # :method POST, :scheme http (static table 3 and 6)
        + _hpack_literal(4, "/grpc.health.v1.Health/Check")  # :path
        + _hpack_literal(1, "gearwatch")  # :authority
        + _hpack_literal(31, "application/grpc")  # content-type
        + b"\x00\x02te\x08trailers"  # te: trailers (a new name)
    )
    return (
        b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
        + _h2_frame(0x4, 0, 0, b"")  # SETTINGS, none changed
        + _h2_frame(0x1, 0x4, 1, headers)  # HEADERS, END_HEADERS
        + _h2_frame(0x0, 0x1, 1, b"\x00\x00\x00\x00\x00")  # DATA, END_STREAM: empty message
    )


def test_the_health_check_bytes_are_a_grpc_health_call() -> None:
    lines = _directives(HAPROXY_CFG.read_text(encoding="utf-8"))
    (send,) = (line for line in lines if line.startswith("tcp-check send-binary "))
    assert send.split()[-1] == grpc_health_check_request().hex()
    serving = health_pb2.HealthCheckResponse(status=health_pb2.HealthCheckResponse.SERVING)
    message = serving.SerializeToString()
    assert (
        "tcp-check expect binary " + (b"\x00" + len(message).to_bytes(4, "big") + message).hex()
        in lines
    )


# --- the replicas, HAProxy and Prometheus agree -----------------------------------


def _env(path: Path) -> dict[str, str]:
    pairs = (line.split("=", 1) for line in _directives(path.read_text(encoding="utf-8")))
    return {key: value for key, value in pairs}


def test_replica_env_files_haproxy_and_file_sd_name_the_same_replicas() -> None:
    assert len(REPLICA_ENVS) >= 2
    envs = {path.stem: _env(path) for path in REPLICA_ENVS}
    for name, env in envs.items():
        assert set(env) == {"GEARWATCH_GRPC_LISTEN", "GEARWATCH_METRICS_LISTEN", "GEARWATCH_STATE"}
        assert env["GEARWATCH_STATE"].startswith(f"/var/lib/gearwatch/replica-{name}/"), env
    lines = _directives(HAPROXY_CFG.read_text(encoding="utf-8"))
    servers = [line.split() for line in lines if line.startswith("server ")]
    assert {(s[1], s[2], tuple(s[3:])) for s in servers} == {
        (f"replica-{name}", env["GEARWATCH_GRPC_LISTEN"], ("id", name))
        for name, env in envs.items()
    }
    groups = yaml.safe_load(FILE_SD.read_text(encoding="utf-8"))
    targets = {target: group["labels"] for group in groups for target in group["targets"]}
    assert set(targets) == {env["GEARWATCH_METRICS_LISTEN"] for env in envs.values()}
    assert {labels["replica"] for labels in targets.values()} == set(envs)
    # The rules aggregate over instance, pod and replica: no other label may differ.
    common = [{k: v for k, v in labels.items() if k != "replica"} for labels in targets.values()]
    assert all(labels == common[0] for labels in common), common
    assert "replica" in RULES_FILE.read_text(encoding="utf-8")


def test_prometheus_loads_the_file_sd_example(tmp_path: Path) -> None:
    promtool = require_tool("promtool", "prometheus")
    prometheus = require_tool("prometheus", "prometheus")
    for source in (PROMETHEUS_REPLICAS, FILE_SD, RULES_FILE):
        (tmp_path / source.name).write_text(source.read_text(encoding="utf-8"), encoding="utf-8")
    config = tmp_path / PROMETHEUS_REPLICAS.name
    check = subprocess.run(
        [promtool, "check", "config", str(config)], capture_output=True, text=True, check=False
    )
    assert check.returncode == 0, check.stdout + check.stderr
    with ProcessGroup(tmp_path / "logs") as procs:
        api = start_prometheus(
            procs, prometheus, config=config, storage=tmp_path / "tsdb", port=free_port()
        )
        found = wait_for(
            lambda: {t["labels"]["instance"]: t["labels"] for t in api.targets()} or None,
            what="Prometheus to list the file_sd targets",
            diagnose=procs.report,
        )
    envs = [_env(path) for path in REPLICA_ENVS]
    assert set(found) == {env["GEARWATCH_METRICS_LISTEN"] for env in envs}
    for labels in found.values():
        assert labels["job"] == "gearwatch" and labels["site"] and labels["plant"], labels


# --- a real HAProxy in front of real replicas -----------------------------------------


@dataclass
class Proxy:
    """HAProxy running the shipped configuration, pointed at the test's replicas."""

    port: int
    socket_path: Path
    log: Path

    def states(self) -> dict[str, tuple[str, str]]:
        """Each backend server's (status, last check status), from the runtime API."""
        with socket.socket(socket.AF_UNIX) as sock:
            sock.connect(str(self.socket_path))
            sock.sendall(b"show stat\n")
            chunks = []
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        rows = b"".join(chunks).decode().splitlines()
        header = rows[0].lstrip("# ").split(",")
        table = [dict(zip(header, row.split(","), strict=False)) for row in rows[1:] if row]
        return {
            row["svname"]: (row["status"], row["check_status"])
            for row in table
            if row.get("pxname") == "gearwatch_replicas" and row["svname"].startswith("replica")
        }

    def routed(self) -> list[tuple[str, str]]:
        """(replica, asset) of every request logged so far, in order."""
        text = self.log.read_text(encoding="utf-8", errors="replace")
        return re.findall(r"gearwatch_replicas/(replica-\d+) .*?\{([^}]*)\}", text)


def _proxy_config(shipped: str, *, port: int, sock: Path, servers: dict[str, str]) -> str:
    """The shipped file with the test's addresses; every edit must find its line."""
    edits = [
        ("log /dev/log local0", "log stderr format raw local0 info"),
        ("stats socket /run/haproxy/admin.sock", f"stats socket {sock}"),
        ("bind :50051 proto h2", f"bind {LOOPBACK}:{port} proto h2"),
        # Two file descriptors per connection: 10,000 needs a higher limit than
        # a test process may have (HAProxy refuses to start below it).
        ("    maxconn 10000\n", "    maxconn 1000\n"),
    ]
    for old, new in edits:
        assert shipped.count(old) == 1, old
        shipped = shipped.replace(old, new)
    shipped, count = re.subn(r"^    server replica-.*\n", "", shipped, flags=re.MULTILINE)
    assert count >= 2
    lines = [
        f"    server {name} {address} id {i}"
        for i, (name, address) in enumerate(servers.items(), 1)
    ]
    return shipped + "\n".join(lines) + "\n"


class _DrainingReplica:
    """A real gRPC server whose health service says NOT_SERVING (a replica shutting down)."""

    def __init__(self) -> None:
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        servicer = health.HealthServicer()
        servicer.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
        health_pb2_grpc.add_HealthServicer_to_server(servicer, self.server)
        self.port = self.server.add_insecure_port(f"{LOOPBACK}:0")

    def __enter__(self) -> _DrainingReplica:
        self.server.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.server.stop(grace=None)


def _check(channel: grpc.Channel, asset: str) -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    response = stub.Check(
        health_pb2.HealthCheckRequest(), timeout=10, metadata=[("gearwatch-asset", asset)]
    )
    return int(response.status)


@pytest.fixture
def proxy_and_replicas(
    haproxy: str, tmp_path: Path
) -> Iterator[tuple[Proxy, dict[str, GearwatchServer]]]:
    with ProcessGroup(tmp_path / "logs") as procs, _DrainingReplica() as draining:
        replicas = {
            f"replica-{n}": start_gearwatch_server(
                procs, state=tmp_path / f"replica-{n}.sqlite", name=f"replica-{n}"
            )
            for n in (1, 2)
        }
        servers = {name: r.grpc_target for name, r in replicas.items()}
        servers["replica-3"] = f"{LOOPBACK}:{draining.port}"
        port, sock = free_port(), tmp_path / "haproxy.sock"
        config = tmp_path / "haproxy.cfg"
        config.write_text(
            _proxy_config(
                HAPROXY_CFG.read_text(encoding="utf-8"), port=port, sock=sock, servers=servers
            ),
            encoding="utf-8",
        )
        process = procs.start("haproxy", [haproxy, "-db", "-f", config])
        proxy = Proxy(port, sock, process.log)
        try:
            yield proxy, replicas
        finally:
            for replica in replicas.values():  # a stopped process cannot be stopped by SIGTERM
                os.kill(replica.process.pid, signal.SIGCONT)


def test_haproxy_keeps_each_asset_on_one_replica_and_moves_a_hung_replicas_streams(
    proxy_and_replicas: tuple[Proxy, dict[str, GearwatchServer]],
) -> None:
    proxy, replicas = proxy_and_replicas
    # The two gearwatch replicas answer SERVING, the draining stand-in NOT_SERVING.
    wait_for(
        lambda: (
            proxy.states()
            == {
                "replica-1": ("UP", "L7OK"),
                "replica-2": ("UP", "L7OK"),
                "replica-3": ("DOWN", "L7TOUT"),
            }
        ),
        what="HAProxy's checks: replicas 1 and 2 up, the NOT_SERVING one down",
        timeout=30,
        diagnose=lambda: repr(proxy.states()),
    )
    assets = [f"gearbox-{i:02d}" for i in range(16)]
    with grpc.insecure_channel(f"{LOOPBACK}:{proxy.port}") as channel:
        for _ in range(2):
            for asset in assets:
                assert _check(channel, asset) == health_pb2.HealthCheckResponse.SERVING

        def all_logged() -> list[tuple[str, str]] | None:
            routed = proxy.routed()
            return routed if len(routed) == 2 * len(assets) else None

        routed = wait_for(
            all_logged,
            what="HAProxy to log every call",
            diagnose=lambda: proxy.log.read_text(),
        )
        owner = {asset: replica for replica, asset in routed[: len(assets)]}
        assert routed[len(assets) :] == [(owner[a], a) for a in assets]  # the same replica again
        assert set(owner.values()) == {"replica-1", "replica-2"}  # both serve, never replica-3

        # A stream of an asset of replica 1 stays open on it...
        asset = next(a for a in assets if owner[a] == "replica-1")
        stub = health_pb2_grpc.HealthStub(channel)
        watch = stub.Watch(health_pb2.HealthCheckRequest(), metadata=[("gearwatch-asset", asset)])
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        ended: list[grpc.RpcError] = []

        def wait_end() -> None:
            try:
                for _ in watch:
                    pass
            except grpc.RpcError as exc:
                ended.append(exc)

        waiter = threading.Thread(target=wait_end, daemon=True)
        waiter.start()
        # ...until replica 1 hangs: marked down, its streams reset, well before
        # the stream timeouts could end them.
        os.kill(replicas["replica-1"].process.pid, signal.SIGSTOP)
        waiter.join(timeout=STREAM_TIMEOUT_S / 2)
        watch.cancel()
        assert ended, "the hung replica's stream was not reset (on-marked-down shutdown-sessions)"
        assert proxy.states()["replica-1"][0] == "DOWN"
        # The asset's next call reaches the replica left.
        assert _check(channel, asset) == health_pb2.HealthCheckResponse.SERVING
        rerouted = wait_for(
            lambda: [r for r in proxy.routed() if r[1] == asset][-1:] or None,
            what="the rerouted call in HAProxy's log",
        )
        assert rerouted == [("replica-2", asset)]

"""Four maximum-length streams beside a normal agent: its worst ack latency, the server's RSS.

The attack of #13 item 2: streams of the longest revolutions the server
accepts, in 16 MiB messages, each sent as soon as the last was acknowledged
(an agent catching up), while a normal agent (1,200 samples a revolution,
8 revolutions a message every 0.1 s) measures send → ack. The server runs in
a process of its own, default pipeline and default per-asset budget
(`gearwatch.server.budget`), state on a temporary folder. First the normal
agent alone (the same-run baseline), then beside the four.

It also sends one message of the wire's longest revolution (1,048,576
samples), which the budget must refuse before learning any of it.

Usage::

    python benchmarks/bench_budget_attack.py [--seconds 40] [--attackers 4]

Prints one JSON object: the normal agent's median, p99 and worst latency
alone and under attack, the attackers' acknowledged revolutions, the
longest revolution allowed, and the server's peak RSS (``VmHWM``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from gearwatch.server.frames import PROTOCOL_VERSION
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

_SERVER = """
import json, sys
from prometheus_client import CollectorRegistry
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
app = ServerApp(load_server_config(None, {"grpc_listen": "127.0.0.1:0",
    "metrics_listen": "127.0.0.1:0", "state": sys.argv[1]}), registry=CollectorRegistry()).start()
print(json.dumps({"port": app.grpc_port}), flush=True)
sys.stdin.read()
app.stop()
"""

MESSAGE_BYTES = 16 * 1024 * 1024 - 64 * 1024
"""Samples a message holds: just under the 16 MiB limit, headers included."""


def _frames(asset: str, first: int, count: int, length: int, rng: np.random.Generator) -> list[Any]:
    stamp = int(time.time() * 1e9)
    phase = np.sin(2 * np.pi * 23 * np.arange(length) / length)
    return [
        ingest_pb2.Frame(
            asset=asset,
            sequence=first + i,
            samples_per_rev=length,
            timestamp_unix_nano=stamp,
            samples=(phase + 0.1 * rng.standard_normal(length)).astype("<f4").tobytes(),
        )
        for i in range(count)
    ]


class _Stream:
    """One agent stream: Hello, then batches sent one at a time, each waiting for its Ack."""

    def __init__(self, target: str, asset: str) -> None:
        options = [
            ("grpc.max_send_message_length", 1 << 25),
            ("grpc.max_receive_message_length", 1 << 25),
        ]
        self.channel = grpc.insecure_channel(target, options=options)
        self._out: list[Any] = []
        self._ready = threading.Condition()
        self._closed = False
        stub = ingest_pb2_grpc.IngestStub(self.channel)
        self._replies = stub.Stream(self._messages(asset))
        welcome = next(self._replies).welcome
        position = welcome.positions[0] if welcome.positions else None
        self.next = position.committed_sequence + 1 if position and position.has_committed else 0

    def _messages(self, asset: str) -> Any:
        yield ingest_pb2.AgentMessage(
            hello=ingest_pb2.Hello(assets=[asset], protocol_version=PROTOCOL_VERSION, agent_id="b")
        )
        while True:
            with self._ready:
                while not self._out and not self._closed:
                    self._ready.wait()
                if self._closed:
                    return
                message = self._out.pop(0)
            yield message

    def send(self, frames: list[Any]) -> ingest_pb2.Ack:
        with self._ready:
            self._out.append(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames)))
            self._ready.notify()
        ack: ingest_pb2.Ack = next(self._replies).ack
        return ack

    def close(self) -> None:
        with self._ready:
            self._closed = True
            self._ready.notify()
        self.channel.close()


def _normal(target: str, seconds: float, latencies: list[float]) -> None:
    rng = np.random.default_rng(1)
    stream = _Stream(target, "normal")
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            frames = _frames("normal", stream.next, 8, 1200, rng)
            sent = time.monotonic()
            stream.send(frames)
            latencies.append(time.monotonic() - sent)
            stream.next += 8
            time.sleep(max(0.0, 0.1 - (time.monotonic() - sent)))
    finally:
        stream.close()


def _attacker(target: str, asset: str, length: int, stop: threading.Event, done: list[int]) -> None:
    rng = np.random.default_rng(abs(hash(asset)) % 2**32)
    per_message = max(1, MESSAGE_BYTES // (4 * length + 32))
    frames = _frames(asset, 0, per_message, length, rng)  # the same samples every time
    stream = _Stream(target, asset)
    try:
        while not stop.is_set():
            for i, f in enumerate(frames):
                f.sequence = stream.next + i
            ack = stream.send(frames)
            if ack.rejections:
                raise RuntimeError(f"{asset}: {ack.rejections[0].message}")
            stream.next += per_message
            done.append(per_message)
    except grpc.RpcError as exc:
        if not stop.is_set():
            done.append(-1)
            print(f"{asset}: {exc.code().name}: {exc.details()}", file=sys.stderr)
    finally:
        stream.close()


def _refused_longest(target: str) -> str:
    stream = _Stream(target, "longest")
    try:
        ack = stream.send(_frames("longest", 0, 1, 1 << 20, np.random.default_rng(0)))
    except grpc.RpcError as exc:
        return f"stream ended {exc.code().name}: {exc.details()}"
    finally:
        stream.close()
    if ack.rejections:
        reason = ingest_pb2.Rejection.Reason.Name(ack.rejections[0].reason)
        return f"rejected {reason}: {ack.rejections[0].message}"
    return "accepted"


def _summary(latencies: list[float]) -> dict[str, float]:
    ms = np.array(latencies) * 1e3
    return {
        "acks": len(ms),
        "median_ms": round(float(np.median(ms)), 1),
        "p99_ms": round(float(np.percentile(ms, 99)), 1),
        "worst_ms": round(float(ms.max()), 1),
    }


def _rss(pid: int) -> dict[str, int]:
    fields = dict(
        line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
    )
    return {k: int(fields[k].split()[0]) // 1024 for k in ("VmRSS", "VmHWM")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--attackers", type=int, default=4)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        server = subprocess.Popen(
            [sys.executable, "-c", _SERVER, str(Path(folder) / "state.sqlite")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert server.stdout is not None and server.stdin is not None
            target = f"127.0.0.1:{json.loads(server.stdout.readline())['port']}"
            alone: list[float] = []
            _normal(target, min(10.0, args.seconds / 4), alone)
            refused = _refused_longest(target)
            from gearwatch.server.budget import AssetBudget, measure_footprint
            from gearwatch.server.pipeline_config import DEFAULT_PIPELINE
            from gearwatch.server.plugin_host import PluginHost

            longest = measure_footprint(DEFAULT_PIPELINE, PluginHost()).max_samples_per_rev(
                AssetBudget()
            )
            stop, done = threading.Event(), []
            attackers = [
                threading.Thread(target=_attacker, args=(target, f"big-{i}", longest, stop, done))
                for i in range(args.attackers)
            ]
            for t in attackers:
                t.start()
            time.sleep(2.0)  # every attacker's first message in
            beside: list[float] = []
            _normal(target, args.seconds, beside)
            stop.set()
            for t in attackers:
                t.join(120)
            rss = _rss(server.pid)
            print(
                json.dumps(
                    {
                        "longest_revolution_allowed": longest,
                        "wire_longest_revolution": refused,
                        "normal_alone": _summary(alone),
                        "normal_beside_attack": _summary(beside),
                        "attackers": args.attackers,
                        "attack_revolutions_acked": sum(d for d in done if d > 0),
                        "attack_streams_failed": sum(1 for d in done if d < 0),
                        "server_rss_mib": rss["VmRSS"],
                        "server_peak_rss_mib": rss["VmHWM"],
                    },
                    indent=2,
                )
            )
            server.stdin.close()
            server.wait(60)
        finally:
            if server.poll() is None:
                server.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())

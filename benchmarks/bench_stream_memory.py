"""Server memory per open idle Ingest stream, for the shipped channel arguments and candidates.

Usage::

    python benchmarks/bench_stream_memory.py [--streams 1000] [--only NAME,...]

For each option set a fresh server process is started (the gearwatch
``grpc.aio`` server with a no-op sink, its `server_options` plus the set's
arguments), this process opens ``--streams`` streams to it over loopback, one
connection each as agents do, sends each Hello and waits for its Welcome,
then reads the server's RSS: (RSS with every stream open and idle - RSS
before the first) / streams is the cost of one. It closes them and reads how
much RSS came back, opens as many again (reconnecting agents: how much more
it grows), closes those and asks the server to ``malloc_trim`` (how much of
what it holds is free heap glibc kept). Last it sends one message of 15 MiB
on one more stream (the server must still receive what its 16 MiB limit
allows) and times 300 small batch round trips on it (a set must slow
neither). Every set is measured against ``default`` (the shipped
arguments) in the same run.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import json
import os
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

import grpc

from gearwatch.server.frames import PROTOCOL_VERSION
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc

__all__ = ["CANDIDATES", "main"]

_Options = list[tuple[str, int | str]]

CANDIDATES: dict[str, _Options] = {
    "default": [],
    "no_bdp_probe": [("grpc.http2.bdp_probe", 0)],
    "lookahead_16k": [("grpc.http2.lookahead_bytes", 16 * 1024)],
    "write_buffer_16k": [("grpc.http2.write_buffer_size", 16 * 1024)],
    "max_frame_16k": [("grpc.http2.max_frame_size", 16 * 1024)],
    "read_chunk_4k": [
        ("grpc.experimental.tcp_read_chunk_size", 4096),
        ("grpc.experimental.tcp_min_read_chunk_size", 256),
    ],
    "hpack_1k": [
        ("grpc.http2.hpack_table_size.decoder", 1024),
        ("grpc.http2.hpack_table_size.encoder", 1024),
    ],
    "target_latency": [("grpc.optimization_target", "latency")],
    "target_throughput": [("grpc.optimization_target", "throughput")],
    "concurrent_streams_4": [("grpc.max_concurrent_streams", 4)],
}
"""Server channel arguments tried on top of the shipped ones; ``default`` adds none."""

_LIMIT = 16 * 1024 * 1024
_BIG = 15 * 1024 * 1024
_CLIENT_OPTIONS = [
    ("grpc.max_send_message_length", _LIMIT),
    ("grpc.max_receive_message_length", _LIMIT),
    # Channels of one process share connections by default: one per agent, as agents have.
    ("grpc.use_local_subchannel_pool", 1),
]


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


def _sockets(pid: int) -> int:
    """Open sockets of a process: one per agent connection (and its listener)."""
    fds = Path(f"/proc/{pid}/fd")
    return sum(1 for fd in fds.iterdir() if os.readlink(fd).startswith("socket:"))


# -- the server process -------------------------------------------------------------------


class _NullSink:
    """Commits nothing, refuses nothing: the stream's own cost alone."""

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return dict.fromkeys(assets)

    def samples_per_rev(self, asset: str) -> int | None:
        return None

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()

    def apply(self, asset: str, frames: Sequence[Any]) -> int:
        return int(frames[-1].sequence)

    def reject(self, rejection: Any) -> None:
        pass

    def report_gap(self, asset: str, first: int, last: int, reason: str) -> int:
        return last

    def agent_connected(self, delta: int) -> None:
        pass


class _NullAdmin:
    def status(self) -> list[Any]:
        return []


def _serve(options: _Options, streams: int) -> None:
    """Run a server with ``options`` added; print its port; stop when stdin closes."""
    from gearwatch.server import grpc_service
    from gearwatch.server.config import AdmissionConfig

    shipped = grpc_service.server_options

    def server_options(max_message_bytes: int) -> list[tuple[str, Any]]:
        return [*shipped(max_message_bytes), *options]

    grpc_service.server_options = server_options  # type: ignore[assignment]
    server, _, port = grpc_service.build_grpc_server(
        _NullSink(),  # type: ignore[arg-type]
        _NullAdmin(),  # type: ignore[arg-type]
        "127.0.0.1:0",
        max_streams=streams + 10,
        admission=AdmissionConfig(max_assets=streams + 10),
    )
    server.start()
    print(port, flush=True)
    for line in sys.stdin:  # "trim": give freed heap back to the system (glibc), then answer
        if line.strip() == "trim":
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        print("ok", flush=True)
    server.stop(0).wait()


# -- the client side ----------------------------------------------------------------------


class _Agent:
    def __init__(self, target: str, asset: str) -> None:
        self.asset = asset
        self.channel = grpc.aio.insecure_channel(target, options=_CLIENT_OPTIONS)
        self.call = ingest_pb2_grpc.IngestStub(self.channel).Stream()

    async def hello(self) -> None:
        hello = ingest_pb2.Hello(assets=[self.asset], protocol_version=PROTOCOL_VERSION)
        await self.call.write(ingest_pb2.AgentMessage(hello=hello))
        reply = await self.call.read()
        assert reply.WhichOneof("kind") == "welcome", reply

    async def send(self, frame: ingest_pb2.Frame) -> ingest_pb2.Ack:
        await self.call.write(ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=[frame])))
        reply = await self.call.read()
        if reply is grpc.aio.EOF:
            raise RuntimeError(f"stream ended: {await self.call.code()}")
        return reply.ack

    async def close(self) -> None:
        self.call.cancel()
        await self.channel.close()


def _frame(asset: str, seq: int, samples: int) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset=asset,
        sequence=seq,
        samples_per_rev=samples,
        timestamp_unix_nano=time.time_ns(),
        samples=bytes(4 * samples),
    )


async def _bounded(calls: list[Any], at_once: int = 100) -> None:
    gate = asyncio.Semaphore(at_once)

    async def one(call: Any) -> None:
        async with gate:
            await call()

    await asyncio.gather(*(one(c) for c in calls))


async def _measure(
    target: str, pid: int, streams: int, trim: Callable[[], Awaitable[int]]
) -> dict[str, float]:
    warm = _Agent(target, "warm")  # load the code paths before the baseline
    await warm.hello()
    await warm.close()
    await asyncio.sleep(0.5)
    before = _rss_kib(pid)
    agents = [_Agent(target, f"a{i}") for i in range(streams)]
    await _bounded([a.hello for a in agents])
    await asyncio.sleep(1.0)  # let the server settle its buffers
    loaded = _rss_kib(pid)
    sockets = _sockets(pid)
    await _bounded([a.close for a in agents])
    await asyncio.sleep(2.0)
    after = _rss_kib(pid)
    agents = [_Agent(target, f"b{i}") for i in range(streams)]  # as many reconnect
    await _bounded([a.hello for a in agents])
    await asyncio.sleep(1.0)
    reopened = _rss_kib(pid)
    await _bounded([a.close for a in agents])
    await asyncio.sleep(2.0)
    trimmed = await trim()
    probe = _Agent(target, "probe")
    await probe.hello()
    started = time.perf_counter()
    await probe.send(_frame("probe", 0, _BIG // 4))  # rejected (sample values), but received
    big_seconds = time.perf_counter() - started
    started = time.perf_counter()
    for seq in range(1, 301):
        await probe.send(_frame("probe", seq, 1024))
    small_seconds = (time.perf_counter() - started) / 300
    await probe.close()
    return {
        "kib_per_stream": (loaded - before) / streams,
        "server_sockets": sockets,
        "returned_ratio": (loaded - after) / max(1, loaded - before),
        "reopened_growth_ratio": (reopened - loaded) / max(1, loaded - before),
        "trimmed_returned_ratio": (loaded - trimmed) / max(1, loaded - before),
        "big_message_ms": big_seconds * 1000,
        "small_roundtrip_us": small_seconds * 1e6,
    }


def measure(name: str, options: _Options, streams: int) -> dict[str, float]:
    """One option set in a fresh server process."""
    process = subprocess.Popen(
        [sys.executable, __file__, "--serve", json.dumps(options), "--streams", str(streams)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        port = int(process.stdout.readline())
        stdin, stdout = process.stdin, process.stdout
        assert stdin is not None

        async def trim() -> int:
            stdin.write("trim\n")
            stdin.flush()
            await asyncio.get_running_loop().run_in_executor(None, stdout.readline)
            return _rss_kib(process.pid)

        return asyncio.run(_measure(f"127.0.0.1:{port}", process.pid, streams, trim))
    finally:
        assert process.stdin is not None
        process.stdin.close()
        process.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    """Measure every option set (or ``--only``) and print one line each, default first."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", type=int, default=1000)
    parser.add_argument("--only", default="")
    parser.add_argument("--serve", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve is not None:
        _serve([tuple(o) for o in json.loads(args.serve)], args.streams)
        return 0
    names = [n for n in args.only.split(",") if n] or list(CANDIDATES)
    if "default" not in names:
        names.insert(0, "default")
    print(f"{args.streams} idle streams, one connection each; cores: {os.cpu_count()}")
    print("returned: of the RSS the streams took, what closing them gave back; reopen +: growth")
    print("when as many reconnect; trimmed: given back after malloc_trim (free heap glibc kept)")
    heads = ("kB/stream", "vs default", "returned", "reopen +", "trimmed", "15 MiB ms", "small µs")
    widths = (10, 11, 9, 9, 8, 10, 9)
    print(f"{'options':<22}" + "".join(f"{h:>{w}}" for h, w in zip(heads, widths, strict=True))
          + f"{'sockets':>8}")  # fmt: skip
    base = 0.0
    for name in names:
        result = measure(name, CANDIDATES[name], args.streams)
        kib = result["kib_per_stream"] * 1.024  # kB (1000 bytes), as the issue quotes
        base = base or kib
        print(
            f"{name:<22}{kib:>10.1f}{kib / base:>10.2f}x{result['returned_ratio']:>9.0%}"
            f"{result['reopened_growth_ratio']:>9.0%}{result['trimmed_returned_ratio']:>8.0%}"
            f"{result['big_message_ms']:>10.0f}{result['small_roundtrip_us']:>9.0f}",
            f"{int(result['server_sockets']):>8}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

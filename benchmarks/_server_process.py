"""The server under test, in a process of its own, and the handle the benchmarks drive it by.

Run as a script, this module starts a `ServerApp` on loopback with a chosen
pipeline, prints one JSON line (its ports and how long it took to start,
restoring every asset of the store), then serves until it reads ``stop`` (or
end of file) on stdin. A separate process is what lets a benchmark read the
server's own CPU time and memory from ``/proc`` while the load generator runs
elsewhere.

With ``--bare`` it serves the same wire with nothing of gearwatch behind it: a
``grpc.aio`` server that answers the Hello with a Welcome and each FrameBatch
with an Ack of its last sequence, after one ``numpy.frombuffer`` per frame
(`_BareIngest`). That is the floor the issue's throughput is measured
against: what Python gRPC and protobuf cost on the same load.

With ``--profile FILE`` every thread the server starts (its gRPC pool threads,
which run decoding, detectors, commits and acks) gets its own cProfile
profiler timed by that thread's CPU clock, so the time a thread spends waiting
for the GIL or for an fsync is not charged to the function that waits; the
profiles are merged into one pstats file at stop.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import json
import logging
import marshal
import os
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO, Any, Self

import grpc
import grpc.aio
import numpy as np
from _fleet import plugin_host, server_config
from _machine import pin_to_cpu, process_cpu_seconds, process_rss_bytes

from gearwatch.server.app import ServerApp
from gearwatch.v1 import ingest_pb2

__all__ = ["ServerProcess", "main"]

_START_TIMEOUT_SECONDS = 180.0
_STOP_TIMEOUT_SECONDS = 60.0


class _ThreadProfiles:
    """One CPU-timed cProfile per thread started from now on (``threading.setprofile``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._profiles: list[cProfile.Profile] = []
        threading.setprofile(self._start_thread)

    def _start_thread(self, frame: FrameType, event: str, arg: Any) -> None:
        # The first profile event of a new thread: hand the thread to cProfile,
        # which replaces this hook for that thread.
        profile = cProfile.Profile(time.thread_time)
        with self._lock:
            self._profiles.append(profile)
        profile.enable()

    def dump(self, path: Path) -> None:
        """Merge every thread's finished calls into one pstats file at ``path``."""
        threading.setprofile(None)
        merged: dict[Any, Any] = {}
        with self._lock:
            profiles = list(self._profiles)
        for profile in profiles:
            # snapshot, not disable: a profiler can only be disabled by its own thread
            profile.snapshot_stats()
            stats: dict[Any, Any] = profile.stats
            for key, row in stats.items():
                merged[key] = _add_rows(merged.get(key), row)
        path.write_bytes(marshal.dumps(merged))


def _add_rows(old: Any, new: Any) -> Any:
    """Add two pstats rows ``(cc, nc, tt, ct, callers)``, as `pstats.Stats.add` does."""
    if old is None:
        return new
    callers = dict(old[4])
    for caller, value in new[4].items():
        previous = callers.get(caller)
        callers[caller] = (
            value
            if previous is None
            else tuple(a + b for a, b in zip(previous, value, strict=True))
        )
    return (old[0] + new[0], old[1] + new[1], old[2] + new[2], old[3] + new[3], callers)


_STREAM_METHOD = "/gearwatch.v1.Ingest/Stream"
_BARE_MESSAGE_BYTES = 16 * 1024 * 1024


class _BareIngest:
    """The ingest wire with no server behind it: decode each batch, acknowledge its last frame.

    Every frame's samples are read with one ``numpy.frombuffer`` and checked
    finite (what the cheapest server must do before it may acknowledge), so
    the figure is protobuf and gRPC's Python layer on the benchmark's load
    and nothing else; nothing is stored, scored or counted.
    """

    async def stream(
        self,
        requests: AsyncIterator[ingest_pb2.AgentMessage],
        context: grpc.aio.ServicerContext[ingest_pb2.AgentMessage, ingest_pb2.ServerMessage],
    ) -> AsyncIterator[ingest_pb2.ServerMessage]:
        """Hello → Welcome (nothing committed), then one Ack per FrameBatch."""
        asset = ""
        async for message in requests:
            if message.WhichOneof("kind") == "hello":
                asset = message.hello.assets[0]
                yield ingest_pb2.ServerMessage(
                    welcome=ingest_pb2.Welcome(
                        protocol_version=message.hello.protocol_version,
                        max_message_bytes=_BARE_MESSAGE_BYTES,
                    )
                )
                continue
            frames = message.batch.frames
            finite = all(
                bool(np.isfinite(np.frombuffer(f.samples, dtype="<f4")).all()) for f in frames
            )
            last = frames[-1].sequence if frames and finite else 0
            yield ingest_pb2.ServerMessage(
                ack=ingest_pb2.Ack(
                    committed=[
                        ingest_pb2.AssetPosition(
                            asset=asset, has_committed=bool(frames), committed_sequence=last
                        )
                    ]
                )
            )


async def _serve_bare(ready: asyncio.Future[int], stop: asyncio.Event) -> None:
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", _BARE_MESSAGE_BYTES),
            ("grpc.max_send_message_length", _BARE_MESSAGE_BYTES),
        ]
    )
    handler = grpc.stream_stream_rpc_method_handler(
        _BareIngest().stream,
        request_deserializer=ingest_pb2.AgentMessage.FromString,
        response_serializer=ingest_pb2.ServerMessage.SerializeToString,
    )
    service, method = _STREAM_METHOD.rsplit("/", 1)
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(service.lstrip("/"), {method: handler}),)
    )
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    ready.set_result(port)
    await stop.wait()
    await server.stop(grace=1.0)


def _run_bare() -> int:
    """Serve `_BareIngest` on an event loop thread until ``stop`` on stdin."""
    loop = asyncio.new_event_loop()
    ready: asyncio.Future[int] = loop.create_future()
    stop = asyncio.Event()
    thread = threading.Thread(
        target=loop.run_until_complete, args=(_serve_bare(ready, stop),), daemon=True
    )
    started = time.perf_counter()
    thread.start()
    port = asyncio.run_coroutine_threadsafe(_wait(ready), loop).result(timeout=60)
    line = {"grpc_port": port, "metrics_port": 0, "start_seconds": time.perf_counter() - started}
    print(json.dumps(line), flush=True)
    for text in sys.stdin:
        if text.strip() == "stop":
            break
    loop.call_soon_threadsafe(stop.set)
    thread.join(timeout=_STOP_TIMEOUT_SECONDS)
    print(json.dumps({"stopped": True}), flush=True)
    return 0


async def _wait(ready: asyncio.Future[int]) -> int:
    return await ready


def main(argv: list[str] | None = None) -> int:
    """Serve until ``stop`` on stdin; print the ports first and ``stopped`` last."""
    parser = argparse.ArgumentParser(description="The gearwatch server under benchmark.")
    parser.add_argument("--state", type=Path, required=True)
    parser.add_argument("--pipeline", required=True)
    parser.add_argument("--max-workers", type=int, default=64)
    parser.add_argument("--cpu", type=int, default=None)
    parser.add_argument("--profile", type=Path, default=None)
    parser.add_argument("--bare", action="store_true", help="a bare grpc.aio decode-and-ack server")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    pin_to_cpu(args.cpu)
    if args.bare:
        return _run_bare()
    profiles = _ThreadProfiles() if args.profile is not None else None
    app = ServerApp(server_config(args.state, args.pipeline, args.max_workers), host=plugin_host())
    started = time.perf_counter()
    app.start()
    ready = {
        "grpc_port": app.grpc_port,
        "metrics_port": app.metrics_port,
        "start_seconds": round(time.perf_counter() - started, 3),
    }
    print(json.dumps(ready), flush=True)
    for line in sys.stdin:
        if line.strip() == "stop":
            break
    writes = _write_stats(app)
    app.stop(grace=5.0)
    if profiles is not None:
        profiles.dump(args.profile)
    print(json.dumps({"stopped": True, **writes}), flush=True)
    return 0


def _write_stats(app: ServerApp) -> dict[str, int]:
    """Transactions and records the store committed (how many assets shared each fsync)."""
    store = getattr(app, "_store", None)
    stats = getattr(store, "write_stats", None)
    if stats is None:
        return {}
    written = stats()
    return {
        "transactions": written.transactions,
        "records": written.records,
        "state_bytes": written.state_bytes,
    }


def _read_line(stream: IO[bytes], deadline: float) -> str:
    """One line from a child's stdout, waiting until ``deadline`` (monotonic) at most."""
    buffer = b""
    with selectors.DefaultSelector() as selector:
        selector.register(stream, selectors.EVENT_READ)
        while not buffer.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not selector.select(left):
                raise TimeoutError(f"no line from the server process (got {buffer!r})")
            chunk = os.read(stream.fileno(), 1)
            if not chunk:
                raise RuntimeError(f"the server process ended (got {buffer!r})")
            buffer += chunk
    return buffer.decode()


class ServerProcess:
    """Starts `main` in a child process; use as a context manager.

    Parameters
    ----------
    state : Path
        The state store (seeded beforehand with `_fleet.seed_store`).
    pipeline : str
        A key of `_fleet.PIPELINES`.
    log : Path
        Where the server's stderr goes.
    max_workers : int
        The server's gRPC pool; must exceed the agent streams.
    cpu : int or None
        The one CPU the server may run on (None: any).
    profile : Path or None
        Where the merged pstats go at stop; None runs without profiling.
    bare : bool
        Serve the bare ``grpc.aio`` decode-and-ack baseline instead of
        gearwatch (``state`` and ``pipeline`` are then ignored).
    """

    def __init__(
        self,
        state: Path,
        pipeline: str,
        *,
        log: Path,
        max_workers: int = 64,
        cpu: int | None = None,
        profile: Path | None = None,
        bare: bool = False,
    ) -> None:
        self.command = [sys.executable, __file__, "--state", str(state), "--pipeline", pipeline]
        self.command += ["--max-workers", str(max_workers)]
        if bare:
            self.command.append("--bare")
        if cpu is not None:
            self.command += ["--cpu", str(cpu)]
        if profile is not None:
            self.command += ["--profile", str(profile)]
        self._log_path = log
        self._cpu = cpu
        self._proc: subprocess.Popen[bytes] | None = None
        self.grpc_target = ""
        self.metrics_url = ""
        self.start_seconds = 0.0
        self.stopped: dict[str, Any] = {}
        """The server's last line: ``stopped``, and its store's transactions and records."""

    @property
    def pid(self) -> int:
        """The server's process id."""
        assert self._proc is not None, "the server process is not running"
        return self._proc.pid

    def __enter__(self) -> Self:
        env = dict(os.environ)
        cpu = self._cpu
        if cpu is not None:
            # OpenBLAS sizes its thread pool when numpy is imported: pin before that, and
            # keep it to one thread, or its helpers would spin against the server's own.
            env["OPENBLAS_NUM_THREADS"] = "1"
        with self._log_path.open("ab") as log:
            self._proc = subprocess.Popen(
                self.command,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=log,
                env=env,
                preexec_fn=None if cpu is None else lambda: os.sched_setaffinity(0, {cpu}),
            )
        assert self._proc.stdout is not None
        try:
            line = _read_line(self._proc.stdout, time.monotonic() + _START_TIMEOUT_SECONDS)
        except BaseException:
            self._kill()
            raise
        ready = json.loads(line)
        self.grpc_target = f"127.0.0.1:{ready['grpc_port']}"
        self.metrics_url = f"http://127.0.0.1:{ready['metrics_port']}/metrics"
        self.start_seconds = float(ready["start_seconds"])
        return self

    def cpu_seconds(self) -> float:
        """CPU seconds the server has used so far (all its threads)."""
        return process_cpu_seconds(self.pid)

    def rss_bytes(self) -> int:
        """The server's resident memory now."""
        return process_rss_bytes(self.pid)

    def stop(self) -> None:
        """Ask the server to stop gracefully and wait for it (bounded), killing it if it hangs."""
        proc = self._proc
        if proc is None:
            return
        assert proc.stdin is not None and proc.stdout is not None
        try:
            proc.stdin.write(b"stop\n")
            proc.stdin.close()
            self.stopped = json.loads(
                _read_line(proc.stdout, time.monotonic() + _STOP_TIMEOUT_SECONDS)
            )
            proc.wait(timeout=_STOP_TIMEOUT_SECONDS)
        finally:
            self._kill()

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=_STOP_TIMEOUT_SECONDS)
        if proc is not None and proc.stdout is not None:
            proc.stdout.close()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


if __name__ == "__main__":
    sys.exit(main())

"""The demo behind ``gearwatch demo``: a server and three simulated gearboxes, one spalling.

Everything is real: the agents stream over gRPC on loopback, the server
commits to a SQLite state file, and the live table is read back from the
server's own ``/metrics`` endpoint, which Prometheus can scrape while the
demo runs. Time is accelerated: by default one simulated day (50 revolutions,
one reading of the paper's bench) passes per second, the first day is the
learning period, and the spall of ``gearbox-02`` starts on day 6.

The documented addresses (gRPC 127.0.0.1:50051, metrics 127.0.0.1:9109) are
the defaults, so ``gearwatch status`` and ``relearn`` find the demo without
flags and the example Prometheus scrapes it; an address already taken falls
back to a free port with a notice saying which, and how to reach it. On a
terminal the table is redrawn in place every second; piped, the demo prints
only its addresses and, at the end, the table and a summary (each gearbox's
flagged revolutions per paging detector), so a log holds a dozen lines, not
one table a second.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import socket
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Mapping
from pathlib import Path
from types import FrameType
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.agent.sources import Pacer, SimulatorSource
from gearwatch.agent.transport import StreamClient, TransportError
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config

__all__ = [
    "ASSETS",
    "PAGING_DETECTORS",
    "DemoAsset",
    "available",
    "format_summary",
    "format_table",
    "run_demo",
    "scrape",
]

REVOLUTIONS_PER_DAY = 50
LEARN_REVOLUTIONS = 50
"""The default pipeline's learning period: the first simulated day."""

PAGING_DETECTORS = ("optimal_filter", "gear_health")
"""The detectors the shipped GearToothFault alert pages on, which the summary counts."""


@dataclasses.dataclass(frozen=True)
class DemoAsset:
    """One simulated gearbox of the demo."""

    asset: str
    spall_day: float | None
    seed: int


ASSETS = (
    DemoAsset("gearbox-01", None, 11),
    DemoAsset("gearbox-02", 6.0, 12),
    DemoAsset("gearbox-03", None, 13),
)


def available(address: str) -> tuple[str, str | None]:
    """``address``, or the same host on a free port (port 0) with a notice if it is taken.

    Probed with a plain bind (no ``SO_REUSEPORT``), so a port another
    server holds, even one that would let gRPC share it, counts as taken.
    """
    host, _, port = address.rpartition(":")
    if port == "0":
        return address, None
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            return f"{host}:0", f"{address} is in use ({exc.strerror or exc}): taking a free port"
    return address, None


def _agent(asset: DemoAsset, target: str, rate: float) -> tuple[StreamClient, SimulatorSource]:
    model = GearboxModel(spall_onset_day=asset.spall_day)
    source = SimulatorSource(
        GearboxSimulator(model, seed=asset.seed),
        samples_per_rev=model.samples_per_rev,
        speed_rpm=model.rpm,
        revolutions_per_day=REVOLUTIONS_PER_DAY,
        pacer=Pacer(rate),
        start_day=1.0,
    )
    client = StreamClient(
        target,
        asset.asset,
        agent_id=f"demo-{asset.asset}",
        batch_revolutions=16,
        max_latency_seconds=0.25,
    )
    return client, source


def scrape(url: str) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    """Read ``/metrics`` into {metric sample name: {labels: value}}."""
    with urllib.request.urlopen(url, timeout=5) as response:
        text = response.read().decode()
    samples: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            samples.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return samples


def _value(samples: Mapping[str, Mapping[Any, float]], name: str, **labels: str) -> float:
    return samples.get(name, {}).get(tuple(sorted(labels.items())), math.nan)


def _decision(cdd: float) -> str:
    """C_dd as the table shows it: FAULT, 0, or ``-`` when the server has none yet."""
    if math.isnan(cdd):
        return "-"
    return "FAULT" if cdd == 1 else "0"


def format_table(samples: Mapping[str, Mapping[Any, float]], assets: list[str]) -> str:
    """The live table: the optimal filter's σ_r², S_d, C_dd, and gear_health's beside it.

    The two detectors the shipped alert pages on: the paper's optimal filter
    (the default detector) and ``gear_health`` (its severity, score / S_d:
    0.75 warns, 1 is C_dd = 1).
    """
    lines = [
        f"{'asset':<12} {'revs':>6} {'phase':<14} {'σ_r²':>10} {'S_d':>10} {'C_dd':>5}"
        f"  {'flagged':>7}  {'gear_health':>11} {'C_dd':>5} {'flagged':>7}"
    ]
    for asset in assets:
        d = {"asset": asset, "detector": "optimal_filter"}
        h = {"asset": asset, "detector": "gear_health"}
        progress = _value(samples, "gearwatch_learning_progress_ratio", **d)
        phase = "monitoring" if progress >= 1 else f"learning {100 * progress:3.0f} %"
        revs = _value(samples, "gearwatch_revolutions_total", asset=asset)
        cdd = _value(samples, "gearwatch_cdd", **d)
        health_cdd = _value(samples, "gearwatch_cdd", **h)
        lines.append(
            f"{asset:<12} {revs:>6.0f} {phase:<14} "
            f"{_value(samples, 'gearwatch_residual_variance', **d):>10.3e} "
            f"{_value(samples, 'gearwatch_threshold', **d):>10.3e} "
            f"{_decision(cdd):>5}  "
            f"{_value(samples, 'gearwatch_revolutions_flagged_total', **d):>7.0f}  "
            f"{_value(samples, 'gearwatch_severity_ratio', **h):>11.2f} "
            f"{_decision(health_cdd):>5} "
            f"{_value(samples, 'gearwatch_revolutions_flagged_total', **h):>7.0f}"
        )
    return "\n".join(lines)


def format_summary(
    samples: Mapping[str, Mapping[Any, float]], assets: tuple[DemoAsset, ...] = ASSETS
) -> str:
    """What the demo showed, per gearbox: days, and flagged revolutions per paging detector.

    Counts come from ``gearwatch_revolutions_flagged_total`` (every
    monitored revolution with C_dd = 1), so a healthy gearbox's stray
    revolutions are counted, not hidden behind a table that shows the last one.
    """
    lines = []
    for a in assets:
        revs = _value(samples, "gearwatch_revolutions_total", asset=a.asset)
        revs = 0.0 if math.isnan(revs) else revs
        monitored = max(0, int(revs) - LEARN_REVOLUTIONS)
        what = "healthy" if a.spall_day is None else f"spall from day {a.spall_day:g}"
        counts = []
        for detector in PAGING_DETECTORS:
            flagged = _value(
                samples, "gearwatch_revolutions_flagged_total", asset=a.asset, detector=detector
            )
            shown = "-" if math.isnan(flagged) else f"{flagged:.0f}"
            counts.append(f"{detector} {shown}")
        lines.append(
            f"{a.asset} ({what}): {revs / REVOLUTIONS_PER_DAY:.1f} simulated days, "
            f"{monitored} revolutions monitored, flagged: {', '.join(counts)}"
        )
    return "\n".join(lines)


def _listen(address: str, what: str, out: Any) -> str:
    chosen, notice = available(address)
    if notice is not None:
        print(f"gearwatch demo: {what}: {notice}", file=out, flush=True)
    return chosen


def run_demo(
    *,
    duration: float | None,
    days_per_second: float,
    grpc_listen: str,
    metrics_listen: str,
    state: Path,
    out: Any = sys.stdout,
) -> int:
    """Run the demo; returns 0, or 1 if an agent failed."""
    grpc_address = _listen(grpc_listen, "gRPC", out)
    metrics_address = _listen(metrics_listen, "metrics", out)
    config = load_server_config(
        None, {"grpc_listen": grpc_address, "metrics_listen": metrics_address, "state": state}
    )
    app = ServerApp(config).start()
    url = f"http://127.0.0.1:{app.metrics_port}/metrics"
    grpc = f"127.0.0.1:{app.grpc_port}"
    hint = "" if grpc == "127.0.0.1:50051" else f" (gearwatch status --server {grpc})"
    print(
        f"gearwatch demo: gRPC at {grpc}{hint}, metrics at {url}, state {state}; Ctrl-C to stop",
        file=out,
        flush=True,
    )
    rate = REVOLUTIONS_PER_DAY * days_per_second
    agents = [_agent(a, f"127.0.0.1:{app.grpc_port}", rate) for a in ASSETS]
    failures: list[str] = []

    def stream(client: StreamClient, source: SimulatorSource) -> None:
        try:
            client.run(source.blocks())
        except TransportError as exc:
            failures.append(f"{client.asset}: {exc}")

    threads = [threading.Thread(target=stream, args=a, daemon=True) for a in agents]
    for t in threads:
        t.start()
    deadline = math.inf if duration is None else time.monotonic() + duration
    live = bool(getattr(out, "isatty", lambda: False)())
    restore = _stop_on_sigterm()
    try:
        while (left := deadline - time.monotonic()) > 0:
            time.sleep(min(1.0, left))
            if live:
                _redraw(url, out)
    except KeyboardInterrupt:
        pass
    finally:
        restore()
        try:
            _finish(url, out, live)
        finally:
            for client, _ in agents:
                client.abort()
            for t in threads:
                t.join(timeout=5)
            app.stop(grace=2.0)
    for failure in failures:
        print(f"gearwatch demo: agent failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


def _stop_on_sigterm() -> Callable[[], None]:
    """Let SIGTERM (``kill``, a service manager) end the demo as Ctrl-C does: with its summary.

    Returns what puts the previous handler back. Off the main thread (the
    demo run from a test's thread) signals cannot be handled: nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous)

    return restore


def _redraw(url: str, out: Any) -> None:
    """The table over the previous one: cursor home, clear to the end (ANSI)."""
    table = format_table(scrape(url), [a.asset for a in ASSETS])
    out.write("\x1b[H\x1b[J")
    print(f"{time.strftime('%H:%M:%S')}\n{table}\n", file=out, flush=True)


def _finish(url: str, out: Any, live: bool) -> None:
    """The last table (unless it is on screen already) and the summary."""
    samples = scrape(url)
    if not live:
        print(format_table(samples, [a.asset for a in ASSETS]), file=out)
    print(f"summary:\n{format_summary(samples)}", file=out, flush=True)

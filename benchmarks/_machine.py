"""What the benchmarks ran on, and how they read another process's CPU time and memory.

Every figure of the benchmark table is a ratio measured in the same run, but a
reader still needs the machine to judge the absolute numbers: the CPU model,
how many cores the run could use, the library versions, and how busy the
machine was (the load average before and after each benchmark, since other
work on a shared machine slows wall-clock figures, though not CPU-time ones).

The server runs in its own process so that its CPU time can be read from
``/proc/<pid>/stat`` (user + system time of all its threads) without counting
the load generator's work.
"""

from __future__ import annotations

import contextlib
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "cpu_model",
    "fsync_milliseconds",
    "load_average",
    "machine_info",
    "pin_to_cpu",
    "pinned",
    "process_cpu_seconds",
    "process_rss_bytes",
    "source_tree",
    "spare_cpus",
]

_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def cpu_model() -> str:
    """The ``model name`` line of ``/proc/cpuinfo`` (the platform's name if there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15 minute load averages (what ``uptime`` prints)."""
    one, five, fifteen = os.getloadavg()
    return round(one, 2), round(five, 2), round(fifteen, 2)


def fsync_milliseconds(folder: Path, samples: int = 30) -> float:
    """Median time of one 4 kB write + fsync in ``folder``: the floor of a durable commit.

    The state store fsyncs its WAL on every commit (``synchronous=FULL``) and
    commits one asset at a time, so this bounds the commits per second the
    whole server can make, whatever its CPU.
    """
    times: list[float] = []
    with tempfile.NamedTemporaryFile(dir=folder) as handle:
        for _ in range(samples):
            handle.write(b"\0" * 4096)
            handle.flush()
            start = time.perf_counter()
            os.fsync(handle.fileno())
            times.append(time.perf_counter() - start)
    times.sort()
    return round(1e3 * times[len(times) // 2], 3)


def source_tree(folder: Path) -> dict[str, Any]:
    """The commit measured and how many files differed from it (a shared tree moves)."""

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", *args], cwd=folder, capture_output=True, text=True, timeout=30, check=False
        )
        return done.stdout.strip() if done.returncode == 0 else ""

    changed = git("status", "--porcelain")
    return {
        "git_head": git("rev-parse", "--short", "HEAD"),
        "changed_files": len(changed.split("\n")) if changed else 0,
    }


def machine_info(state_folder: Path) -> dict[str, Any]:
    """CPU, cores, Python and library versions, load average and disk fsync time."""
    import grpc
    import numpy
    import scipy

    return {
        "cpu_model": cpu_model(),
        "cores_online": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "grpcio": grpc.__version__,
        "platform": platform.platform(),
        "load_average": load_average(),
        "state_disk_fsync_ms": fsync_milliseconds(state_folder),
    }


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds used so far by every thread of process ``pid``."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    # The command name (field 2) may hold spaces; the fields after its ')' are fixed.
    fields = stat.rsplit(")", 1)[1].split()
    utime, stime = int(fields[11]), int(fields[12])
    return (utime + stime) / _CLOCK_TICKS


def process_rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (``VmRSS`` of ``/proc/<pid>/status``)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"process {pid} reports no VmRSS")


def spare_cpus() -> tuple[int | None, int | None]:
    """CPUs for the server and for the load generator: two distinct ones if there are two.

    Returns ``(None, None)`` on a single-CPU machine, where pinning would only
    make the two processes take turns.
    """
    usable = sorted(os.sched_getaffinity(0))
    if len(usable) < 2:
        return None, None
    return usable[0], usable[1]


def pin_to_cpu(cpu: int | None) -> None:
    """Run the calling process (and the threads it starts later) on ``cpu`` only."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


@contextlib.contextmanager
def pinned(cpu: int | None) -> Iterator[None]:
    """Run the block on ``cpu`` only (a "one core" figure), then give back the old CPUs."""
    previous = os.sched_getaffinity(0)
    pin_to_cpu(cpu)
    try:
        yield
    finally:
        os.sched_setaffinity(0, previous)

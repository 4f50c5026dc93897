"""Benchmark: the agent's disk buffer against SQLite in WAL mode, measured in the same run.

Issue 13 asked whether the hand-written segment log (`gearwatch.agent.
disk_buffer`, about 1,000 lines) should give way to SQLite in WAL mode, which
the standard library ships. Both are driven the same way here, interleaved
repeat by repeat so a busy machine slows both, with the same payloads on the
same disk:

* appends per second under each durability policy (``always``: durable at
  every record; ``batch``: durable before each batch of 16 leaves, as the
  agent syncs; ``never``), for a revolution of 1,200 samples (4,825 bytes)
  and one of 65,536 (262 KiB);
* the same while full, dropping the oldest (the state of an agent in a long
  outage);
* opening a full buffer (recovery) and reading it back to send;
* what damage costs: 8 bytes scribbled at random places in the files of a
  closed buffer, then the records each one still returns.

`SqliteBuffer` below is the smallest honest SQLite version: one row per
record with its CRC-32, a byte budget with drop-oldest, WAL with
``synchronous=FULL`` (``OFF`` for ``never``). It lacks gaps, owners and the
rest of the buffer's contract, which a replacement would add.

    python benchmarks/bench_disk_buffer.py [--records N] [--dir DIR]

Point ``--dir`` at the disk the agent uses: a tmpfs fsync costs nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import sqlite3
import statistics
import subprocess
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np

from gearwatch.agent.disk_buffer import DiskBuffer, FsyncPolicy
from gearwatch.agent.record_stores import encode_revolution

__all__ = ["SqliteBuffer", "run"]

BATCH = 16
UNBOUNDED = 1 << 34
FULL_BYTES = 32 << 20

# The agent's rate budget (docs/delivery.md): revolutions per second it must buffer.
BUDGETS = {
    "1000 rpm, 1,200 samples (nominal)": (1000 / 60, 1200),
    "6000 rpm, 1,200 samples (fastest shaft)": (6000 / 60, 1200),
    "1000 rpm, 65,536 samples (longest revolution)": (1000 / 60, 65536),
}


class Buffer(Protocol):
    """What the benchmark drives: both buffers have it."""

    def append(self, payload: bytes) -> int: ...
    def sync(self) -> None: ...
    def read(self, start: int, most: int, max_bytes: int) -> list[tuple[int, bytes]]: ...
    def close(self) -> None: ...


class SqliteBuffer:
    """A minimal SQLite (WAL) record buffer with per-record CRC-32 and drop-oldest.

    Parameters
    ----------
    path : Path
        The database file.
    max_bytes : int
        Bound on the payload bytes held; past it the oldest rows are deleted.
    fsync : FsyncPolicy
        ``always`` commits every record, ``batch`` at `sync`, ``never`` too
        but with ``synchronous=OFF``.
    """

    def __init__(self, path: Path, *, max_bytes: int, fsync: FsyncPolicy) -> None:
        self.fsync = fsync
        self.max_bytes = max_bytes
        self.db = sqlite3.connect(path, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        sync = "OFF" if fsync is FsyncPolicy.NEVER else "FULL"
        self.db.execute(f"PRAGMA synchronous={sync}")
        self.db.execute(
            "CREATE TABLE IF NOT EXISTS record (seq INTEGER PRIMARY KEY, crc INTEGER, data BLOB)"
        )
        self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER)")
        row = self.db.execute("SELECT max(seq), coalesce(sum(length(data)), 0) FROM record")
        last, self.size = row.fetchone()
        self.next = 0 if last is None else last + 1
        self.in_txn = False

    def append(self, payload: bytes) -> int:
        """Insert one row; may delete the oldest first; commit at once under ``always``."""
        if not self.in_txn:
            self.db.execute("BEGIN")
            self.in_txn = True
        while self.size + len(payload) > self.max_bytes:
            self.size -= self._drop_oldest()
        sequence = self.next
        self.db.execute(
            "INSERT INTO record VALUES (?, ?, ?)", (sequence, zlib.crc32(payload), payload)
        )
        self.size += len(payload)
        self.next += 1
        if self.fsync is FsyncPolicy.ALWAYS:
            self.sync()
        return sequence

    def _drop_oldest(self) -> int:
        """Delete the oldest sixteenth of the budget (as the log drops a segment); bytes freed."""
        freed, last = 0, -1
        for seq, size in self.db.execute("SELECT seq, length(data) FROM record ORDER BY seq"):
            freed, last = freed + size, seq
            if freed >= self.max_bytes // 16:
                break
        self.db.execute("DELETE FROM record WHERE seq <= ?", (last,))
        self.db.execute("INSERT OR REPLACE INTO meta VALUES ('gap_last', ?)", (last,))
        return freed

    def make_room(self) -> None:
        """After "database or disk is full": roll back, delete the oldest, checkpoint."""
        if self.db.in_transaction:
            self.db.execute("ROLLBACK")
        self.in_txn = False
        self.db.execute("BEGIN")
        self.size -= self._drop_oldest()
        self.db.execute("COMMIT")
        self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def sync(self) -> None:
        """Commit (and, but under ``never``, make it durable)."""
        if self.in_txn:
            self.db.execute("COMMIT")
            self.in_txn = False

    def read(self, start: int, most: int, max_bytes: int) -> list[tuple[int, bytes]]:
        """Rows from ``start`` whose CRC matches, within ``most`` and ``max_bytes``."""
        out: list[tuple[int, bytes]] = []
        used = 0
        for seq, crc, data in self.db.execute(
            "SELECT seq, crc, data FROM record WHERE seq >= ? ORDER BY seq LIMIT ?", (start, most)
        ):
            used += len(data)
            if out and used > max_bytes:
                break
            if zlib.crc32(data) == crc:
                out.append((seq, data))
        return out

    def close(self) -> None:
        """Commit and close."""
        self.sync()
        self.db.close()


Opener = Callable[[Path, FsyncPolicy, int], Buffer]


def _segment_log(folder: Path, policy: FsyncPolicy, max_bytes: int) -> Buffer:
    return DiskBuffer(folder, max_bytes=max_bytes, fsync=policy)


def _sqlite(folder: Path, policy: FsyncPolicy, max_bytes: int) -> Buffer:
    folder.mkdir(parents=True, exist_ok=True)
    return SqliteBuffer(folder / "buffer.sqlite", max_bytes=max_bytes, fsync=policy)


OPENERS: dict[str, Opener] = {"segment log": _segment_log, "sqlite wal": _sqlite}


def _payload(samples_per_rev: int) -> bytes:
    samples = np.random.default_rng(0).standard_normal(samples_per_rev).astype("<f4")
    return encode_revolution(samples.tobytes(), samples_per_rev, 1_700_000_000_000_000_000, 1000.0)


def _appends(buffer: Buffer, payload: bytes, records: int) -> float:
    """Records per second appending ``records`` and syncing per batch, as the agent does."""
    started = time.perf_counter()
    for i in range(records):
        buffer.append(payload)
        if (i + 1) % BATCH == 0:
            buffer.sync()
    buffer.sync()
    elapsed = time.perf_counter() - started
    buffer.close()
    return records / elapsed


def _rates(root: Path, payload: bytes, records: int, repeats: int) -> dict[str, dict[str, float]]:
    """Median appends/s of each buffer under each policy, the buffers interleaved."""
    rates: dict[str, dict[str, list[float]]] = {name: {} for name in OPENERS}
    for policy in FsyncPolicy:
        count = max(BATCH, records // 10) if policy is FsyncPolicy.ALWAYS else records
        for _ in range(repeats):
            for name, opener in OPENERS.items():
                with tempfile.TemporaryDirectory(dir=root) as folder:
                    buffer = opener(Path(folder) / "b", policy, UNBOUNDED)
                    rate = _appends(buffer, payload, count)
                rates[name].setdefault(policy.value, []).append(rate)
    return {n: {p: statistics.median(v) for p, v in r.items()} for n, r in rates.items()}


def _full_rates(root: Path, payload: bytes, repeats: int) -> dict[str, float]:
    """Appends/s (``batch``) into a buffer already full, each append dropping the oldest."""
    out: dict[str, list[float]] = {name: [] for name in OPENERS}
    count = 3 * FULL_BYTES // len(payload)
    for _ in range(repeats):
        for name, opener in OPENERS.items():
            with tempfile.TemporaryDirectory(dir=root) as folder:
                start = opener(Path(folder) / "b", FsyncPolicy.NEVER, FULL_BYTES)
                _appends(start, payload, 2 * FULL_BYTES // len(payload))  # full already
                buffer = opener(Path(folder) / "b", FsyncPolicy.BATCH, FULL_BYTES)
                out[name].append(_appends(buffer, payload, count))
    return {name: statistics.median(v) for name, v in out.items()}


def _open_and_read(root: Path, payload: bytes, records: int) -> dict[str, tuple[float, float]]:
    """(seconds to open a buffer of ``records``, records/s reading it all back) of each."""
    out = {}
    for name, opener in OPENERS.items():
        with tempfile.TemporaryDirectory(dir=root) as folder:
            _appends(opener(Path(folder) / "b", FsyncPolicy.NEVER, UNBOUNDED), payload, records)
            started = time.perf_counter()
            buffer = opener(Path(folder) / "b", FsyncPolicy.BATCH, UNBOUNDED)
            opened = time.perf_counter() - started
            started = time.perf_counter()
            read = 0
            while read < records:
                batch = buffer.read(read, most=BATCH, max_bytes=1 << 22)
                read = batch[-1][0] + 1
            out[name] = (opened, records / (time.perf_counter() - started))
            buffer.close()
    return out


def _scribble(folder: Path, hits: int, rng: random.Random) -> None:
    """Overwrite 8 bytes at ``hits`` random places of the buffer's data files."""
    files = [p for p in folder.iterdir() if p.suffix in (".seg", ".sqlite")]
    for _ in range(hits):
        path = rng.choice(files)
        data = bytearray(path.read_bytes())
        at = rng.randrange(0, len(data) - 8)
        data[at : at + 8] = rng.randbytes(8)
        path.write_bytes(bytes(data))


def _survivors(opener: Opener, folder: Path, records: int) -> int | str:
    """Intact records a damaged buffer still gives back, or the error that refused them all."""
    try:
        buffer = opener(folder, FsyncPolicy.BATCH, UNBOUNDED)
        kept = 0
        start = 0
        while start < records:
            batch = buffer.read(start, most=BATCH, max_bytes=1 << 22)
            if not batch:
                break
            kept += len(batch)
            start = batch[-1][0] + 1
        buffer.close()
    except (sqlite3.DatabaseError, OSError, ValueError) as exc:
        return f"refused: {exc}"
    return kept


def _damage(root: Path, payload: bytes, records: int, trials: int) -> dict[str, list[int | str]]:
    """Per trial, the records each buffer returns after 4 random 8-byte scribbles."""
    out: dict[str, list[int | str]] = {name: [] for name in OPENERS}
    for trial in range(trials):
        for name, opener in OPENERS.items():
            with tempfile.TemporaryDirectory(dir=root) as folder:
                where = Path(folder) / "b"
                _appends(opener(where, FsyncPolicy.BATCH, UNBOUNDED), payload, records)
                _scribble(where, 4, random.Random(trial))
                out[name].append(_survivors(opener, where, records))
    return out


@contextmanager
def _small_disk(root: Path, size: int) -> Iterator[Path | None]:
    """A tmpfs of ``size`` bytes mounted in ``root`` (None without root or mount)."""
    with tempfile.TemporaryDirectory(dir=root) as folder:
        mounted = os.geteuid() == 0 and (
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", folder],
                capture_output=True,
                check=False,
            ).returncode
            == 0
        )
        try:
            yield Path(folder) if mounted else None
        finally:
            if mounted:
                subprocess.run(["umount", "-l", folder], check=False)


def _append_on_full_disk(buffer: Buffer, payload: bytes, batches: int) -> tuple[int, str]:
    """(batches of 16 appended and synced, of ``batches``; the last error) on a small disk."""
    done, error = 0, ""
    for _ in range(batches):
        try:
            for _ in range(BATCH):
                buffer.append(payload)
            buffer.sync()
            done += 1
        except (OSError, sqlite3.OperationalError) as exc:
            error = str(exc)
            try:  # what a SQLite buffer would do: make room, then go on
                if isinstance(buffer, SqliteBuffer):
                    buffer.make_room()
            except sqlite3.OperationalError as again:
                error = f"{exc}; making room: {again}"
    return done, error


def _full_disk(root: Path, payload: bytes) -> dict[str, object]:
    """Append 125 batches of 16 revolutions (9.6 MB) into a 4 MiB filesystem (issue 13, item 8)."""
    out: dict[str, object] = {}
    for name, opener in OPENERS.items():
        with _small_disk(root, 4 << 20) as disk:
            if disk is None:
                return {"skipped": "needs root and mount for a small tmpfs"}
            try:
                buffer = opener(disk / "b", FsyncPolicy.BATCH, UNBOUNDED)
                appended, error = _append_on_full_disk(buffer, payload, 125)
                buffer.close()
            except (OSError, sqlite3.OperationalError) as exc:
                appended, error = -1, f"closing: {exc}"
            try:
                reopened = opener(disk / "b", FsyncPolicy.BATCH, UNBOUNDED)
                reopened.append(payload)
                reopened.close()
                restart = "restarts and appends"
            except (OSError, sqlite3.OperationalError, ValueError) as exc:
                restart = f"restart fails: {exc}"
            out[name] = {"batches_synced": appended, "last_error": error, "restart": restart}
    return out


def _lines() -> int:
    folder = Path(__file__).resolve().parents[1] / "agent" / "disk_buffer"
    return sum(len(p.read_text().splitlines()) for p in folder.glob("*.py"))


def run(records: int, repeats: int, root: Path) -> dict[str, object]:
    """Measure both buffers and print the figures; returns them."""
    results: dict[str, object] = {
        "dir": str(root),
        "segment_log_lines": _lines(),
        "load_average_before": os.getloadavg(),
    }
    for samples in (1200, 65536):
        payload = _payload(samples)
        count = records if samples == 1200 else max(BATCH * 4, records // 100)
        rates = _rates(root, payload, count, repeats)
        results[f"appends_per_s_{samples}"] = rates
        print(f"appends/s, records of {len(payload):,} bytes ({samples} samples), in {root}:")
        for policy in FsyncPolicy:
            log_rate, sql_rate = (rates[name][policy.value] for name in OPENERS)
            print(
                f"  {policy.value:<6}  segment log {log_rate:>9,.0f}   sqlite wal {sql_rate:>9,.0f}"
                f"   ratio {log_rate / sql_rate:5.1f}"
            )
    payload = _payload(1200)
    full = _full_rates(root, payload, repeats)
    results["full_batch_appends_per_s"] = full
    print(
        f"full ({FULL_BYTES >> 20} MiB, dropping the oldest), batch: segment log "
        f"{full['segment log']:,.0f}/s, sqlite wal {full['sqlite wal']:,.0f}/s"
    )
    opened = _open_and_read(root, payload, records)
    results["open_s_and_read_per_s"] = opened
    for name, (seconds, rate) in opened.items():
        print(f"{name}: open {records} records {seconds:.2f} s, read back {rate:,.0f} records/s")
    damage = _damage(root, payload, 2000, trials=30)
    results["records_left_after_4_scribbles_of_2000"] = damage
    for name, kept in damage.items():
        print(f"{name}: of 2,000 records, after 4 random 8-byte scribbles: {kept}")
    disk_full = _full_disk(root, payload)
    results["full_disk_4_mib_125_batches"] = disk_full
    for name, outcome in disk_full.items():
        print(f"full disk (4 MiB tmpfs, 125 batches of 16), {name}: {outcome}")
    for label, (per_s, samples) in BUDGETS.items():
        print(f"budget {label}: {per_s:,.1f} records/s of {len(_payload(samples)):,} bytes")
    print(f"segment log: {results['segment_log_lines']} lines")
    results["load_average_after"] = os.getloadavg()
    print(f"load average before {results['load_average_before']}, after {os.getloadavg()}")
    return results


def main() -> None:
    """Parse the options, run, and optionally write the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()))
    parser.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = parser.parse_args()
    logging.getLogger("gearwatch.agent.disk_buffer").setLevel(logging.ERROR)  # damage is planned
    results = run(args.records, args.repeats, args.dir)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

"""An exclusive lock on a file that names its holder, for one owner of a folder or state file.

The agent's disk buffer and the server's state file each allow one process at
a time; a second one must be refused at start with a message saying who holds
it, not corrupt the data. ``flock`` does the exclusion (the kernel drops it
when the holder dies, so a crash leaves no stale lock), and the file holds the
holder's pid, host and start time for the message.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["ExclusiveFileLock", "LockHeldError"]


class LockHeldError(Exception):
    """Another process holds the lock; ``holder`` says who, as far as its file tells."""

    def __init__(self, path: Path, holder: str) -> None:
        super().__init__(f"{path} is held by {holder}")
        self.path = path
        self.holder = holder


def _holder_text(text: str) -> str:
    try:
        holder = json.loads(text)
        started = time.strftime("%Y-%m-%d %H:%M:%S %z", time.localtime(float(holder["started"])))
        return f"pid {int(holder['pid'])} on {holder['host']} since {started}"
    except (ValueError, KeyError, TypeError):
        return "another process (it has not written its pid yet)"


class ExclusiveFileLock:
    """``flock(LOCK_EX | LOCK_NB)`` on ``path``, with the holder written inside.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> first, second = ExclusiveFileLock(folder / "lock"), ExclusiveFileLock(folder / "lock")
    >>> first.acquire()
    >>> try:
    ...     second.acquire()
    ... except LockHeldError as exc:
    ...     print(exc.holder.startswith("pid "))
    True
    >>> first.release()
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[str] | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._file is not None

    def acquire(self) -> None:
        """Take the lock; `LockHeldError` if another holds it, `OSError` if the file cannot open."""
        handle = os.fdopen(
            os.open(self.path, os.O_RDWR | os.O_CREAT, 0o640), "r+", encoding="utf-8"
        )
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = handle.read()
            handle.close()
            raise LockHeldError(self.path, _holder_text(holder)) from None
        self._file = handle
        self._write_holder(handle.fileno())

    @staticmethod
    def _write_holder(fd: int, pwrite: Callable[[int, bytes, int], int] = os.pwrite) -> None:
        """Record who holds the lock, best effort: it only feeds the "in use" message.

        Written on the descriptor, unbuffered: a full disk must not keep a
        process from taking a lock it holds (the agent's drop-oldest policy is
        what frees room on a full disk), and a write left in a buffer would
        fail again at every later flush. A failed write leaves the file empty.
        """
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        try:
            os.ftruncate(fd, 0)
            pwrite(fd, json.dumps(holder).encode(), 0)
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)

    def release(self) -> None:
        """Drop the lock (the holder's details are cleared first); idempotent."""
        if self._file is None:
            return
        handle, self._file = self._file, None
        try:
            with contextlib.suppress(OSError):  # the details only feed a message
                os.ftruncate(handle.fileno(), 0)
        finally:
            handle.close()  # closing the file drops the flock

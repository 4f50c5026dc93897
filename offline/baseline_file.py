"""Baseline files on disk: written atomically after a replay, read back by name.

The format is `gearwatch.server.baseline`'s (the server reads it too); this
module adds the file: `write_baseline` never leaves a half-written or mixed
file where the old one was (a temporary file beside it, fsynced, renamed over
it, the folder fsynced), and every error names the file.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from gearwatch.agent.disk_buffer.record_format import fsync_directory
from gearwatch.offline.replay import ReplaySummary
from gearwatch.server.baseline import (
    Baseline,
    BaselineError,
    LearnedOn,
    capture_baseline,
    decode_baseline,
    encode_baseline,
)
from gearwatch.server.plugin_host import PluginHost

__all__ = ["read_baseline", "replay_baseline", "write_baseline"]


def read_baseline(path: Path) -> Baseline:
    """The baseline in ``path``; `BaselineError` naming the file and the problem."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise BaselineError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return decode_baseline(data, str(path))


def write_baseline(path: Path, baseline: Baseline) -> None:
    """Write ``baseline`` to ``path`` atomically: an old file stays until the new one is whole.

    Raises
    ------
    BaselineError
        If it cannot be written (the message names the file); ``path`` is then unchanged.
    """
    data = encode_baseline(baseline)
    folder = path.parent
    tmp = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:  # created like any new file (mode 0666 less the umask), never over another
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise BaselineError(f"{path}: cannot write: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
        fsync_directory(folder)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise BaselineError(f"{path}: cannot write: {exc.strerror or exc}") from None


def replay_baseline(summary: ReplaySummary, host: PluginHost, samples_per_rev: int) -> Baseline:
    """The baseline a finished replay leaves: its pipeline's state, its files as origin.

    A replay that started from a baseline continues it, so the origin is that
    baseline's files followed by this replay's.

    Raises
    ------
    BaselineError
        If the replay has no pipeline yet, or a detector is still learning.
    """
    if summary.pipeline is None:
        raise BaselineError("the replay has not run")
    earlier = () if summary.started_from is None else summary.started_from.learned_on
    read = tuple(LearnedOn(f.file, f.revolutions) for f in summary.files if f.revolutions)
    return capture_baseline(
        summary.pipeline,
        host.registrations(),
        samples_per_rev=samples_per_rev,
        learned_on=(*earlier, *read),
    )

"""The results board: the latest per-asset results, written by stream threads, read at scrape time.

Stream threads put a block's outcome here (`ResultsBoard.record`), the
admission its stream state (`reserve`, `connected`, `refused`), and the
collector of `gearwatch.server.metrics` reads it at every scrape. Each asset's
exposition lines are rendered outside the lock when it changes, at most once
per `RENDER_INTERVAL_SECONDS` (a scrape renders the few changed since), so a
scrape mostly joins them (`gearwatch.server.metrics_text`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

from prometheus_client.metrics_core import Metric

from gearwatch.server.frames import CHANNEL_SEPARATOR, split_channel_key
from gearwatch.server.metrics_families import AssetFamilies, asset_headers
from gearwatch.server.metrics_text import FamilyLines, compose, family_lines
from gearwatch.server.metrics_values import (
    AssetValues,
    DetectorValues,
    apply_latest,
    bin_report,
    copy_asset,
    float_or_nan,
    latest_row,
    take_bins,
)
from gearwatch.server.pipeline import BinnedSlot, DetectorSlot, Scored
from gearwatch.server.stream_admission import StreamRefusal

__all__ = ["RENDER_INTERVAL_SECONDS", "ResultsBoard", "ServerValues", "add_retired"]

RENDER_INTERVAL_SECONDS = 0.25
"""Least time between two renders of one asset's lines by its stream (`ResultsBoard.record`).

Rendering an asset's ≈ 30 series costs ≈ 150 µs, as much as the rest of the
server's work on a 16-revolution batch, and a saturated stream commits
hundreds of batches a second: rendered on each, the lines were the board's
largest cost, and no scrape (every 5 s at most) reads more than the last.
A stream sending every 0.5 s (8 revolutions at 1000 rpm, the agent's
default bound) is rendered on every batch as before; a faster one four times
a second. A scrape renders what changed since (`ResultsBoard.text`): at most
the assets that committed within the last 0.25 s, so the scrape's own
rendering is bounded by a quarter second's batches, not by the fleet.
"""


@dataclass(frozen=True)
class ServerValues:
    """The board's server-wide values for one scrape."""

    assets: int
    """Assets shown (served, not merely reserved)."""
    agents: int
    """Agent streams open."""
    refused: Mapping[StreamRefusal, int]
    """Refused streams by reason, every reason present."""


def add_retired(families: AssetFamilies, key: str, revolutions: int) -> None:
    """A retired key's one sample (`ResultsBoard.retire`): its life revolutions."""
    name, channel = split_channel_key(key)
    labels = {"asset": name, **({"channel": channel} if channel else {})}
    families.revolutions.add_sample("gearwatch_revolutions_total", labels, revolutions)


def _retired_families(key: str, revolutions: int) -> list[Metric]:
    families = AssetFamilies()
    add_retired(families, key, revolutions)
    return families.all()


class ResultsBoard:
    """The latest per-asset results, written by stream threads, read at scrape time.

    Every method takes one lock for a few dictionary updates, so stream
    threads do not wait on each other or on a scrape for long; a scrape copies
    the board under the lock and builds the exposition outside it.
    """

    def __init__(self, *, clock: Callable[[], float] | None = None) -> None:
        self._lock = threading.Lock()
        self._clock = clock or time.monotonic
        self._rendered_at: dict[str, float] = {}
        """When each asset's lines were last rendered by `record` or `heard` (``clock``)."""
        self._assets: dict[str, AssetValues] = {}
        self._agents = 0
        self._refused = dict.fromkeys(StreamRefusal, 0)
        self._lines: dict[str, tuple[int, FamilyLines]] = {}
        """Each asset's exposition lines and the version they were rendered from."""
        self._retired: dict[str, int] = {}
        """Keys no longer served here, with the life revolutions they stay exported at."""
        self._retired_lines: dict[str, FamilyLines] = {}

    def ensure_asset(
        self,
        asset: str,
        detectors: Sequence[str],
        revolutions: int = 0,
        last_timestamp: float | None = None,
        bins: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        """Put ``asset`` on the board with its detectors, so its series exist from the start.

        Detector values already on the board are kept; detectors not in
        ``detectors`` are removed (the pipeline changed). ``revolutions`` is the
        persisted life total and ``last_timestamp`` the stored time of the last
        revolution, if known. ``bins`` gives a binned detector's bin labels
        (`AssetPipeline.bin_labels`), so its per-bin series exist from the start too.
        """
        with self._lock:
            self._unretire(asset)
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            entry.served = True
            entry.revolutions = revolutions
            if last_timestamp is not None:
                entry.last_timestamp = last_timestamp
            entry.detectors = {
                name: entry.detectors.get(name) or DetectorValues() for name in detectors
            }
            for name, labels in (bins or {}).items():
                if name in entry.detectors:
                    entry.detectors[name].ensure_bins(labels)

    def record(
        self,
        asset: str,
        scored: Sequence[Scored],
        slots: Sequence[DetectorSlot],
        revolutions: int,
        last_timestamp: float,
    ) -> None:
        """Take in the outcome of one block of revolutions.

        Parameters
        ----------
        asset : str
            The asset id.
        scored : sequence of Scored
            What `AssetPipeline.process` returned for the block; each
            detector's last row becomes its gauges, its monitoring rows with
            C_dd = 1 are added to its flagged counter.
        slots : sequence of DetectorSlot
            The pipeline's slots: learning progress and error count.
        revolutions : int
            The asset's life total after the block.
        last_timestamp : float
            Unix time of the block's last revolution.
        """
        latest = [(s.detector, latest_row(s)) for s in scored]
        progress = [(s.name, s.learning_progress, s.errors) for s in slots]
        bins = [bin_report(s) for s in slots if isinstance(s, BinnedSlot)]
        with self._lock:
            self._unretire(asset)
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            entry.served = True
            entry.hidden = False  # a committed block: the asset exists
            entry.revolutions = revolutions
            entry.last_timestamp = last_timestamp
            for name, value in latest:
                if value is not None:
                    apply_latest(entry.detectors.setdefault(name, DetectorValues()), value)
            for name, ratio, errors in progress:
                values = entry.detectors.setdefault(name, DetectorValues())
                values.learning_progress = ratio
                values.errors = errors
            for report in bins:
                take_bins(entry.detectors.setdefault(report.name, DetectorValues()), report)
        self._render_soon(asset)

    def heard(self, asset: str, last_timestamp: float) -> None:
        """A channel's block of ``asset`` ended at ``last_timestamp``: the asset's own last time.

        ``gearwatch_last_revolution_timestamp_seconds`` (what the agent-silent
        alert watches) is the asset's, whichever channel sent last.
        """
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            if entry.last_timestamp is not None and entry.last_timestamp >= last_timestamp:
                return
            entry.version += 1
            entry.served = True
            entry.hidden = False
            entry.last_timestamp = last_timestamp
        self._render_soon(asset)

    def restore(
        self,
        asset: str,
        latest: Mapping[str, Mapping[str, float | None]],
        slots: Sequence[DetectorSlot],
    ) -> None:
        """Put back the last values stored with an asset's state, after a restart.

        ``latest`` maps a detector to its last ``cdd``, ``score``, ``threshold``,
        ``residual_variance`` and ``severity`` (None or absent when it has none),
        so S_d and C_dd are exposed again before the first new frame arrives.
        Counters are untouched.
        """
        bins = {s.name: bin_report(s) for s in slots if isinstance(s, BinnedSlot)}
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            for slot in slots:
                values = entry.detectors.setdefault(slot.name, DetectorValues())
                values.learning_progress = slot.learning_progress
                if slot.name in bins:
                    take_bins(values, replace(bins[slot.name], routed={}))
                last = latest.get(slot.name)
                if last is None:
                    continue
                values.cdd = int(last.get("cdd") or 0)
                values.score = float_or_nan(last.get("score"))
                values.threshold = float_or_nan(last.get("threshold"))
                residual = last.get("residual_variance")
                values.residual_variance = None if residual is None else float(residual)
                values.severity = float_or_nan(last.get("severity"))

    def reject(self, asset: str, reason: str) -> None:
        """Count one rejected frame of ``asset`` (served or not) for ``reason``."""
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            entry.rejected[reason] = entry.rejected.get(reason, 0) + 1

    def drop(self, asset: str, reason: str, frames: int = 1) -> None:
        """Count ``frames`` frames of ``asset`` lost before reaching the server (a gap)."""
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            entry.hidden = False  # a committed gap: the asset exists
            entry.dropped[reason] = entry.dropped.get(reason, 0) + frames

    def sensor_faults(self, asset: str, counts: Mapping[str, int]) -> None:
        """Add one block's revolutions kept from the detectors, per fault kind."""
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            faults = entry.sensor_faults
            for kind, count in counts.items():
                faults[kind] = faults.get(kind, 0) + count

    def remove_asset(self, asset: str) -> None:
        """Take ``asset`` off the board: its series disappear from the next scrape."""
        with self._lock:
            self._unretire(asset)
            self._assets.pop(asset, None)
            self._lines.pop(asset, None)
            self._rendered_at.pop(asset, None)

    def retire(self, asset: str) -> None:
        """Take ``asset`` off the board but for its life revolutions, exported flat from now on.

        For a replica that no longer serves the asset (its stream ended, or
        another replica took it over, on a shared store): nothing of it may
        look current here (no last-revolution time, no S_d or C_dd, no
        connection), while ``gearwatch_revolutions_total`` stays at its last
        value, so the fleet's rules, which sum its increase over replicas,
        still see an asset that no replica hears as silent (a flat counter
        adds nothing to the owner's). A hidden asset (reserved, never
        committed) leaves nothing. `ensure_asset` or `record` bring it back.
        """
        with self._lock:
            entry = self._assets.pop(asset, None)
            self._lines.pop(asset, None)
            self._rendered_at.pop(asset, None)
            if entry is None or entry.hidden or not entry.served:
                return
            self._retired[asset] = entry.revolutions
            self._retired_lines[asset] = family_lines(_retired_families(asset, entry.revolutions))

    def retired(self) -> dict[str, int]:
        """The retired keys and the revolutions each is exported at (`retire`)."""
        with self._lock:
            return dict(self._retired)

    def _unretire(self, asset: str) -> None:
        """``asset`` is back on the board (called under the lock)."""
        if self._retired.pop(asset, None) is not None:
            self._retired_lines.pop(asset, None)

    def reserve(self, asset: str) -> None:
        """Keep ``asset`` out of the exposition until it commits a block or gap (`record`, `drop`).

        A Hello for an asset that does not exist yet reserves it
        (`gearwatch.server.stream_admission`); whatever the sink puts on the
        board for it meanwhile stays hidden, so a Hello alone shows nothing.
        """
        with self._lock:
            if asset not in self._assets:
                self._assets[asset] = AssetValues(hidden=True)

    def release(self, asset: str) -> None:
        """Forget ``asset`` if it is still hidden (its stream ended having committed nothing)."""
        with self._lock:
            entry = self._assets.get(asset)
            if entry is not None and entry.hidden:
                del self._assets[asset]
                self._lines.pop(asset, None)
                self._rendered_at.pop(asset, None)

    def connected(self, asset: str, connected: bool) -> None:
        """Whether ``asset`` has a live stream (``gearwatch_asset_connected``)."""
        with self._lock:
            entry = self._assets.setdefault(asset, AssetValues())
            entry.version += 1
            entry.connected = connected

    def refused(self, reason: StreamRefusal, count: int = 1) -> None:
        """Count ``count`` refused streams (or Hello assets) for ``reason``."""
        with self._lock:
            self._refused[reason] += count

    def agents(self, delta: int) -> None:
        """Change the count of connected agents by ``delta`` (+1 on connect, -1 on close)."""
        with self._lock:
            self._agents += delta

    def server_values(self) -> ServerValues:
        """The server-wide values: assets shown, agents connected, refusals by reason."""
        with self._lock:
            served = sum(
                1
                for key, e in self._assets.items()
                if e.served and not e.hidden and CHANNEL_SEPARATOR not in key
            )
            return ServerValues(served, self._agents, dict(self._refused))

    def _snapshot(self) -> tuple[dict[str, AssetValues], ServerValues]:
        """A deep copy of the board and its server-wide values, for one scrape."""
        with self._lock:
            assets = {name: copy_asset(e) for name, e in self._assets.items()}
        return assets, self.server_values()

    def _render_soon(self, asset: str) -> None:
        """Render ``asset``'s lines unless its stream rendered them within the interval.

        Skipped, they are rendered by the next change after the interval or
        by the next scrape, whichever comes first: a scrape always shows the
        asset's latest values (`text` renders every asset whose lines are
        older than its values).
        """
        now = self._clock()
        with self._lock:
            last = self._rendered_at.get(asset)
            if last is not None and now - last < RENDER_INTERVAL_SECONDS:
                return
            self._rendered_at[asset] = now
        self._render(asset)

    def _render(self, asset: str) -> None:
        """Render ``asset``'s exposition lines from a copy (outside the lock) and keep them."""
        with self._lock:
            entry = self._assets.get(asset)
            if entry is None:
                return
            values = copy_asset(entry)
        families = AssetFamilies()
        families.add_asset(asset, values)
        lines = family_lines(families.all())
        with self._lock:
            kept = self._lines.get(asset)
            if asset in self._assets and (kept is None or kept[0] < values.version):
                self._lines[asset] = (values.version, lines)

    def text(self, names: frozenset[str] | None = None) -> tuple[str, ServerValues]:
        """The exposition of every asset's families (of ``names``), and the server-wide values.

        Lines are rendered when an asset changes (`record`); the few assets
        changed otherwise since (a rejection, a restore) are rendered here.
        """
        with self._lock:
            stale = [
                name
                for name, e in self._assets.items()
                if self._lines.get(name, (-1, None))[0] != e.version
            ]
        for name in stale:
            self._render(name)
        with self._lock:
            kept = {
                a: self._lines[a][1]
                for a, e in self._assets.items()
                if a in self._lines and (e.served or a not in self._retired)
            }
            kept.update((a, lines) for a, lines in self._retired_lines.items() if a not in kept)
            lines = [kept[a] for a in sorted(kept)]
        return compose(asset_headers(), lines, names), self.server_values()

"""The per-asset resource budget, and the longest revolution it lets an asset take.

What an asset costs the server grows with its revolution length: its
detectors hold the learning revolutions, windows of past revolutions and
spectra of that length, and the store writes them. The wire allows up to
1,048,576 samples a revolution (`gearwatch.common.wire.MAX_SAMPLES_PER_REV`);
at that length one asset of the default pipeline took 2.7 GB of memory and
wrote ≈ 600 MB of state. So the limit an asset meets is derived from a stated
budget per asset (`AssetBudget`: memory its pipeline keeps, bytes of its
stored record), not from the wire.

*How the length follows from the budget.* `measure_footprint` runs the
asset's configured pipeline on synthetic revolutions of two short lengths
through its learning, up to the revolution before learning ends (no detector
fits or scores anything for the probe), and measures after every block the
memory its detectors keep (every array and object reachable from them) and
the bytes of its encoded record: a learning buffer is full then, and that is
the peak of every built-in detector. Both grow linearly with the revolution
length, so two lengths give each a slope and an intercept (`Footprint`), and
`Footprint.max_samples_per_rev` is the longest revolution whose peak over
learning fits both budgets. It runs once per pipeline configuration, when
its first new asset sends its first frames (tens of milliseconds for the
default pipeline), never at start.

A learning longer than `PROBE_LEARN_MAX` revolutions is measured on that
many and extrapolated at the rate measured over the last of them (a buffer
that grows by each learned revolution); detectors that summarise are
over-estimated, never under-estimated.
"""

from __future__ import annotations

import gc
import logging
import math
import sys
import types
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from gearwatch.common.wire import MAX_SAMPLES_PER_REV, MIN_SAMPLES_PER_REV
from gearwatch.server.frames import DEFAULT_MAX_CHANNELS
from gearwatch.server.pipeline import AssetPipeline
from gearwatch.server.pipeline_config import PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.record_codec import encode_record
from gearwatch.server.state import capture, identify_pipeline

__all__ = [
    "DEFAULT_MEMORY_BYTES",
    "DEFAULT_STATE_BYTES",
    "FALLBACK_SAMPLES_PER_REV",
    "PROBE_LEARN_MAX",
    "PROBE_LENGTHS",
    "AssetBudget",
    "Footprint",
    "measure_footprint",
]

log = logging.getLogger(__name__)

DEFAULT_MEMORY_BYTES = 64 * 1024 * 1024
"""Memory an asset's pipeline may keep between batches: 64 MiB."""

DEFAULT_STATE_BYTES = 16 * 1024 * 1024
"""Bytes of an asset's stored record: 16 MiB, the largest a restart reads back for it.

It binds first in the default pipeline (≈ 390 bytes of record per sample of
a revolution while learning, against ≈ 560 kept in memory): ≈ 43,000 samples
a revolution, 1.7 s of a 25.6 kHz signal (a 35 rpm shaft).
"""

FALLBACK_SAMPLES_PER_REV = 16_384
"""The longest revolution allowed when the probe fails (a detector raised or overran on it).

Logged with the remedy: set ``asset_budget.max_samples_per_rev``.
"""

PROBE_LENGTHS = (256, 1024)
"""The revolution lengths the footprint is measured at."""

PROBE_LEARN_MAX = 128
"""Learning revolutions the probe runs at most; a longer learning is extrapolated."""

_BLOCK = 16


@dataclass(frozen=True)
class AssetBudget:
    """What one asset may cost the server (the ``asset_budget`` section of the config).

    Attributes
    ----------
    memory_bytes : int
        Memory its pipeline may keep between batches (learning buffers,
        windows, spectra, models).
    state_bytes : int
        Bytes of its encoded state record (what the store holds and a
        restart reads back).
    max_samples_per_rev : int or None
        A revolution length to allow instead of the derived one (None:
        derive it). Never above the wire's 1,048,576.
    max_channels : int
        Vibration channels the asset may have (`gearwatch.v1.Frame.channel`).
        Each channel is a pipeline of its own held to the three limits above,
        so an asset may cost ``max_channels`` times them; the default 16 is
        derived from the scrape budget (`gearwatch.server.frames.DEFAULT_MAX_CHANNELS`).
    """

    memory_bytes: int = DEFAULT_MEMORY_BYTES
    state_bytes: int = DEFAULT_STATE_BYTES
    max_samples_per_rev: int | None = None
    max_channels: int = DEFAULT_MAX_CHANNELS


@dataclass(frozen=True)
class Footprint:
    """An asset's peak cost as a linear function of its revolution length ``n``.

    ``memory_fixed + memory_per_sample * n`` bytes kept, ``state_fixed +
    state_per_sample * n`` bytes of record.
    """

    memory_fixed: float
    memory_per_sample: float
    state_fixed: float
    state_per_sample: float

    def memory_bytes(self, samples_per_rev: int) -> float:
        """Peak memory kept at ``samples_per_rev``."""
        return self.memory_fixed + self.memory_per_sample * samples_per_rev

    def state_bytes(self, samples_per_rev: int) -> float:
        """Peak record bytes at ``samples_per_rev``."""
        return self.state_fixed + self.state_per_sample * samples_per_rev

    def max_samples_per_rev(self, budget: AssetBudget) -> int:
        """The longest revolution within ``budget`` (its explicit length, if it sets one)."""
        if budget.max_samples_per_rev is not None:
            return min(budget.max_samples_per_rev, MAX_SAMPLES_PER_REV)
        longest = MAX_SAMPLES_PER_REV
        for room, fixed, slope in (
            (budget.memory_bytes, self.memory_fixed, self.memory_per_sample),
            (budget.state_bytes, self.state_fixed, self.state_per_sample),
        ):
            if fixed + slope * longest <= room:
                continue  # (the quotient of a tiny slope would overflow)
            # over the budget: with no slope no length fits, and the shortest is given
            longest = math.floor((room - fixed) / slope) if slope > 0 else MIN_SAMPLES_PER_REV
        return max(longest, MIN_SAMPLES_PER_REV)


def measure_footprint(config: PipelineConfig, host: PluginHost) -> Footprint:
    """The `Footprint` of ``config``'s pipeline, measured at `PROBE_LENGTHS`."""
    (n1, m1, s1), (n2, m2, s2) = (_peak(config, host, n) for n in PROBE_LENGTHS)
    memory_slope = max(0.0, (m2 - m1) / (n2 - n1))
    state_slope = max(0.0, (s2 - s1) / (n2 - n1))
    return Footprint(
        memory_fixed=max(0.0, m1 - memory_slope * n1),
        memory_per_sample=memory_slope,
        state_fixed=max(0.0, s1 - state_slope * n1),
        state_per_sample=state_slope,
    )


def _peak(config: PipelineConfig, host: PluginHost, length: int) -> tuple[int, float, float]:
    """Peak kept memory and record bytes of ``config`` at ``length`` over learning and after."""
    learn = config.learn_revolutions
    probed = replace(config, learn_revolutions=min(learn, PROBE_LEARN_MAX))
    pipeline = AssetPipeline("(budget probe)", probed, host)
    identities = identify_pipeline(pipeline, host.registrations())
    rng = np.random.default_rng(length)
    phase = np.arange(length) / length
    shape = np.sin(2 * np.pi * 23 * phase) + 0.3 * np.sin(2 * np.pi * 46 * phase)
    samples: list[tuple[int, int, int]] = []
    for done in range(0, probed.learn_revolutions - 1, _BLOCK):
        rows = min(_BLOCK, probed.learn_revolutions - 1 - done)
        block = shape + 0.1 * rng.standard_normal((rows, length))
        pipeline.process(block.astype(np.float32).astype(np.float64))
        record = encode_record(
            capture(pipeline, identities, latest={}, samples_per_rev=length, last_timestamp=0.0)
        )
        stored = len(record.text) + sum(len(body) for body, _ in record.parts.values())
        samples.append((done + rows, kept_bytes(pipeline), stored))
    if not samples:  # learning of one revolution: nothing is held before it ends
        return length, 0.0, 0.0
    memory = _extrapolated([(d, m) for d, m, _ in samples], probed.learn_revolutions, learn)
    state = _extrapolated([(d, s) for d, _, s in samples], probed.learn_revolutions, learn)
    return length, memory, state


def _extrapolated(points: list[tuple[int, int]], probed: int, learn: int) -> float:
    """The peak of ``points`` (revolutions, bytes), grown to a learning of ``learn``."""
    peak = float(max(b for _, b in points))
    if learn <= probed:
        return peak
    during = points
    if len(during) < 2:
        return peak
    (d0, b0), (d1, b1) = during[-2], during[-1]
    rate = max(0.0, (b1 - b0) / max(1, d1 - d0))
    return peak + rate * (learn - points[-1][0])


def kept_bytes(pipeline: AssetPipeline) -> int:
    """Bytes of every array and object reachable from the pipeline's slots and checks.

    Modules, classes and functions are not followed (they are shared by
    every asset); an array counts its own buffer once.
    """
    roots: list[Any] = [*pipeline.slots, pipeline.faults, pipeline.last_faults]
    return _walk(r for r in roots if r is not None)


_SHARED = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType, types.MethodType)


def _walk(roots: Iterable[Any]) -> int:
    seen: set[int] = set()
    todo = list(roots)
    total = 0
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, _SHARED):
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            total += obj.nbytes if obj.base is None else 0
            if obj.base is not None:
                todo.append(obj.base)
            continue
        total += sys.getsizeof(obj)
        todo.extend(gc.get_referents(obj))
    return total

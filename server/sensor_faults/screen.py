"""Sensor faults: revolutions that tell about the sensor chain, not about the gears.

A clipped, frozen or mis-clocked revolution is not a sample of the machine's
vibration, and the detectors must not learn a baseline on it nor raise C_dd
because of it. `SensorFaultCheck` runs on every block of revolutions before the
detectors (`gearwatch.server.pipeline.AssetPipeline` applies it, so the live
server and the offline replay both do) and gives each revolution at most one
`SensorFault`, in this order of precedence:

``flat_line``
    The revolution is constant (peak-to-peak range at most ``tolerance`` times
    its largest magnitude: a dead channel, an unplugged sensor read as zeros),
    or holds a run of at least ``max(flat_min_run, flat_run_fraction · p)``
    identical consecutive samples away from its extremes (an ADC or a driver
    that repeats its last value). On the simulated bench read through a
    converter of 1024 steps over the revolution, the longest run of equal
    samples in 600 revolutions is 3; 5 % of a revolution (60 samples at
    p = 1200, 18° of shaft) is far from chance, and short enough to catch a
    dropout of a few milliseconds.
``clipping``
    At least ``max(clip_min_samples, clip_fraction · p)`` samples sit on the
    revolution's maximum or minimum (within ``tolerance`` of its range),
    beyond the one sample each extreme always has. A converter or amplifier in
    saturation pins samples on the rail, while an unclipped signal reaches its
    extreme about once: a gear signal has ``z`` near-equal mesh peaks per
    revolution, which is why the band is 1e-6 of the range and not 1 %
    (float32 holds 24 bits, so 1e-6 absorbs the rounding of a scaled value,
    yet is finer than one code of a 16-bit converter, 1.5e-5 of its range, so
    distinct codes never merge). The simulated bench never has more than 2
    such samples; 1 % of the revolution (12 samples at p = 1200, 3.6° of
    shaft) is the share at which the cut-off peaks (the impacts a tooth fault
    makes) bias kurtosis and residual variance; at least 3 samples, because
    with few samples per revolution 1 % is one or two.

Both exact-value tests other than "constant" need a finely resolved
revolution: one spanning at least ``min_levels`` (1024, 10 bits) steps of its
converter, the step being the smallest gap between two of its distinct
values. On a coarser one (a quiet machine on a wide-range sensor: a signal
of a few dozen codes) the ``z`` mesh peaks land on the same code and the top
of a slow peak stays on one code for many samples, so ties are structural,
not faults: there only the constant-revolution test applies. (Without this
guard a gear signal peaking at 26 codes had 30 % of its revolutions called
clipped.)

``missed_pulse``
    The revolution's angular lag stepped by a whole sample and the next
    revolutions kept it (flagged one or two revolutions after the slip), measured
    against a synchronous average that follows a slowly growing fault
    (`gearwatch.server.sensor_faults.encoder_slip` explains the method and its
    limits); evaluated only on revolutions that passed the two checks above, and
    only once the learning period has calibrated it.

Limits: the exact-value checks see clipping and freezing in *angular* samples,
as an encoder-triggered converter produces them. A time-sampled signal
resampled to angle (``gearwatch replay`` of a time recording) has its plateaus
smoothed by the band-limited interpolator, which then hides clipping from
them. A sensor that is disconnected but still outputs amplifier noise is not
flat and is not caught.

Flagged revolutions are neither learned nor scored by any detector: they
cannot shift a baseline nor raise C_dd, and they do not reach a detector's
window either. They still count as revolutions of the asset. A flagged
revolution is not evidence of a healthy machine: alert on
``gearwatch_sensor_faults_total``, because a fault violent enough to saturate
the sensor would otherwise hide behind the check.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, StateError
from gearwatch.server.sensor_faults.encoder_slip import EncoderSlipTracker

__all__ = [
    "DEFAULT_SENSOR_FAULTS",
    "FaultReport",
    "Screened",
    "SensorFault",
    "SensorFaultCheck",
    "SensorFaultConfig",
    "parse_sensor_faults",
    "static_faults",
]

_STATE_VERSION = 1


class SensorFault(enum.StrEnum):
    """What is wrong with a revolution's sensor chain; the value is the ``kind`` metric label."""

    FLAT_LINE = "flat_line"
    CLIPPING = "clipping"
    MISSED_PULSE = "missed_pulse"

    @property
    def code(self) -> int:
        """The kind's code in `FaultReport.codes` (0 means no fault)."""
        return _CODES[self]


_CODES = {kind: i for i, kind in enumerate(SensorFault, start=1)}
_KINDS = {i: kind for kind, i in _CODES.items()}


@dataclass(frozen=True)
class SensorFaultConfig:
    """Thresholds of the sensor-fault checks (see the module docstring for the reasons).

    Parameters
    ----------
    clip_fraction : float
        Share of a revolution's samples pinned at an extreme that makes it clipped.
    clip_min_samples : int
        Fewest pinned samples that make a revolution clipped, whatever its length.
    flat_run_fraction : float
        Length of a run of identical samples, as a share of the revolution,
        that makes it a flat line.
    flat_min_run : int
        Shortest run of identical samples that makes a flat line.
    tolerance : float
        Relative band of "the same value": of the range for the extremes, of
        the largest magnitude for a constant revolution.
    min_levels : int
        Fewest converter steps a revolution must span for its clipping and
        identical-run checks (a constant revolution is flat at any resolution).
    missed_pulse : bool
        Whether to look for encoder slips at all.
    encoder_clocked : bool
        Whether the revolutions are sampled by an encoder (one sample per
        pulse). False for revolutions resampled from time samples (a tacho,
        the nominal speed: ``gearwatch replay --fs --rpm``, the soundcard and
        stdin sources with ``fs``): no pulse can be missed there, so the
        missed-pulse check never flags and never warns, and stays off with
        its reason recorded (so a baseline learnt so still fits a server).
    pulse_window : int
        Samples searched either side of the current lag (keep it below half a
        tooth pitch, ``p / (2 z)``).
    pulse_max_noise : float
        Largest calibrated RMS lag noise, in samples, at which the slip check stays on.
    pulse_min_calibration : int
        Fewest revolutions (half the learning period) to calibrate the slip check on.
    """

    clip_fraction: float = 0.01
    clip_min_samples: int = 3
    flat_run_fraction: float = 0.05
    flat_min_run: int = 8
    tolerance: float = 1e-6
    min_levels: int = 1024
    missed_pulse: bool = True
    encoder_clocked: bool = True
    pulse_window: int = 3
    pulse_max_noise: float = 0.1
    pulse_min_calibration: int = 10

    def __post_init__(self) -> None:
        for name in ("clip_fraction", "flat_run_fraction"):
            _check_number(name, getattr(self, name), high=1.0)
        _check_number("tolerance", self.tolerance, high=0.01)
        _check_number("pulse_max_noise", self.pulse_max_noise, high=0.5)
        for name in (
            "clip_min_samples",
            "flat_min_run",
            "min_levels",
            "pulse_window",
            "pulse_min_calibration",
        ):
            _check_int(name, getattr(self, name))
        for name in ("missed_pulse", "encoder_clocked"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    def clip_samples(self, samples_per_rev: int) -> int:
        """Pinned samples that make a revolution of ``samples_per_rev`` clipped."""
        return max(self.clip_min_samples, math.ceil(self.clip_fraction * samples_per_rev))

    def flat_run(self, samples_per_rev: int) -> int:
        """Identical consecutive samples that make a revolution of ``samples_per_rev`` flat."""
        return max(self.flat_min_run, math.ceil(self.flat_run_fraction * samples_per_rev))


def _check_number(name: str, value: Any, *, high: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not 0 < value <= high
        or not math.isfinite(value)
    ):
        raise ValueError(f"{name}: expected a number above 0 and at most {high:g}, got {value!r}")


def _check_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1_000_000:
        raise ValueError(f"{name}: expected an integer from 1 to 1000000, got {value!r}")


DEFAULT_SENSOR_FAULTS = SensorFaultConfig()
"""The checks every pipeline runs unless its configuration says ``sensor_faults: false``."""


def parse_sensor_faults(data: Any) -> SensorFaultConfig | None:
    """Read a pipeline's ``sensor_faults``: ``false`` (off), null or ``true`` (defaults), a mapping.

    Raises
    ------
    ValueError
        Naming the key and what was expected; the caller adds the file and section.

    Examples
    --------
    >>> parse_sensor_faults({"clip_fraction": 0.02}).clip_fraction
    0.02
    >>> parse_sensor_faults(False) is None
    True
    """
    if data is False:
        return None
    if data is None or data is True:
        return DEFAULT_SENSOR_FAULTS
    if not isinstance(data, Mapping):
        raise ValueError(f"expected false, true or a mapping, got {data!r}")
    known = {f.name for f in fields(SensorFaultConfig)}
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        raise ValueError(f"unknown keys {unknown} (expected {', '.join(sorted(known))})")
    return SensorFaultConfig(**{str(k): v for k, v in data.items()})


@dataclass(frozen=True)
class FaultReport:
    """The sensor faults of one block: a code per revolution (0: none; `SensorFault.code`).

    ``first`` is the life revolution of the block's first row, as in
    `gearwatch.server.pipeline.Scored`.
    """

    first: int
    codes: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.codes.shape[0])

    @property
    def mask(self) -> NDArray[np.bool_]:
        """True for revolutions with a sensor fault."""
        return np.asarray(self.codes != 0, dtype=np.bool_)

    @property
    def faulty(self) -> int:
        """Revolutions with a sensor fault."""
        return int(np.count_nonzero(self.codes))

    def reason(self, row: int) -> SensorFault | None:
        """The fault of the block's row ``row``, None if it has none."""
        return _KINDS.get(int(self.codes[row]))

    def counts(self) -> dict[str, int]:
        """Revolutions per fault kind, every kind present (0 when none)."""
        found = np.bincount(self.codes, minlength=len(_CODES) + 1)
        return {kind.value: int(found[code]) for kind, code in _CODES.items()}


@dataclass(frozen=True)
class Screened:
    """A block with its faulty revolutions taken out, and where the remaining rows came from.

    ``index`` is the life revolution of each row of ``block``, None when no
    row was taken out (then they are consecutive from ``report.first``).
    """

    block: Block
    index: NDArray[np.int64] | None
    report: FaultReport


def static_faults(block: Block, config: SensorFaultConfig) -> NDArray[np.uint8]:
    """Flat-line and clipping codes of each row, from the row alone (no learned state).

    Examples
    --------
    >>> import numpy as np
    >>> tone = np.sin(np.arange(4000.0) / 7)
    >>> rows = np.vstack([tone, np.zeros(4000), np.clip(3 * tone, -1, 1)])
    >>> static_faults(rows, SensorFaultConfig()).tolist()
    [0, 1, 2]
    """
    p = block.shape[1]
    high, low = block.max(axis=1), block.min(axis=1)
    span = high - low
    constant = span <= config.tolerance * np.maximum(np.abs(high), np.abs(low))
    band = (config.tolerance * span)[:, None]
    at_high = block >= high[:, None] - band
    at_low = block <= low[:, None] + band
    pinned = np.count_nonzero(at_high, axis=1) + np.count_nonzero(at_low, axis=1) - 2
    long_run = _has_long_run(block, at_high | at_low, config.flat_run(p))
    many_pinned = pinned >= config.clip_samples(p)
    # The converter-step guard sorts each row: the costliest test, so only for the
    # rows the cheap tests single out (it only ever clears a candidate).
    candidates = (long_run | many_pinned) & ~constant
    resolved = np.zeros(block.shape[0], dtype=bool)
    if candidates.any():
        resolved[candidates] = span[candidates] >= config.min_levels * _resolution(
            block[candidates]
        )
    flat = constant | (resolved & long_run)
    clipped = resolved & ~flat & many_pinned
    codes = np.zeros(block.shape[0], dtype=np.uint8)
    codes[clipped] = SensorFault.CLIPPING.code
    codes[flat] = SensorFault.FLAT_LINE.code
    return codes


def _resolution(block: Block) -> NDArray[np.float64]:
    """Each row's smallest step between distinct values (its converter step); inf if constant."""
    gaps = np.diff(np.sort(block, axis=1), axis=1)
    return np.asarray(np.where(gaps > 0, gaps, np.inf).min(axis=1, initial=np.inf))


def _has_long_run(block: Block, extreme: NDArray[np.bool_], run: int) -> NDArray[np.bool_]:
    """True for rows holding ``run`` identical consecutive samples away from their extremes.

    The run-length test (two passes of cumulative sums over every sample)
    cost as much as the rest of the screen, and almost every revolution has
    only a handful of equal neighbours: a row with fewer than ``run - 1``
    repeats in all cannot hold such a run, so only the others are measured.
    """
    repeats = (block[:, 1:] == block[:, :-1]) & ~extreme[:, 1:]
    long_run = np.zeros(block.shape[0], dtype=np.bool_)
    maybe = np.flatnonzero(np.count_nonzero(repeats, axis=1) + 1 >= run)
    if maybe.size:
        long_run[maybe] = _longest_run(repeats[maybe]) + 1 >= run
    return long_run


def _longest_run(flags: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Longest run of True in each row, without a Python loop over rows.

    The running count of True values minus its value at the last False is
    the length of the current run; its maximum is the longest run.
    """
    if flags.shape[1] == 0:
        return np.zeros(flags.shape[0], dtype=np.int64)
    count = np.cumsum(flags, axis=1)
    at_reset = np.maximum.accumulate(np.where(flags, 0, count), axis=1)
    return np.asarray((count - at_reset).max(axis=1), dtype=np.int64)


class SensorFaultCheck:
    """The sensor-fault checks of one asset, applied to each block before its detectors.

    Parameters
    ----------
    config : SensorFaultConfig
        The thresholds.
    learn_revolutions : int
        The pipeline's learning period: the missed-pulse check learns its
        template on the same healthy revolutions as the detectors.
    asset : str
        Names the asset in log messages.

    Examples
    --------
    >>> import numpy as np
    >>> check = SensorFaultCheck(SensorFaultConfig(missed_pulse=False), learn_revolutions=50)
    >>> rows = np.vstack([np.sin(np.arange(400.0)), np.zeros(400)])
    >>> screened = check.screen(rows, first=10)
    >>> screened.block.shape, screened.index.tolist(), screened.report.counts()["flat_line"]
    ((1, 400), [10], 1)
    """

    def __init__(
        self, config: SensorFaultConfig, *, learn_revolutions: int, asset: str = ""
    ) -> None:
        self.config = config
        self.pulse: EncoderSlipTracker | None = None
        if config.missed_pulse:
            self.pulse = EncoderSlipTracker(
                learn_revolutions=learn_revolutions,
                window=config.pulse_window,
                max_noise=config.pulse_max_noise,
                min_calibration=config.pulse_min_calibration,
                label=asset,
                encoder_clocked=config.encoder_clocked,
            )

    def check(self, block: Block, *, first: int = 0) -> FaultReport:
        """The fault of every row of ``block``, whose first row is life revolution ``first``.

        Revolutions that pass the clipping and flat-line checks go on to the
        missed-pulse check (which learns on them during the learning period).
        """
        block = np.asarray(block, dtype=np.float64)
        if block.ndim != 2 or block.shape[1] == 0:
            raise ValueError(f"expected a 2-D block of revolutions, got shape {block.shape}")
        codes = static_faults(block, self.config)
        if self.pulse is not None:
            clean = np.flatnonzero(codes == 0)
            # every row clean (the usual block): the block itself, not a copy of it
            rows = block if clean.shape[0] == block.shape[0] else block[clean]
            jumped = self.pulse.observe(rows)
            codes[clean[jumped]] = SensorFault.MISSED_PULSE.code
        return FaultReport(first=first, codes=codes)

    def screen(self, block: Block, *, first: int) -> Screened:
        """`check` the block and take the faulty revolutions out of it."""
        report = self.check(block, first=first)
        if not report.faulty:
            return Screened(block, None, report)
        keep = np.flatnonzero(~report.mask)
        return Screened(block[keep], first + keep.astype(np.int64), report)

    def save_state(self) -> dict[str, Any]:
        """Plain data: the missed-pulse template and position (the other checks keep none)."""
        return {
            "version": _STATE_VERSION,
            "missed_pulse": None if self.pulse is None else self.pulse.save_state(),
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore `save_state` output; a missing part starts learning anew."""
        if not isinstance(state, Mapping) or state.get("version") != _STATE_VERSION:
            version = state.get("version") if isinstance(state, Mapping) else state
            raise StateError(f"sensor-fault state version {version!r}")
        pulse = state.get("missed_pulse")
        if self.pulse is not None and isinstance(pulse, Mapping):
            self.pulse.restore_state(pulse)

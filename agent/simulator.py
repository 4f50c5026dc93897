"""A gearbox vibration simulator, sampled synchronously with the pinion shaft.

It stands in for a real gearbox in demos and tests, shaped after the paper's
CETIM bench (20/21 teeth, 1000 rpm, 1200 samples per revolution). The signal of
one revolution, at angle θ in pinion revolutions, is the sum of

* mesh harmonics at orders h·z_p (h = 1..3), amplitude-modulated once per
  revolution of each shaft (eccentricity), so both shafts show in the cepstrum;
* a frame resonance (a decaying sinusoid) excited at every tooth mesh;
* white measurement noise;
* a slow gain drift over days (lubricant warming), and optionally a step of
  the sensor's sensitivity on one day (a re-mounted sensor), applied to the
  whole measured signal;
* from ``spall_onset_day`` on, a tooth spall on one pinion tooth: an extra
  resonance impact at that tooth's mesh, once per revolution, whose amplitude
  grows with the days since onset, with a jitter from revolution to revolution.

The simulator keeps its angle between calls, so consecutive calls form one
continuous signal, as an agent streaming revolutions would see.

*Several sensors.* `GearboxSimulator.sensor_revolutions` gives the same
revolutions as seen by several accelerometers (`SensorPath`): one gear, one
excitation, each sensor with the gain of its own transfer path, its own
noise, and its own share of the spall's impact (a sensor near the damaged
gear sees it stronger than one across the casing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["GearboxModel", "GearboxSimulator", "SensorPath"]


@dataclass(frozen=True)
class SensorPath:
    """One simulated accelerometer: its channel id and its transfer path from the gears.

    ``gain`` scales everything the sensor sees (mesh, impacts, spall), as the
    path's attenuation does; ``spall_gain`` scales the spalled tooth's impact
    on top of it (above 1: the sensor is nearer the damaged gear than the
    others); ``noise`` is its own measurement noise (None: the model's).
    """

    name: str
    gain: float = 1.0
    spall_gain: float = 1.0
    noise: float | None = None

    def __post_init__(self) -> None:
        for key in ("gain", "spall_gain"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"sensor {self.name!r}: {key} must be a number >= 0, got {value}")
        if self.noise is not None and not (math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"sensor {self.name!r}: noise must be >= 0, got {self.noise}")


@dataclass(frozen=True)
class GearboxModel:
    """Parameters of the simulated gearbox (amplitudes in m/s², angles in revolutions).

    ``spall_onset_day = None`` is a healthy gearbox for its whole life.
    """

    samples_per_rev: int = 1200
    pinion_teeth: int = 20
    wheel_teeth: int = 21
    rpm: float = 1000.0
    mesh_amplitudes: tuple[float, ...] = (1.0, 0.45, 0.2)
    pinion_modulation: float = 0.10
    wheel_modulation: float = 0.08
    resonance_order: float = 180.0
    """Frame resonance in orders of the pinion (3 kHz at 1000 rpm)."""
    resonance_damping: float = 0.04
    """Damping ratio of the frame resonance."""
    mesh_impact: float = 0.25
    """Resonance amplitude excited by every healthy tooth mesh."""
    noise: float = 0.12
    load_jitter: float = 0.02
    """Relative revolution-to-revolution fluctuation of the load (gears and impacts)."""
    drift_per_day: float = 0.001
    """Initial relative gain change per day (+0.1 %/day: about 0.8 % over 12 days)."""
    drift_limit: float = 0.015
    """The drift settles at this relative gain (the lubricant reaches its running
    temperature): a demo left running for simulated months must not drift a
    healthy gearbox past its threshold."""
    gain_step_day: float | None = None
    """Day a sensor is re-mounted with another sensitivity (None: never)."""
    gain_step: float = 1.0
    """Sensitivity factor from ``gain_step_day`` on (e.g. 1.15: the signal reads 15 % higher)."""
    spall_onset_day: float | None = 6.0
    spall_tooth: int = 1
    spall_impact: float = 1.7
    """Extra resonance amplitude of the spalled tooth on its onset day."""
    spall_growth_per_day: float = 0.25
    """Relative growth of the spall impact per day after onset."""
    spall_jitter: float = 0.15
    """Relative revolution-to-revolution jitter of the spall impact."""
    spall_position_jitter: int = 3
    """Samples by which the spall impact wanders from its nominal angle (slip, backlash)."""

    def __post_init__(self) -> None:
        if self.samples_per_rev < 64:
            raise ValueError(f"samples_per_rev must be >= 64, got {self.samples_per_rev}")
        if self.pinion_teeth < 1 or self.wheel_teeth < 1:
            raise ValueError("teeth counts must be positive")
        if not 0 < self.resonance_order < self.samples_per_rev / 2:
            raise ValueError(
                f"resonance_order must be below the Nyquist order {self.samples_per_rev / 2}"
            )
        if self.rpm <= 0 or not math.isfinite(self.rpm):
            raise ValueError(f"rpm must be positive, got {self.rpm}")
        if not 0 <= self.spall_tooth < self.pinion_teeth:
            raise ValueError(f"spall_tooth must be in [0, {self.pinion_teeth - 1}]")

    def gain(self, day: float) -> float:
        """Overall gain on ``day``: the slow drift times any sensor re-mount step."""
        step = (
            self.gain_step if self.gain_step_day is not None and day >= self.gain_step_day else 1.0
        )
        elapsed = max(day - 1.0, 0.0)
        drift = self.drift_limit * -math.expm1(-self.drift_per_day * elapsed / self.drift_limit)
        return (1.0 + drift) * step

    def spall_amplitude(self, day: float) -> float:
        """Spall impact amplitude on ``day`` (0 before the onset)."""
        if self.spall_onset_day is None or day < self.spall_onset_day:
            return 0.0
        return self.spall_impact * (1.0 + self.spall_growth_per_day * (day - self.spall_onset_day))


class GearboxSimulator:
    """Generates revolutions of a simulated gearbox, continuing its angle between calls.

    Examples
    --------
    >>> sim = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=1)
    >>> sim.revolutions(3, day=1.0).shape
    (3, 1200)
    """

    def __init__(self, model: GearboxModel | None = None, *, seed: int = 0) -> None:
        self.model = model or GearboxModel()
        self._rng = np.random.default_rng(seed)
        self._revolution = 0
        spr = self.model.samples_per_rev
        self._pulse = self._resonance_pulse(spr)
        self._phase = self._rng.uniform(0, 2 * np.pi, size=len(self.model.mesh_amplitudes) + 2)

    @property
    def revolution(self) -> int:
        """Revolutions generated so far (the index of the next one)."""
        return self._revolution

    def _resonance_pulse(self, spr: int) -> NDArray[np.float64]:
        """Impulse response of the frame resonance over one tooth pitch, in samples."""
        m = self.model
        length = spr // m.pinion_teeth
        k = np.arange(length)
        omega = 2 * np.pi * m.resonance_order / spr
        pulse = np.exp(-m.resonance_damping * omega * k) * np.sin(omega * k)
        return np.asarray(pulse, dtype=np.float64)

    def revolutions(self, count: int, day: float) -> NDArray[np.float64]:
        """The next ``count`` revolutions, as the gearbox runs on ``day`` of its life."""
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        m = self.model
        spr = m.samples_per_rev
        theta = self._revolution + np.arange(count * spr) / spr
        signal = (self._mesh(theta) + self._impacts(count, day)).reshape(count, spr)
        load = 1.0 + m.load_jitter * self._rng.standard_normal((count, 1))
        signal *= load
        signal += m.noise * self._rng.standard_normal(signal.shape)
        signal *= m.gain(day)
        self._revolution += count
        return signal

    def _mesh(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        m = self.model
        pinion_turn = 2 * np.pi * theta
        wheel_turn = pinion_turn * m.pinion_teeth / m.wheel_teeth
        modulation = (
            1.0
            + m.pinion_modulation * np.cos(pinion_turn + self._phase[-2])
            + m.wheel_modulation * np.cos(wheel_turn + self._phase[-1])
        )
        mesh = np.zeros_like(theta)
        for h, amplitude in enumerate(m.mesh_amplitudes, start=1):
            mesh += amplitude * np.cos(h * m.pinion_teeth * pinion_turn + self._phase[h - 1])
        return np.asarray(mesh * modulation, dtype=np.float64)

    def sensor_revolutions(
        self, count: int, day: float, sensors: tuple[SensorPath, ...]
    ) -> list[NDArray[np.float64]]:
        """The next ``count`` revolutions as each of ``sensors`` measures them (one array each).

        One excitation (mesh, impacts, the spall's jitter, the load) for all,
        then each sensor's path gain, spall share and noise.
        """
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        m = self.model
        spr = m.samples_per_rev
        theta = self._revolution + np.arange(count * spr) / spr
        mesh = self._mesh(theta)
        healthy, spall = self._impulses(count, day)
        healthy_impacts = self._ring(healthy)
        spall_impacts = self._ring(spall)
        load = 1.0 + m.load_jitter * self._rng.standard_normal((count, 1))
        out = []
        for sensor in sensors:
            seen = mesh + healthy_impacts + sensor.spall_gain * spall_impacts
            signal = seen.reshape(count, spr) * load * sensor.gain
            noise = m.noise if sensor.noise is None else sensor.noise
            signal += noise * self._rng.standard_normal(signal.shape)
            out.append(signal * m.gain(day))
        self._revolution += count
        return out

    def _impulses(self, count: int, day: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The impulses of every tooth mesh, and the spalled tooth's extra ones (zeros if none)."""
        m = self.model
        spr = m.samples_per_rev
        pitch = spr // m.pinion_teeth
        healthy = np.zeros((count, spr))
        healthy[:, : pitch * m.pinion_teeth : pitch] = m.mesh_impact
        extra = np.zeros((count, spr))
        spall = m.spall_amplitude(day)
        if spall > 0:
            jitter = np.clip(1.0 + m.spall_jitter * self._rng.standard_normal(count), 0.0, None)
            shift = self._rng.integers(-m.spall_position_jitter, m.spall_position_jitter + 1, count)
            position = (m.spall_tooth * pitch + shift) % spr
            extra[np.arange(count), position] = spall * jitter
        return healthy, extra

    def _ring(self, impulses: NDArray[np.float64]) -> NDArray[np.float64]:
        """The frame resonance's response to ``impulses``, as one continuous signal."""
        flat = impulses.ravel()
        return np.asarray(np.convolve(flat, self._pulse)[: flat.shape[0]], dtype=np.float64)

    def _impacts(self, count: int, day: float) -> NDArray[np.float64]:
        """Resonance impacts at every tooth mesh, plus the spalled tooth's extra impact."""
        healthy, spall = self._impulses(count, day)
        return self._ring(healthy + spall)

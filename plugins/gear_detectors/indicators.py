"""One gear condition indicator per detector: ``fm0``, ``fm4``, ``m6a``, ``m8a``, ``na4``, ….

Each detector keeps the sliding TSA of the last ``window`` revolutions
(`~gearwatch.plugins.gear_detectors.stream.IndicatorStream`), computes its
indicator on the current TSA once every ``hop`` revolutions, and scores every
revolution with the last value computed: the revolutions between two
computations repeat it. Learning computes at every revolution once the window
is full; the ``window − 1`` revolutions before are pending (NaN scores, which
the threshold policy ignores), so learn on at least ``window`` revolutions,
better several windows. The threshold is the pipeline's policy (the paper's
max · f_m unless ``threshold:`` says otherwise), as for every baseline.

Indicators defined about the mesh order (``fm0``, ``energy_ratio``,
``sideband_level``, ``nb4``) need ``teeth``, the tooth count of the gear on the
monitored shaft, and refuse to be built without it; the others run on the
shaft orders alone (the regular signal is then shaft orders ``1..10``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.base import Scores, ThresholdedDetector
from gearwatch.plugins.detector import Block, Phase, StateError
from gearwatch.plugins.gear import NA4Tracker
from gearwatch.plugins.gear_detectors.stream import IndicatorStream

__all__ = [
    "DEFAULT_HOP",
    "DEFAULT_WINDOW",
    "INDICATOR_DETECTORS",
    "EnergyRatioDetector",
    "Fm0Detector",
    "Fm4Detector",
    "IndicatorDetector",
    "M6aDetector",
    "M8aDetector",
    "Na4Detector",
    "Nb4Detector",
    "SidebandLevelDetector",
    "TsaCrestDetector",
    "TsaKurtosisDetector",
    "TsaRmsDetector",
]

DEFAULT_WINDOW = 16
"""TSA window, revolutions: noise and other shafts down by 1/16 in variance (−12 dB)."""

DEFAULT_HOP = 16
"""Revolutions between computations: one transform per non-overlapping window.

Each computed value then rests on a TSA of revolutions no other value used,
and the transform costs ≈ 0.1 ms / 16 ≈ 7 µs a revolution (see the README's
benchmark line). A fault shows within ``window + hop`` revolutions at worst.
"""


def _floats(values: list[float]) -> list[float | None]:
    return [v if np.isfinite(v) else None for v in values]


def _unfloats(values: Any) -> list[float]:
    return [float("nan") if v is None else float(v) for v in values]


class IndicatorDetector(ThresholdedDetector):
    """Score every revolution by one gear indicator of the sliding TSA.

    Subclasses set ``kind`` (the registered name) and ``raw`` (the
    `~gearwatch.plugins.gear_detectors.stream.INDICATORS` they read), and may
    override `finish_values` to turn the raw values into the score.

    Parameters
    ----------
    window : int
        Revolutions in the TSA.
    hop : int
        Compute the indicator every ``hop`` revolutions (the ones between
        repeat the last value); learning computes at every revolution.
    teeth : int or None
        Tooth count of the gear on the monitored shaft (mesh order 1).
    shaft_harmonics : int
        Shaft orders ``1..shaft_harmonics`` in the regular signal.
    sidebands : int
        Sidebands ``±1..sidebands`` about each mesh harmonic in the regular signal.
    fm : float or None
        The max_mean policy's fixed f_m (≥ 1) or ``None`` for max/mean.
    """

    raw: ClassVar[tuple[str, ...]]
    """The stream values this detector reads."""
    state_version = 1

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        hop: int = DEFAULT_HOP,
        teeth: int | None = None,
        shaft_harmonics: int = 10,
        sidebands: int = 1,
        fm: float | None = None,
    ) -> None:
        super().__init__(fm=fm)
        try:
            self._stream = IndicatorStream(
                self.raw,
                window=window,
                hop=hop,
                teeth=teeth,
                shaft_harmonics=shaft_harmonics,
                sidebands=sidebands,
            )
        except ValueError as exc:
            raise ValueError(f"{self.kind}: {exc}") from None
        self.window, self.hop, self.teeth = window, hop, teeth
        self.shaft_harmonics, self.sidebands = shaft_harmonics, sidebands
        self._learning: dict[str, list[float]] = {name: [] for name in self.raw}

    # -- what a subclass may change ---------------------------------------------

    def finish_values(
        self, values: Mapping[str, NDArray[np.float64]], computed: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """The score from the raw values: the single raw value by default."""
        return np.asarray(values[self.raw[0]], dtype=np.float64)

    def fit_baseline(self, learning: Mapping[str, NDArray[np.float64]]) -> None:
        """Fit what `finish_values` needs from the learning values (nothing by default)."""

    def baseline_state(self) -> dict[str, Any]:
        """What `fit_baseline` fitted, as plain data."""
        return {}

    def restore_baseline(self, state: Mapping[str, Any]) -> None:
        """Restore `baseline_state` output."""

    # -- the contract ----------------------------------------------------------------

    def learn_block(self, block: Block) -> None:
        """Update the TSA and keep the indicator of every revolution (NaN before it is full)."""
        values, _ = self._stream.update(block, hop=1)
        for name in self.raw:
            self._learning[name].extend(values[name].tolist())

    def fit_model(self) -> Scores:
        """Fit the baseline (NA4*'s variance) and score the learning revolutions."""
        learning = {k: np.array(v, dtype=np.float64) for k, v in self._learning.items()}
        if not np.isfinite(learning[self.raw[0]]).any():
            raise ValueError(
                f"{self.kind}: learning needs at least window={self.window} revolutions "
                f"(got {learning[self.raw[0]].size})"
            )
        self.fit_baseline(learning)
        self._learning = {name: [] for name in self.raw}
        computed = np.isfinite(learning[self.raw[0]])
        return self.finish_values(learning, computed), {}

    def score_block(self, block: Block) -> Scores:
        """The indicator per revolution (computed every ``hop``, repeated in between)."""
        values, computed = self._stream.update(block)
        return self.finish_values(values, computed), {}

    def evidence(self) -> dict[str, Any] | None:
        """The TSA this detector's values come from, its signals and orders (for an analyst).

        `~gearwatch.plugins.gear_detectors.stream.IndicatorStream.evidence`:
        ``indicators`` holds the raw values read (``fm4``; NA4's
        ``residual_m4`` and ``residual_m2``), the record around it the score.
        """
        return self._stream.evidence()

    def model_state(self) -> dict[str, Any]:
        """The TSA stream, the learning values (mid-learning) and the baseline."""
        return {
            "stream": self._stream.state_dict(),
            "learning": {k: _floats(v) for k, v in self._learning.items()},
            "baseline": self.baseline_state(),
        }

    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output."""
        try:
            stream, learning, baseline = state["stream"], state["learning"], state["baseline"]
            restored = {str(k): _unfloats(v) for k, v in learning.items()}
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise StateError(f"{self.kind}: model state is incomplete: {exc}") from exc
        if set(restored) != set(self.raw):
            raise StateError(
                f"{self.kind}: learning values {sorted(restored)}, expected {sorted(self.raw)}"
            )
        self._stream.restore(stream)
        self.restore_baseline(baseline)
        self._learning = restored


class Fm0Detector(IndicatorDetector):
    """FM0 = peak-to-peak of the TSA / Σ mesh-harmonic amplitudes (needs ``teeth``).

    Stewart's FM0 (Zakrajsek, Townsend and Decker, NASA TM-105950, 1993;
    Lebold et al., Proc. 54th MFPT, 2000): a broken tooth raises the peak,
    heavy wear lowers the mesh amplitudes; both raise FM0.
    """

    kind = "fm0"
    raw = ("fm0",)


class Fm4Detector(IndicatorDetector):
    """FM4 = m4/m2² of the difference signal (≈ 3 when it is Gaussian: a healthy gear).

    Stewart's FM4 (Zakrajsek et al. 1993; Lebold et al. 2000). One or two
    damaged teeth put peaks in the difference signal (TSA without the shaft
    orders, mesh harmonics and their first sidebands); damage spread over many
    teeth brings it back towards 3. Without ``teeth`` the difference signal is
    the TSA without shaft orders and still holds the mesh, so FM4 reads the
    mesh shape's kurtosis (≈ 1.5–2.5) and rises far less.
    """

    kind = "fm4"
    raw = ("fm4",)


class M6aDetector(IndicatorDetector):
    """M6A = m6/m2³ of the difference signal (15 when Gaussian).

    Martin's M6A (Zakrajsek et al. 1993): more sensitive to peaks than FM4.
    """

    kind = "m6a"
    raw = ("m6a",)


class M8aDetector(IndicatorDetector):
    """M8A = m8/m2⁴ of the difference signal (105 when Gaussian).

    Martin's M8A (Zakrajsek et al. 1993): more sensitive still, and noisier.
    """

    kind = "m8a"
    raw = ("m8a",)


class EnergyRatioDetector(IndicatorDetector):
    """Energy ratio = rms(difference) / rms(regular) (needs ``teeth``).

    Zakrajsek et al. 1993; Lebold et al. 2000: energy moving from the regular
    meshing pattern into the difference signal marks heavy, distributed wear.
    """

    kind = "energy_ratio"
    raw = ("energy_ratio",)


class SidebandLevelDetector(IndicatorDetector):
    """Sideband level factor = (P(z−1) + P(z+1)) / σ(TSA), z = ``teeth`` (needs ``teeth``).

    Lebold et al. 2000: first-order sidebands of the fundamental mesh grow when
    a shaft or a tooth modulates the mesh once per revolution.
    """

    kind = "sideband_level"
    raw = ("sideband_level",)


class TsaRmsDetector(IndicatorDetector):
    """RMS of the TSA (its AC part): a synchronous level, as gain- and load-dependent as RMS."""

    kind = "tsa_rms"
    raw = ("tsa_rms",)


class TsaCrestDetector(IndicatorDetector):
    """Crest factor of the TSA: peak |TSA| / RMS (Lebold et al. 2000)."""

    kind = "tsa_crest"
    raw = ("tsa_crest",)


class TsaKurtosisDetector(IndicatorDetector):
    """Kurtosis m4/m2² of the TSA (Lebold et al. 2000); the mesh dominates it."""

    kind = "tsa_kurtosis"
    raw = ("tsa_kurtosis",)


class _BaselineVariance(IndicatorDetector):
    """NA4 / NB4: m4 of a signal over the squared mean variance of the healthy period.

    ``na4_running`` false (default, NA4*): the mean variance is that of the
    learning revolutions, frozen, so spreading damage keeps the score rising.
    True: the mean also takes in every computed monitoring revolution, the
    original NA4 "since monitoring began"; slow damage then inflates the
    denominator and partly hides itself. Both scale with the sensor gain to
    the 4th power (a +2 % gain reads +8 %), like any level.
    """

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        hop: int = DEFAULT_HOP,
        teeth: int | None = None,
        shaft_harmonics: int = 10,
        sidebands: int = 1,
        na4_running: bool = False,
        fm: float | None = None,
    ) -> None:
        if not isinstance(na4_running, bool):
            raise ValueError(f"na4_running must be true or false, got {na4_running!r}")
        self.na4_running = na4_running
        super().__init__(
            window=window,
            hop=hop,
            teeth=teeth,
            shaft_harmonics=shaft_harmonics,
            sidebands=sidebands,
            fm=fm,
        )
        self._baseline = NA4Tracker()

    def fit_baseline(self, learning: Mapping[str, NDArray[np.float64]]) -> None:
        """The mean variance over the learning revolutions with a value."""
        m2 = learning[self.raw[1]]
        self._baseline = NA4Tracker()
        self._baseline.update_moments(m2, m2, counted=np.isfinite(m2))

    def finish_values(
        self, values: Mapping[str, NDArray[np.float64]], computed: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """m4 over the squared mean variance (running over computed rows if so configured)."""
        m4, m2 = values[self.raw[0]], values[self.raw[1]]
        if self.na4_running and self.phase is Phase.MONITORING:
            # only computed rows enter the mean, so a repeated row keeps the
            # mean of the computed row it repeats
            score = self._baseline.update_moments(m2, m4, counted=computed)
        else:
            score = self._baseline.ratio(m4)
        score[~np.isfinite(m4)] = np.nan
        return score

    def baseline_state(self) -> dict[str, Any]:
        """The variance sum and count of the mean."""
        state = self._baseline.state_dict()
        return {"variance_sum": state["variance_sum"], "runs": state["runs"]}

    def restore_baseline(self, state: Mapping[str, Any]) -> None:
        """Restore `baseline_state` output."""
        try:
            self._baseline = NA4Tracker.from_state({**state, "frozen": False})
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"{self.kind}: baseline state is incomplete: {exc}") from exc


class Na4Detector(_BaselineVariance):
    """NA4* = m4(residual) / (mean healthy variance of the residual)².

    NA4 of Zakrajsek et al. 1993 (Lebold et al. 2000 for NA4*, the variance
    frozen at the healthy baseline): the residual is the TSA without shaft
    orders and mesh harmonics, sidebands kept. ≈ 3 on a healthy gear whose
    residual is Gaussian, and it keeps rising as damage spreads. Without
    ``teeth`` the residual still holds the mesh harmonics. ``na4_running:
    true`` is the original running-mean NA4.
    """

    kind = "na4"
    raw = ("residual_m4", "residual_m2")


class Nb4Detector(_BaselineVariance):
    """NB4* = m4(envelope) / (mean healthy variance of the envelope)² (needs ``teeth``).

    NB4 of Zakrajsek et al. 1993: NA4's statistic on the Hilbert envelope of
    the TSA band-passed about the mesh order (``teeth ± sidebands``); a damaged
    tooth modulates the mesh load and so the envelope.
    """

    kind = "nb4"
    raw = ("envelope_m4", "envelope_m2")


INDICATOR_DETECTORS: tuple[type[IndicatorDetector], ...] = (
    Fm0Detector,
    Fm4Detector,
    M6aDetector,
    M8aDetector,
    Na4Detector,
    Nb4Detector,
    EnergyRatioDetector,
    SidebandLevelDetector,
    TsaRmsDetector,
    TsaCrestDetector,
    TsaKurtosisDetector,
)
"""Every indicator detector, registered under its ``kind``."""

"""The ``optimal_filter`` detector: AR model, steady-state Kalman residual, C_dd.

Learning keeps the healthy revolutions (as float32, the precision they travel
in). When learning ends, the AR(n) model is identified on all of them, the
converged Kalman filter is built, and the learning revolutions are filtered to
give their σ_r² (the variance of the residual over one revolution), from
which the threshold policy fits S_d (by default the paper's max · f_m).
Monitoring filters each block with the filter state carried over, so
successive blocks form one continuous signal.

The state keeps the AR model, the filter memory and the filter's design
(converged gain and transfer function) with the version of its derivation,
so a restart does not solve the DARE again for every asset; a design that
does not belong to the model is recomputed (`.design_cache`).

With ``relative=True`` the score is σ_r² divided by the variance of the same
revolution's signal: a slow change of gain (a warming lubricant, a re-mounted
sensor) scales both alike and cancels, while a fault adds residual energy the
model cannot predict. σ_r² itself is always reported as ``residual_variance``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.base import Scores, ThresholdedDetector
from gearwatch.plugins.detector import Block, StateError
from gearwatch.plugins.optimal_filter.design_cache import (
    DesignInputs,
    design_state,
    stored_design,
)
from gearwatch.plugins.optimal_filter.identification import ARModel, identify_ar
from gearwatch.plugins.optimal_filter.kalman import (
    ResidualFilterDesign,
    SteadyStateResidualFilter,
    companion_form,
    design_residual_filter,
)
from gearwatch.plugins.state_codec import decode_array, decode_vector, encode_array

__all__ = ["OptimalFilterDetector", "row_variance"]


def row_variance(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """``rows.var(axis=1)``, bit for bit, computed in ``rows`` (which it overwrites).

    The operations of numpy's own ``var`` (the row sums divided by the
    count, the deviations squared, their sums divided by the count), in
    place: one 150 kB temporary fewer for a 16 × 1,200 block, and none of
    ``var``'s argument handling, ≈ 0.4 µs a revolution of the optimal
    filter's ≈ 9. ``rows`` must be a C-contiguous float64 array the caller
    owns and no longer needs (here the residual and centred blocks).

    Examples
    --------
    >>> x = np.array([[1.0, 2.0, 4.0], [0.5, 0.5, 0.5]])
    >>> expected = x.var(axis=1)
    >>> bool(np.array_equal(row_variance(x), expected))
    True
    """
    count = rows.shape[1]
    mean = np.add.reduce(rows, axis=1, keepdims=True)
    np.true_divide(mean, count, out=mean)
    np.subtract(rows, mean, out=rows)
    np.square(rows, out=rows)
    variance: NDArray[np.float64] = np.add.reduce(rows, axis=1)
    np.true_divide(variance, count, out=variance)
    return variance


class OptimalFilterDetector(ThresholdedDetector):
    """The paper's detector: σ_r² of the optimal-filter residual against S_d.

    Parameters
    ----------
    order : int
        AR model order n (the paper uses 2).
    measurement_noise : float or None
        Measurement noise variance R of the Kalman filter, in squared signal
        units. ``None`` uses ``measurement_noise_ratio · σᵥ²``.
    measurement_noise_ratio : float
        R relative to the identified innovation variance σᵥ², used when
        ``measurement_noise`` is ``None`` (scale-free, so one default fits
        every sensor). The default 0.1 trusts the measurement ten times more than
        the model's innovation, which keeps the residual close to the one-step
        prediction error, where an unpredicted impact shows most; on the
        simulated bench a ratio of 10 delays detection by two days.
    relative : bool
        Score σ_r² relative to the revolution's own signal variance.
    fm : float or None
        Fixed f_m (≥ 1) or ``None`` for max/mean of the learning scores.
    """

    kind = "optimal_filter"
    state_version = 1

    def __init__(
        self,
        *,
        order: int = 2,
        measurement_noise: float | None = None,
        measurement_noise_ratio: float = 0.1,
        relative: bool = False,
        fm: float | None = None,
    ) -> None:
        super().__init__(fm=fm)
        if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= 64:
            raise ValueError(f"order must be an integer from 1 to 64, got {order!r}")
        if measurement_noise is not None and not (
            math.isfinite(measurement_noise) and measurement_noise > 0
        ):
            raise ValueError(f"measurement_noise must be positive, got {measurement_noise!r}")
        if not (math.isfinite(measurement_noise_ratio) and measurement_noise_ratio > 0):
            raise ValueError(
                f"measurement_noise_ratio must be positive, got {measurement_noise_ratio!r}"
            )
        if not isinstance(relative, bool):
            raise ValueError(f"relative must be true or false, got {relative!r}")
        self.order = order
        self.measurement_noise = measurement_noise
        self.measurement_noise_ratio = measurement_noise_ratio
        self.relative = relative
        self._learning: list[NDArray[np.float32]] = []
        self.model_: ARModel | None = None
        self._filter: SteadyStateResidualFilter | None = None

    # -- the extension points ----------------------------------------------------

    def learn_block(self, block: Block) -> None:
        """Keep the learning revolutions (float32) for the identification."""
        self._learning.append(block.astype(np.float32))

    def fit_model(self) -> Scores:
        """Identify the AR model on every learning revolution, build the filter, score them."""
        learning = np.concatenate(self._learning).astype(np.float64)
        model = identify_ar(learning.ravel(), self.order)
        self._install(model, np.zeros(self.order))
        self._learning = []
        return self.score_block(learning)

    def score_block(self, block: Block) -> Scores:
        """σ_r² (or its ratio to the signal variance) per revolution, filter state carried."""
        assert self.model_ is not None and self._filter is not None
        centred = block - self.model_.mean
        residual = self._filter(centred.ravel()).reshape(block.shape)
        residual_variance = row_variance(residual)
        if not self.relative:
            return residual_variance, {"residual_variance": residual_variance}
        signal_variance = row_variance(centred)
        with np.errstate(divide="ignore", invalid="ignore"):
            score = np.where(signal_variance > 0, residual_variance / signal_variance, 0.0)
        return score, {"residual_variance": residual_variance}

    def _design_inputs(self, model: ARModel) -> DesignInputs:
        """The AR model and R, as configured now: what the filter design derives from."""
        noise = self.measurement_noise
        if noise is None:
            noise = self.measurement_noise_ratio * model.sigma_v2
        return DesignInputs(model.a, model.sigma_v2, float(noise))

    def _install(
        self,
        model: ARModel,
        zi: NDArray[np.float64],
        design: ResidualFilterDesign | None = None,
    ) -> None:
        """Build the filter for ``model`` from ``design`` (checked to fit it) or a new design."""
        if design is None:
            inputs = self._design_inputs(model)
            design = design_residual_filter(
                companion_form(
                    inputs.ar_coefficients, inputs.innovation_variance, inputs.measurement_noise
                )
            )
        self.model_ = model
        self._filter = SteadyStateResidualFilter(design)
        self._filter.zi = zi.copy()

    def model_state(self) -> dict[str, Any]:
        """The AR model, filter memory and filter design, or the learning buffer mid-learning."""
        if self.model_ is None or self._filter is None:
            learning = (
                np.concatenate(self._learning)
                if self._learning
                else np.zeros((0, self.samples_per_rev or 0))
            )
            return {"learning": encode_array(learning, "float32")}
        return {
            "order": self.order,
            "ar_coefficients": self.model_.a.tolist(),
            "innovation_variance": self.model_.sigma_v2,
            "mean": self.model_.mean,
            "filter_state": self._filter.zi.tolist(),
            "design": design_state(self._filter.design, self._design_inputs(self.model_)),
        }

    def restore_model(self, state: Mapping[str, Any]) -> None:
        """Restore `model_state` output; an AR order other than the configured one is refused.

        The saved filter design is reused if it belongs to this model and
        derivation version, and recomputed otherwise (also for states saved
        before designs were kept).
        """
        model = state
        if "learning" in model:
            learning = decode_array(model["learning"])
            self._learning = [learning.astype(np.float32)] if learning.shape[0] else []
            self.model_ = None
            self._filter = None
            return
        try:
            if int(model["order"]) != self.order:
                raise StateError(
                    f"optimal_filter: state has order {model['order']}, configured {self.order}"
                )
            a = decode_vector(model["ar_coefficients"], self.order)
            zi = decode_vector(model["filter_state"], self.order)
            ar = ARModel(
                a=a, sigma_v2=float(model["innovation_variance"]), mean=float(model["mean"])
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"optimal_filter: model state is incomplete: {exc}") from exc
        self._learning = []
        self._install(ar, zi, stored_design(model.get("design"), self._design_inputs(ar)))

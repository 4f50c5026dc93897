"""The optimal-filter detector: AR identification, Kalman residual, decision C_dd."""

from gearwatch.plugins.optimal_filter.detector import OptimalFilterDetector
from gearwatch.plugins.optimal_filter.identification import (
    ARModel,
    autocorrelation,
    identify_ar,
    levinson_durbin,
)
from gearwatch.plugins.optimal_filter.kalman import (
    StateSpace,
    SteadyStateResidualFilter,
    companion_form,
    exact_residuals,
    steady_state_gain,
)

__all__ = [
    "ARModel",
    "OptimalFilterDetector",
    "StateSpace",
    "SteadyStateResidualFilter",
    "autocorrelation",
    "companion_form",
    "exact_residuals",
    "identify_ar",
    "levinson_durbin",
    "steady_state_gain",
]

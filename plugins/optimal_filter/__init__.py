"""The optimal-filter detector: AR identification, Kalman residual, decision C_dd."""

from gearwatch.plugins.optimal_filter.design_cache import (
    DesignInputs,
    design_state,
    stored_design,
)
from gearwatch.plugins.optimal_filter.detector import OptimalFilterDetector
from gearwatch.plugins.optimal_filter.identification import (
    ARModel,
    autocorrelation,
    identify_ar,
    levinson_durbin,
)
from gearwatch.plugins.optimal_filter.kalman import (
    DESIGN_VERSION,
    ResidualFilterDesign,
    StateSpace,
    SteadyStateResidualFilter,
    companion_form,
    design_residual_filter,
    exact_residuals,
    steady_state_gain,
)

__all__ = [
    "DESIGN_VERSION",
    "ARModel",
    "DesignInputs",
    "OptimalFilterDetector",
    "ResidualFilterDesign",
    "StateSpace",
    "SteadyStateResidualFilter",
    "autocorrelation",
    "companion_form",
    "design_residual_filter",
    "design_state",
    "exact_residuals",
    "identify_ar",
    "levinson_durbin",
    "steady_state_gain",
    "stored_design",
]

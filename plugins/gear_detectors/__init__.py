"""Gear detectors on the synchronous average: one per indicator, ``gear_health``, and more.

``optimal_filter_residual`` runs the paper's optimal filter on the synchronous
residual (each revolution minus the regular signal of its TSA).

Built on `gearwatch.plugins.gear` (the numerics) and the contract v2 base
classes; registered by `gearwatch.plugins.builtin` like every built-in.
"""

from gearwatch.plugins.gear_detectors.ar_residual import (
    OptimalFilterResidualDetector,
    SynchronousResidualStream,
)
from gearwatch.plugins.gear_detectors.health import (
    DEFAULT_PFA,
    FUSABLE,
    GearHealthDetector,
    default_indicators,
    ledoit_wolf,
)
from gearwatch.plugins.gear_detectors.indicators import (
    DEFAULT_HOP,
    DEFAULT_WINDOW,
    INDICATOR_DETECTORS,
    IndicatorDetector,
)
from gearwatch.plugins.gear_detectors.stream import INDICATORS, NEED_TEETH, IndicatorStream

__all__ = [
    "DEFAULT_HOP",
    "DEFAULT_PFA",
    "DEFAULT_WINDOW",
    "FUSABLE",
    "INDICATORS",
    "INDICATOR_DETECTORS",
    "NEED_TEETH",
    "GearHealthDetector",
    "IndicatorDetector",
    "IndicatorStream",
    "OptimalFilterResidualDetector",
    "SynchronousResidualStream",
    "default_indicators",
    "ledoit_wolf",
]

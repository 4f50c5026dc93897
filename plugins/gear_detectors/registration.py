"""What `gearwatch.plugins.builtin` registers from this package: the names and descriptions."""

from __future__ import annotations

from gearwatch.plugins.gear_detectors.ar_residual import OptimalFilterResidualDetector
from gearwatch.plugins.gear_detectors.health import GearHealthDetector
from gearwatch.plugins.gear_detectors.indicators import INDICATOR_DETECTORS
from gearwatch.plugins.registry import DetectorRegistry

__all__ = ["register_gear_detectors"]


def register_gear_detectors(register: DetectorRegistry) -> None:
    """Register ``gear_health``, ``optimal_filter_residual`` and one per indicator, by ``kind``."""
    register(
        "gear_health",
        GearHealthDetector,
        description="fused scale-free gear indicators of the TSA (recommended for gearboxes)",
    )
    register(
        "optimal_filter_residual",
        OptimalFilterResidualDetector,
        description="optimal_filter's σ_r² on the revolution minus the TSA's regular signal",
    )
    for cls in INDICATOR_DETECTORS:
        summary = (cls.__doc__ or "").strip().splitlines()[0].rstrip(".")
        register(cls.kind, cls, description=f"{summary} (TSA indicator)")

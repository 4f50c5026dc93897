"""The residual filter's design in the detector state, reused on restore only if it fits.

Designing the converged filter (the DARE, then the transfer function) takes
milliseconds per detector, which for a fleet of thousands of assets made the
server's start take minutes; everything else a restore does takes
microseconds. The design is therefore saved beside the AR model, with the
`~gearwatch.plugins.optimal_filter.kalman.DESIGN_VERSION` of its derivation
and a copy of the inputs it was derived from (AR coefficients, σᵥ², R).

On restore the saved design is used only if its version is the current one
and its inputs are bit for bit those of the model being restored; anything
else (an older state without a design, another derivation version, a model
or measurement noise that differs, a malformed entry) is logged at debug and
the design is recomputed. The saved design is a cache and never an
authority: the detector scores exactly as with a recomputed one.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError
from gearwatch.plugins.optimal_filter.kalman import DESIGN_VERSION, ResidualFilterDesign
from gearwatch.plugins.state_codec import decode_vector

__all__ = ["DesignInputs", "design_state", "stored_design"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DesignInputs:
    """What a residual filter design is derived from: the AR model and R."""

    ar_coefficients: NDArray[np.float64]
    innovation_variance: float
    measurement_noise: float

    def to_state(self) -> dict[str, Any]:
        """Plain JSON data (floats round-trip exactly through JSON)."""
        return {
            "ar_coefficients": [float(v) for v in self.ar_coefficients],
            "innovation_variance": float(self.innovation_variance),
            "measurement_noise": float(self.measurement_noise),
        }

    def bits(self) -> bytes:
        """The inputs' float64 bytes: equal bytes, equal derivation (−0.0 ≠ 0.0 here)."""
        scalars = [self.innovation_variance, self.measurement_noise]
        return np.concatenate([self.ar_coefficients, scalars]).astype("<f8").tobytes()


def design_state(design: ResidualFilterDesign, inputs: DesignInputs) -> dict[str, Any]:
    """The design as plain JSON data, with its derivation version and inputs.

    Examples
    --------
    >>> import numpy as np
    >>> from gearwatch.plugins.optimal_filter.kalman import companion_form
    >>> from gearwatch.plugins.optimal_filter.kalman import design_residual_filter
    >>> inputs = DesignInputs(np.array([-1.5, 0.8]), 1.0, 0.1)
    >>> design = design_residual_filter(companion_form(np.array([-1.5, 0.8]), 1.0, 0.1))
    >>> saved = design_state(design, inputs)
    >>> stored_design(saved, inputs) is not None
    True
    >>> stored_design(saved, DesignInputs(np.array([-1.5, 0.8]), 1.0, 0.2)) is None
    True
    """
    return {
        "version": DESIGN_VERSION,
        "inputs": inputs.to_state(),
        "gain": design.gain.tolist(),
        "numerator": design.numerator.tolist(),
        "denominator": design.denominator.tolist(),
    }


def stored_design(saved: Any, inputs: DesignInputs) -> ResidualFilterDesign | None:
    """The saved design if it was derived, by this derivation, from exactly ``inputs``.

    Returns ``None`` (and says why at debug level) when the design must be
    recomputed; never raises for a saved design that does not fit, since the
    model itself is intact.
    """
    try:
        reason = _mismatch(saved, inputs)
        design = None if reason else _decode(saved, inputs.ar_coefficients.shape[0])
    except StateError as exc:
        reason, design = f"it is malformed ({exc})", None
    if design is None:
        _log.debug("optimal_filter: not reusing the saved filter design: %s; recomputing", reason)
    return design


def _mismatch(saved: Any, inputs: DesignInputs) -> str | None:
    """Why ``saved`` does not belong to ``inputs`` under this derivation, or ``None``."""
    if saved is None:
        return "the state holds none (saved before designs were kept)"
    if not isinstance(saved, Mapping) or not isinstance(saved.get("inputs"), Mapping):
        raise StateError(f"expected a mapping with inputs, got {type(saved).__name__}")
    if saved.get("version") != DESIGN_VERSION:
        return f"derivation version {saved.get('version')!r}, current {DESIGN_VERSION}"
    if _decode_inputs(saved["inputs"]).bits() != inputs.bits():
        return "it was derived from another model or measurement noise"
    return None


def _decode_inputs(saved: Mapping[str, Any]) -> DesignInputs:
    """The inputs recorded with a saved design; `StateError` if malformed."""
    try:
        scalars = decode_vector([saved["innovation_variance"], saved["measurement_noise"]], 2)
        a = decode_vector(saved["ar_coefficients"])
    except KeyError as exc:
        raise StateError(f"inputs lack {exc}") from exc
    return DesignInputs(a, float(scalars[0]), float(scalars[1]))


def _decode(saved: Mapping[str, Any], order: int) -> ResidualFilterDesign:
    """The saved vectors, checked for length and finiteness; `StateError` if malformed."""
    try:
        return ResidualFilterDesign(
            gain=decode_vector(saved["gain"], order),
            numerator=decode_vector(saved["numerator"], order + 1),
            denominator=decode_vector(saved["denominator"], order + 1),
        )
    except KeyError as exc:
        raise StateError(f"the design lacks {exc}") from exc

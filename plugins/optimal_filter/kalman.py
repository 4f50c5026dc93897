"""Step 2 of the optimal filter: the AR model as a state space, and its Kalman filter.

The state is x(k) = [y(k), y(k−1), …, y(k−n+1)]ᵀ with the companion matrix

    A = [[−a₁, −a₂, …, −aₙ],
         [  1,   0, …,   0],
         [       …         ],
         [  0, …,   1,   0]],   C = [1, 0, …, 0],

so that C x(k) = y(k) and the first row of A is the AR recursion. (The paper's
A_d puts a₁ and a₂ in the places that belong to the other state ordering; with
its C_d = [1 0] the matrix must be the one above.) Process noise enters the first
state only, Q = σᵥ² e₁e₁ᵀ; the measurement noise R is configurable.

Two ways to run the filter are provided. `exact_residuals` is the textbook
per-sample recursion with the time-varying gain: the reference. Once the gain
has converged, the residual r(k) = y(k) − C x̂(k) is a fixed linear filter of y;
`SteadyStateResidualFilter` runs that filter with `scipy.signal.lfilter` and
carries its state from one block to the next, which is what the detector uses.

Designing that filter (`design_residual_filter`: the DARE for the converged
gain, then the transfer function) is the costly step, milliseconds against
microseconds for everything else a restart does; the design is therefore
saved with the detector and reused when `DESIGN_VERSION` and its inputs are
unchanged (`gearwatch.plugins.optimal_filter.design_cache`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import NDArray

__all__ = [
    "DESIGN_VERSION",
    "ResidualFilterDesign",
    "StateSpace",
    "SteadyStateResidualFilter",
    "companion_form",
    "design_residual_filter",
    "exact_residuals",
    "steady_state_gain",
]

DESIGN_VERSION = 1
"""Version of the derivation AR model → (K, b, a): `companion_form`, `steady_state_gain`
and `design_residual_filter`.

A saved design is reused only under the version it was derived with, so bump
this whenever any of the three changes what it computes (even in the last
bit): every saved design is then recomputed from its model on restore.
"""


@dataclass(frozen=True)
class StateSpace:
    """The AR model as (A, C, Q) plus the measurement noise variance R."""

    A: NDArray[np.float64]
    C: NDArray[np.float64]
    Q: NDArray[np.float64]
    R: float


def companion_form(a: NDArray[np.float64], sigma_v2: float, measurement_noise: float) -> StateSpace:
    """Build the companion-form state space of y(k) = −Σ aᵢ y(k−i) + v(k).

    Examples
    --------
    >>> import numpy as np
    >>> ss = companion_form(np.array([-1.5, 0.8]), 1.0, 0.1)
    >>> ss.A.tolist(), ss.C.tolist()
    ([[1.5, -0.8], [1.0, 0.0]], [[1.0, 0.0]])
    """
    n = a.shape[0]
    A = np.zeros((n, n))
    A[0, :] = -a
    A[1:, :-1] = np.eye(n - 1)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    Q = np.zeros((n, n))
    Q[0, 0] = sigma_v2
    return StateSpace(A=A, C=C, Q=Q, R=float(measurement_noise))


def _stationary_covariance(ss: StateSpace) -> NDArray[np.float64]:
    """Covariance of the state of the AR process itself: the filter's honest prior."""
    return np.asarray(scipy.linalg.solve_discrete_lyapunov(ss.A, ss.Q), dtype=np.float64)


def exact_residuals(
    y: NDArray[np.float64],
    ss: StateSpace,
    x0: NDArray[np.float64] | None = None,
    P0: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Residual r(k) = y(k) − C x̂(k|k) from the per-sample Kalman recursion.

    The reference implementation: predict, gain, update at every sample with
    the time-varying covariance. Slow (a Python loop); use it to check
    `SteadyStateResidualFilter` and as a benchmark baseline.

    Parameters
    ----------
    y : ndarray, shape (N,)
        Centred measurements.
    ss : StateSpace
        The model.
    x0, P0 : ndarray, optional
        Prior state and covariance; default zero and the process's stationary covariance.
    """
    n = ss.A.shape[0]
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=np.float64)
    P = _stationary_covariance(ss) if P0 is None else np.array(P0, dtype=np.float64)
    c = ss.C[0]
    r = np.empty_like(y, dtype=np.float64)
    for k, yk in enumerate(y):
        x = ss.A @ x
        P = ss.A @ P @ ss.A.T + ss.Q
        s = c @ P @ c + ss.R
        gain = P @ c / s
        x = x + gain * (yk - c @ x)
        P = P - np.outer(gain, c @ P)
        r[k] = yk - c @ x
    return r


def steady_state_gain(ss: StateSpace) -> NDArray[np.float64]:
    """The converged Kalman gain K (shape (n,)) from the discrete algebraic Riccati equation."""
    P = scipy.linalg.solve_discrete_are(ss.A.T, ss.C.T, ss.Q, np.array([[ss.R]]))
    c = ss.C[0]
    return np.asarray(P @ c / (c @ P @ c + ss.R), dtype=np.float64)


@dataclass(frozen=True)
class ResidualFilterDesign:
    """The converged filter derived from a `StateSpace`: what is costly to recompute.

    Attributes
    ----------
    gain : ndarray, shape (n,)
        The converged Kalman gain K.
    numerator, denominator : ndarray, shape (n + 1,)
        The residual filter r = (b / a) y, ``denominator[0] == 1``.
    """

    gain: NDArray[np.float64]
    numerator: NDArray[np.float64]
    denominator: NDArray[np.float64]


def design_residual_filter(ss: StateSpace) -> ResidualFilterDesign:
    """The converged gain K and the transfer function y → r it makes of the residual.

    With the gain fixed at K, x̂(k) = F x̂(k−1) + K y(k) with F = (I − KC)A,
    and r(k) = (1 − CK) y(k) − CF x̂(k−1): an IIR filter of order n.

    Examples
    --------
    >>> import numpy as np
    >>> design = design_residual_filter(companion_form(np.array([-1.5, 0.8]), 1.0, 0.1))
    >>> design.numerator.shape, design.denominator.shape, float(design.denominator[0])
    ((3,), (3,), 1.0)
    """
    gain = steady_state_gain(ss)
    n = ss.A.shape[0]
    F = (np.eye(n) - np.outer(gain, ss.C[0])) @ ss.A
    b, a = scipy.signal.ss2tf(F, gain[:, None], -ss.C @ F, np.array([[1.0 - ss.C[0] @ gain]]))
    return ResidualFilterDesign(
        gain=gain,
        numerator=np.asarray(b[0], dtype=np.float64),
        denominator=np.asarray(a, dtype=np.float64),
    )


class SteadyStateResidualFilter:
    """The converged Kalman filter as a linear filter y → r, with its state carried.

    Built from a `StateSpace` it designs itself (`design_residual_filter`);
    built from a `ResidualFilterDesign` it uses that design as given, which
    is how a restored detector skips the DARE. The filter runs in
    `scipy.signal.lfilter`'s direct form II transposed. ``zi`` is its state
    between blocks, saved with the detector so a restart continues seamlessly.
    """

    def __init__(self, source: StateSpace | ResidualFilterDesign) -> None:
        design = (
            source if isinstance(source, ResidualFilterDesign) else design_residual_filter(source)
        )
        self.design = design
        self.b: NDArray[np.float64] = design.numerator
        self.a: NDArray[np.float64] = design.denominator
        self.gain = design.gain
        self.zi: NDArray[np.float64] = np.zeros(max(len(self.a), len(self.b)) - 1)

    def __call__(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Filter the next stretch of centred samples, continuing from the last call."""
        r, self.zi = scipy.signal.lfilter(self.b, self.a, y, zi=self.zi)
        return np.asarray(r, dtype=np.float64)

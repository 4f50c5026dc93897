"""Benchmark 1: detector throughput on one core, against the per-sample Kalman loop.

Each built-in detector learns 64 healthy simulated revolutions (1200 samples
each), then scores blocks of 16 revolutions, as the server calls it after a
16-revolution message; the figure is revolutions per CPU second of the
process pinned to one core (``time.process_time``), the median of several
repeats.

The baseline is what a user without the steady-state filter would write: the
textbook Kalman recursion stepping through every sample with the 2×2 numpy
matrices of the AR(2) model (predict, gain, update, residual), then σ_r² per
revolution. It is `gearwatch.plugins.optimal_filter.exact_residuals`, the
project's reference implementation, run on the model the detector identified,
so both compute the same σ_r²; the benchmark checks that they agree once the
exact filter's gain has converged, so the ratio compares equal work.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from _fleet import SAMPLES_PER_REV, plugin_host, revolutions
from _machine import load_average, pinned
from numpy.typing import NDArray

from gearwatch.plugins import Detector
from gearwatch.plugins.optimal_filter import (
    ARModel,
    OptimalFilterDetector,
    StateSpace,
    companion_form,
    exact_residuals,
)

__all__ = ["run"]

BLOCK = 16
"""Revolutions per call, as after one 16-revolution message."""

DETECTORS = ("optimal_filter", "kurtosis", "cepstrum", "gear_health", "optimal_filter_residual")
TARGET_RATIO = 1000.0
"""optimal_filter must be at least this many times faster than the loop."""

_LEARN = 64
_MONITOR = 256


def _rate(step: Callable[[], int], seconds: float, *, warm: bool = True) -> float:
    """Revolutions per CPU second of ``step`` (which returns revolutions done).

    ``step`` runs at least once and until ``seconds`` of CPU time have passed;
    with ``warm`` one untimed call first fills caches and lazy imports.
    """
    if warm:
        step()
    done = 0
    start = time.process_time()
    while True:
        done += step()
        elapsed = time.process_time() - start
        if elapsed >= seconds:
            return done / elapsed


PARAMS: dict[str, dict[str, Any]] = {
    "gear_health": {"teeth": 20},
    "optimal_filter_residual": {"teeth": 20},
}
"""Parameters by detector: the simulated pinion's 20 teeth for those that use them
(gear_health's full indicator set; the mesh taken out of the residual)."""


def _detector(name: str, learn: NDArray[np.float64]) -> Detector:
    detector = plugin_host().create(name, PARAMS.get(name))
    detector.learn(learn)
    detector.finish_learning()
    return detector


def _scorer(detector: Detector, monitor: NDArray[np.float64]) -> Callable[[], int]:
    blocks = [monitor[i : i + BLOCK] for i in range(0, monitor.shape[0], BLOCK)]

    def step() -> int:
        for block in blocks:
            detector.score(block)
        return len(blocks) * BLOCK

    return step


def _state_space(detector: Detector) -> tuple[ARModel, StateSpace]:
    assert isinstance(detector, OptimalFilterDetector) and detector.model_ is not None
    model = detector.model_
    noise = detector.measurement_noise_ratio * model.sigma_v2
    return model, companion_form(model.a, model.sigma_v2, noise)


def _loop_scorer(model: ARModel, ss: StateSpace, block: NDArray[np.float64]) -> Callable[[], int]:
    def step() -> int:
        residual = exact_residuals((block - model.mean).ravel(), ss).reshape(block.shape)
        residual.var(axis=1)
        return int(block.shape[0])

    return step


def _agreement(
    detector: Detector, model: ARModel, ss: StateSpace, block: NDArray[np.float64]
) -> float:
    """Largest relative σ_r² difference, loop vs detector, after the loop's gain converged.

    A fresh detector state (zero filter memory) scores the same revolutions
    the loop filters from its stationary prior; the first revolution, where
    the two priors still differ, is left out.
    """
    state = detector.save_state()
    state["model"]["filter_state"] = [0.0] * len(state["model"]["filter_state"])
    fresh = plugin_host().create("optimal_filter")
    fresh.restore_state(state)
    fast = np.asarray(fresh.score(block).extras["residual_variance"])
    loop = exact_residuals((block - model.mean).ravel(), ss).reshape(block.shape).var(axis=1)
    return float(np.max(np.abs(loop[1:] - fast[1:]) / fast[1:]))


def run(*, quick: bool, cpu: int | None) -> dict[str, Any]:
    """Measure every detector and the loop; returns the figures and their ratios."""
    seconds, repeats = (0.3, 1) if quick else (1.5, 5)
    data = revolutions(_LEARN + _MONITOR).astype(np.float64)
    learn, monitor = data[:_LEARN], data[_LEARN:]
    out: dict[str, Any] = {
        "samples_per_rev": SAMPLES_PER_REV,
        "block_revolutions": BLOCK,
        "load_average_before": load_average(),
    }
    with pinned(cpu):
        detectors = {name: _detector(name, learn) for name in DETECTORS}
        model, ss = _state_space(detectors["optimal_filter"])
        loop_block = monitor[:BLOCK]
        rates: dict[str, list[float]] = {name: [] for name in (*DETECTORS, "kalman_loop")}
        for _ in range(repeats):
            for name, detector in detectors.items():
                rates[name].append(_rate(_scorer(detector, monitor), seconds))
            # one block of the loop takes about 0.3 s: time whole blocks only
            loop_step = _loop_scorer(model, ss, loop_block)
            rates["kalman_loop"].append(_rate(loop_step, 0.0, warm=False))
        agreement = _agreement(detectors["optimal_filter"], model, ss, loop_block)
    median = {name: statistics.median(values) for name, values in rates.items()}
    loop = median["kalman_loop"]
    out.update(
        {
            "pinned_cpu": cpu,
            "repeats": repeats,
            "revolutions_per_cpu_second": median,
            "all_repeats": rates,
            "ratio_vs_kalman_loop": {name: median[name] / loop for name in DETECTORS},
            "loop_vs_filter_max_relative_difference": agreement,
            "target_ratio": TARGET_RATIO,
            "load_average_after": load_average(),
        }
    )
    return out

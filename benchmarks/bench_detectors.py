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

**The default pipeline's budget** (issue #12): the whole server must serve
20,000 revolutions per CPU second, 50 µs a revolution for everything, of which
`PIPELINE_BUDGET_US` for the detectors. ``pipelines`` runs the detectors of
`DEFAULT_PIPELINE` (with its parameters: ``gear_health`` with ``teeth: auto``)
on each block in turn, as the server does, in blocks of 16 and of 8 (the
agent's batch at 1000 rpm), against the previous default (optimal_filter,
kurtosis, cepstrum, gear_health) in the same run.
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
from gearwatch.server.pipeline_config import DEFAULT_PIPELINE, DetectorSpec

__all__ = ["run"]

BLOCK = 16
"""Revolutions per call, as after one 16-revolution message."""

DETECTORS = ("optimal_filter", "kurtosis", "cepstrum", "gear_health", "optimal_filter_residual")
TARGET_RATIO = 1000.0
"""optimal_filter must be at least this many times faster than the loop."""

_LEARN = 64
_MONITOR = 256

PIPELINE_BUDGET_US = 25.0
"""µs a revolution the default pipeline's detectors may take, at blocks of 16, on one core."""

PIPELINE_BLOCKS = (16, 8)

PREVIOUS_DEFAULT = (
    DetectorSpec("optimal_filter", "optimal_filter"),
    DetectorSpec("kurtosis", "kurtosis"),
    DetectorSpec("cepstrum", "cepstrum"),
    DetectorSpec("gear_health", "gear_health"),
)
"""The default pipeline before issue #12: the same-run baseline of ``pipelines``."""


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


def _pipeline(specs: tuple[DetectorSpec, ...], learn: NDArray[np.float64]) -> list[Detector]:
    """The detectors of ``specs`` with their own parameters, learned on ``learn``."""
    detectors = []
    for spec in specs:
        detector = plugin_host().create(spec.plugin, dict(spec.params))
        detector.learn(learn)
        detector.finish_learning()
        detectors.append(detector)
    return detectors


def _pipeline_scorer(
    detectors: list[Detector], monitor: NDArray[np.float64], block: int
) -> Callable[[], int]:
    """Every detector scores each ``block``-revolution block in turn, as the server runs them."""
    blocks = [monitor[i : i + block] for i in range(0, monitor.shape[0], block)]

    def step() -> int:
        for rows in blocks:
            for detector in detectors:
                detector.score(rows)
        return len(blocks) * block

    return step


def _pipelines(
    learn: NDArray[np.float64], monitor: NDArray[np.float64], seconds: float, repeats: int
) -> dict[str, Any]:
    """µs a revolution of the default pipeline's detectors and of the previous default."""
    out: dict[str, Any] = {}
    for name, specs in (("default", DEFAULT_PIPELINE.detectors), ("previous", PREVIOUS_DEFAULT)):
        detectors = _pipeline(specs, learn)
        figures: dict[str, Any] = {"detectors": [spec.name for spec in specs]}
        for block in PIPELINE_BLOCKS:
            step = _pipeline_scorer(detectors, monitor, block)
            rate = statistics.median(_rate(step, seconds) for _ in range(repeats))
            figures[f"us_per_revolution_block_{block}"] = 1e6 / rate
        out[name] = figures
    default = out["default"]["us_per_revolution_block_16"]
    out["budget_us_per_revolution"] = PIPELINE_BUDGET_US
    out["target_met"] = default <= PIPELINE_BUDGET_US
    out["previous_vs_default"] = out["previous"]["us_per_revolution_block_16"] / default
    return out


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
        pipelines = _pipelines(learn, monitor, seconds, repeats)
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
            "pipelines": pipelines,
            "load_average_after": load_average(),
        }
    )
    return out

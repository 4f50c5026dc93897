"""A detector that computes nothing: the baseline pipeline of the server benchmarks.

A server whose every asset runs only this detector still decodes each frame,
stacks the block, saves and commits the pipeline state, updates the results
board and answers with an ack. Its revolutions per CPU second are therefore
the ceiling the transport, the store and the bookkeeping leave to the
detectors; the real pipeline measured in the same run, divided by it, says
what share of the server the detectors take.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gearwatch.plugins import Block, DetectorRegistry, DetectorResults, Phase, StateError, hookimpl

__all__ = ["NoopDetector", "gearwatch_register_detectors"]


class NoopDetector:
    """Learns nothing, scores every revolution 0 against a threshold of 1."""

    api_version = 2
    kind = "noop"

    def __init__(self) -> None:
        self._phase = Phase.LEARNING

    @property
    def phase(self) -> Phase:
        """LEARNING until `finish_learning`, then MONITORING."""
        return self._phase

    def learn(self, block: Block) -> None:
        """Take nothing in: there is no baseline to learn."""

    def finish_learning(self) -> DetectorResults:
        """Switch to monitoring; there are no learning scores to return."""
        self._phase = Phase.MONITORING
        return _results(0)

    def score(self, block: Block) -> DetectorResults:
        """Score 0 for each revolution, never flagged."""
        return _results(block.shape[0])

    def params(self) -> Mapping[str, Any]:
        """No parameters (the Detector protocol asks for them)."""
        return {}

    def save_state(self) -> dict[str, Any]:
        """Only the phase: the state a real detector saves is what the benchmark leaves out."""
        return {"version": 1, "detector": self.kind, "params": {}, "phase": self._phase.value}

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore the phase; raises `StateError` for anything else."""
        if state.get("version") != 1:
            raise StateError(f"noop: state version {state.get('version')!r}")
        self._phase = Phase(state.get("phase", Phase.LEARNING.value))


def _results(count: int) -> DetectorResults:
    return DetectorResults(
        phase=Phase.MONITORING,
        score=np.zeros(count),
        threshold=1.0,
        cdd=np.zeros(count, dtype=np.int8),
    )


@hookimpl
def gearwatch_register_detectors(register: DetectorRegistry) -> None:
    """Register ``noop``, through the same hook as every detector plugin."""
    register("noop", NoopDetector, description="computes nothing (benchmark baseline)")

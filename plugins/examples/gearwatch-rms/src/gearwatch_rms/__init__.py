"""An example third-party gearwatch detector: the RMS of each revolution.

It shows the whole of what a plugin needs: a detector (here built on
`gearwatch.plugins.DirectScoreDetector`, which supplies the learning phase,
the S_d = max · f_m rule and the saved state), a hook implementation that
registers it, and an entry point in the ``gearwatch`` group (pyproject.toml).
"""

from __future__ import annotations

import numpy as np

from gearwatch.plugins import Block, DetectorRegistry, DirectScoreDetector, Scores, hookimpl


class RmsDetector(DirectScoreDetector):
    """RMS of each revolution against S_d; ``fm`` as for the built-in detectors."""

    kind = "rms"

    def __init__(self, *, fm: float | None = None, remove_mean: bool = True) -> None:
        super().__init__(fm=fm)
        if not isinstance(remove_mean, bool):
            raise ValueError(f"remove_mean must be true or false, got {remove_mean!r}")
        self.remove_mean = remove_mean

    def _score(self, block: Block) -> Scores:
        centred = block - block.mean(axis=1, keepdims=True) if self.remove_mean else block
        rms = np.sqrt(np.mean(centred**2, axis=1))
        return rms, {"peak": np.abs(centred).max(axis=1)}


@hookimpl
def gearwatch_register_detectors(register: DetectorRegistry) -> None:
    """Register the ``rms`` detector."""
    register("rms", RmsDetector, description="RMS of each revolution (example plugin)")

"""``teeth: auto``: the tooth count read from the first learning window's TSA.

The mesh-dependent indicators (the residual and difference signals proper,
the energy ratio, the sideband level, FM0) need the mesh order, and a
gearbox's tooth counts are often unknown to whoever installs the sensor.
Every gear on the averaged shaft writes a comb of tones at its mesh order and
its harmonics into the TSA, and `~gearwatch.plugins.gear.mesh_estimate`
finds that comb when it is clear. `TeethProbe` holds the first ``window``
learning revolutions (a detector cannot compute a mesh-dependent indicator
before it knows the mesh), estimates the mesh order on their TSA, and hands
them back so the detector learns on them exactly as if the count had been
given. When the TSA has no clear comb the answer is None and the detector
runs on the indicators that need no tooth count, as without ``teeth``.

Memory: ``window`` revolutions while the first window fills (16 × 1,200
samples × 8 bytes = 154 kB at the defaults), nothing afterwards; they are
part of the detector's state only until then.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import StateError
from gearwatch.plugins.gear.mesh_estimate import MeshEstimate, estimate_mesh_order
from gearwatch.plugins.state_codec import decode_array, encode_array

__all__ = ["AUTO", "TeethProbe"]

AUTO = "auto"
"""The ``teeth`` value that asks for the estimate."""

_log = logging.getLogger(__name__)


class TeethProbe:
    """The first ``window`` revolutions, held until their TSA names the mesh order.

    Examples
    --------
    >>> n = np.arange(240)
    >>> comb = np.cos(2 * np.pi * 20 * n / 240) + 0.5 * np.cos(2 * np.pi * 40 * n / 240)
    >>> probe = TeethProbe(window=4, shaft_harmonics=10)
    >>> window, rest = probe.take(np.tile(comb, (6, 1)))
    >>> probe.resolved, probe.teeth, window.shape, rest.shape
    (True, 20, (4, 240), (2, 240))
    """

    def __init__(self, *, window: int, shaft_harmonics: int) -> None:
        self.window = window
        self.shaft_harmonics = shaft_harmonics
        self._rows: NDArray[np.float64] | None = None
        self.resolved = False
        self.teeth: int | None = None
        self.estimate: MeshEstimate | None = None

    def take(
        self, block: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64]]:
        """Hold rows until ``window`` are in; then resolve and return (those rows, the rest).

        Before the window is full the first item is None and the rest empty.
        """
        if self.resolved:
            return None, block
        held = block if self._rows is None else np.concatenate([self._rows, block])
        if held.shape[0] < self.window:
            self._rows = held.copy()
            return None, block[:0]
        window, rest = held[: self.window], held[self.window :]
        self._resolve(window)
        return window, rest

    def _resolve(self, window: NDArray[np.float64]) -> None:
        self.estimate = estimate_mesh_order(
            window.mean(axis=0), shaft_harmonics=self.shaft_harmonics
        )
        self.teeth = None if self.estimate is None else self.estimate.teeth
        self.resolved = True
        self._rows = None
        if self.estimate is None:
            _log.info(
                "teeth auto: no clear mesh comb in the first %d revolutions' TSA: "
                "the indicators that need no tooth count",
                self.window,
            )
        else:
            _log.info(
                "teeth auto: mesh order %d (tones at orders %s) from the first %d revolutions' TSA",
                self.teeth,
                ", ".join(map(str, self.estimate.harmonics)),
                self.window,
            )

    def state_dict(self) -> dict[str, Any]:
        """Whether resolved and to what; the held rows while not."""
        rows = None if self._rows is None else encode_array(self._rows)
        return {"resolved": self.resolved, "teeth": self.teeth, "rows": rows}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict` output; raises `StateError` if it is malformed."""
        try:
            resolved, teeth, rows = bool(state["resolved"]), state["teeth"], state["rows"]
        except (KeyError, TypeError) as exc:
            raise StateError(f"teeth auto: probe state is incomplete: {exc}") from exc
        if teeth is not None and (isinstance(teeth, bool) or not isinstance(teeth, int)):
            raise StateError(f"teeth auto: resolved teeth must be an integer, got {teeth!r}")
        held = None if rows is None else decode_array(rows)
        if held is not None and (resolved or held.ndim != 2 or held.shape[0] >= self.window):
            raise StateError(f"teeth auto: {held.shape} held rows do not fit the probe")
        self.resolved, self.teeth, self._rows = resolved, teeth, held
        self.estimate = None

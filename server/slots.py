"""A detector in a pipeline: its learning count, and, when binned, one baseline per operating bin.

A `DetectorSlot` feeds revolutions to one detector: to ``learn`` until it has
seen ``learn_revolutions``, then to ``score``. A `BinnedSlot` does the same per
operating bin (`gearwatch.server.operating_bins`): every bin has a detector of
its own, with its own learning count and threshold, and a revolution goes to
its bin's detector only. While a bin learns, its revolutions are learned on and
not scored, whatever the other bins know; a revolution of the ``unknown`` bin
(no speed or load where the binning needs one) is neither learned on nor scored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.detector import Block, Detector, DetectorResults, Phase, StateError
from gearwatch.plugins.spec import API_VERSION
from gearwatch.server.operating_bins import UNKNOWN_BIN, UNKNOWN_CODE, OperatingBins

__all__ = ["BinnedSlot", "DetectorSlot", "OperatingBaselines", "Scored"]


@dataclass(frozen=True)
class Scored:
    """Results of one detector for consecutive revolutions starting at ``first``.

    ``first`` counts revolutions over the asset's life (0 is the first ever
    learned), so a writer can map results back to files or sequence numbers.
    When the rows are not consecutive (the sensor-fault check took revolutions
    out, or the detector is binned) ``index`` holds each row's life revolution.
    ``bin`` is the operating bin whose baseline the rows were learned or scored
    with, None for a detector without operating bins.
    """

    detector: str
    first: int
    results: DetectorResults
    index: NDArray[np.int64] | None = None
    bin: str | None = None


def _scored(
    name: str, lives: NDArray[np.int64], results: DetectorResults, operating_bin: str | None
) -> Scored:
    """A `Scored` for rows at life revolutions ``lives`` (increasing); ``index`` only if gapped."""
    first = int(lives[0]) if lives.shape[0] else 0
    gapped = lives.shape[0] > 0 and int(lives[-1]) - first != lives.shape[0] - 1
    index = np.asarray(lives, dtype=np.int64) if gapped else None
    return Scored(name, first, results, index, operating_bin)


class DetectorSlot:
    """A detector in a pipeline, with its learning count and error count.

    ``operating_bin`` is set on the slot of one bin of a binned detector (its
    `Scored` carry it); a pipeline's own slots have None.
    """

    def __init__(
        self,
        name: str,
        plugin: str,
        detector: Detector,
        learn_revolutions: int,
        operating_bin: str | None = None,
    ) -> None:
        self.name = name
        self.plugin = plugin
        self.detector = detector
        self.learn_revolutions = learn_revolutions
        self.operating_bin = operating_bin
        self.learned = 0
        self.errors = 0
        self.last_error: str | None = None
        self._learned_at: list[int] = []  # life revolutions learned on (labels the fit's rows)

    @property
    def learning_progress(self) -> float:
        """Fraction of the learning period done (1.0 once monitoring)."""
        if self.detector.phase is Phase.MONITORING:
            return 1.0
        return min(self.learned / self.learn_revolutions, 1.0)

    def feed(
        self, block: Block, first: int, index: NDArray[np.int64] | None = None
    ) -> list[Scored]:
        """Learn on or score ``block``, whose first row is life revolution ``first``.

        ``index``, when given, is each row's life revolution (the rows are not
        consecutive: revolutions with sensor faults were taken out).
        """
        lives = first + np.arange(block.shape[0], dtype=np.int64) if index is None else index
        out: list[Scored] = []
        if self.detector.phase is Phase.LEARNING:
            take = min(self.learn_revolutions - self.learned, block.shape[0])
            if take > 0:
                self.detector.learn(block[:take])
                self.learned += take
                self._learned_at.extend(lives[:take].tolist())
            if self.learned < self.learn_revolutions:
                return out
            out.append(self._finish(int(lives[take - 1]) + 1 if take else first))
            block, lives = block[take:], lives[take:]
        if block.shape[0]:
            out.append(_scored(self.name, lives, self.detector.score(block), self.operating_bin))
        return out

    def _finish(self, end: int) -> Scored:
        """Fit the detector; its rows are labelled with the revolutions it learned on."""
        results = self.detector.finish_learning()
        learned_at, self._learned_at = self._learned_at, []
        if len(learned_at) == len(results):
            lives = np.asarray(learned_at, dtype=np.int64)
            return _scored(self.name, lives, results, self.operating_bin)
        # restored mid-learning: the revolutions before the restart are taken as consecutive
        return Scored(self.name, end - self.learned, results, bin=self.operating_bin)


BASELINES_KIND = "operating_bins"
"""The ``detector`` of an `OperatingBaselines` state: a plain detector's state is refused."""

BASELINES_STATE_VERSION = 1


def _groups(codes: NDArray[np.intp]) -> Iterator[tuple[int, NDArray[np.intp] | None]]:
    """Each bin code of ``codes`` with its rows; None for all rows (the usual one-bin block)."""
    first = int(codes[0])
    if bool((codes == first).all()):
        yield first, None
        return
    for code in np.unique(codes):
        yield int(code), np.flatnonzero(codes == code)


class OperatingBaselines:
    """One detector's baselines, one per operating bin: the detector a `BinnedSlot` holds.

    Each bin gets its own detector (built by ``factory`` when the bin sees its
    first revolution) in its own `DetectorSlot`, so it learns on its own
    ``learn_revolutions`` and fits its own threshold. Its `phase` is that of
    the bin of the last revolution (``learning`` for ``unknown``), which is
    what the detector's status and latest results stand for. It is fed by its
    slot only: ``learn``, ``finish_learning`` and ``score`` cannot route a
    revolution to its bin and raise `RuntimeError`.

    The `params` are the binned detector's own plus ``operating_bins`` (the
    edges), so the fingerprint of a stored baseline changes with the edges and
    a baseline is never applied to bins it was not learned for.
    """

    kind: ClassVar[str] = BASELINES_KIND
    api_version: ClassVar[int] = API_VERSION

    def __init__(
        self,
        name: str,
        plugin: str,
        bins: OperatingBins,
        factory: Callable[[], Detector],
        learn_revolutions: int,
    ) -> None:
        self.name = name
        self.plugin = plugin
        self.bins = bins
        self._factory = factory
        self._learn_revolutions = learn_revolutions
        spare = factory()  # builds one now: a bad parameter fails at start, not at a new bin
        own = getattr(spare, "params", None)
        self._params = {**(dict(own()) if callable(own) else {}), "operating_bins": bins.plain()}
        self._spare: Detector | None = spare
        self.slots: dict[int, DetectorSlot] = {}
        """The bins seen so far, by code: a bin never visited has no detector and no state."""
        self.active: int | None = None
        """The code of the last revolution's bin (None before the first)."""
        self.last_routed: dict[str, int] = {}
        """The last block's revolutions per bin label (``unknown`` included)."""

    def _slot(self, code: int) -> DetectorSlot:
        slot = self.slots.get(code)
        if slot is None:
            detector = self._spare if self._spare is not None else self._factory()
            self._spare = None
            slot = self._bin_slot(code, detector)
            self.slots[code] = slot
        return slot

    def _bin_slot(self, code: int, detector: Detector) -> DetectorSlot:
        label = self.bins.labels[code]
        return DetectorSlot(self.name, self.plugin, detector, self._learn_revolutions, label)

    @property
    def active_bin(self) -> str | None:
        """The label of the last revolution's bin (None before the first)."""
        return None if self.active is None else self.bins.label(self.active)

    @property
    def active_slot(self) -> DetectorSlot | None:
        """The last revolution's bin, None before the first or if it was ``unknown``."""
        return None if self.active is None else self.slots.get(self.active)

    @property
    def phase(self) -> Phase:
        """The phase of the last revolution's bin: ``learning`` for one not learned, or unknown."""
        slot = self.active_slot
        return Phase.LEARNING if slot is None else slot.detector.phase

    def evidence(self) -> Any:
        """The last revolution's bin's detector's evidence, with the bin named (None if none).

        The evidence store (`gearwatch.server.evidence`) asks the detector a
        slot holds; for a binned one that is this object, so it forwards.
        """
        slot = self.active_slot
        method = None if slot is None else getattr(slot.detector, "evidence", None)
        found = method() if callable(method) else None
        if found is None:
            return None
        return {**found, "operating_bin": self.active_bin}

    def progress(self) -> dict[str, float]:
        """Every bin's fraction of its learning period done (``unknown`` never learns)."""
        out = dict.fromkeys(self.bins.labels, 0.0)
        for code, slot in self.slots.items():
            out[self.bins.labels[code]] = slot.learning_progress
        return out

    def feed(self, block: Block, lives: NDArray[np.int64], codes: NDArray[np.intp]) -> list[Scored]:
        """Learn on or score each bin's rows with its own detector; the last row's bin comes last.

        ``lives`` is each row's life revolution and ``codes`` its bin
        (`OperatingBins.route`). The last revolution's bin's results come
        last, so a reader taking each detector's last row reads the current
        operating state's.
        """
        if not codes.shape[0]:
            return []
        groups = list(_groups(codes))
        self.active = int(codes[-1])
        self.last_routed = {
            self.bins.label(code): codes.shape[0] if rows is None else rows.shape[0]
            for code, rows in groups
        }
        out: list[Scored] = []
        for code, rows in sorted(groups, key=lambda g: g[0] == self.active):
            if code == UNKNOWN_CODE:
                continue
            part, at = (block, lives) if rows is None else (block[rows], lives[rows])
            out.extend(self._slot(code).feed(part, 0, at))
        return out

    # -- the Detector contract, as far as a set of baselines has it ----------------------

    def learn(self, block: Block) -> None:
        """Refused: only the slot knows each revolution's bin."""
        raise RuntimeError(f"{self.name}: a binned detector is fed by its BinnedSlot")

    def finish_learning(self) -> DetectorResults:
        """Refused: each bin finishes learning by itself."""
        raise RuntimeError(f"{self.name}: each operating bin finishes learning by itself")

    def score(self, block: Block) -> DetectorResults:
        """Refused: only the slot knows each revolution's bin."""
        raise RuntimeError(f"{self.name}: a binned detector is fed by its BinnedSlot")

    def params(self) -> dict[str, Any]:
        """The binned detector's resolved parameters and the ``operating_bins`` edges."""
        return {**self._params, "operating_bins": self.bins.plain()}

    def save_state(self) -> dict[str, Any]:
        """Each visited bin's learned count and detector state, by label, and the last bin."""
        return {
            "detector": BASELINES_KIND,
            "version": BASELINES_STATE_VERSION,
            "params": self.params(),
            "active": self.active_bin,
            "bins": {
                self.bins.labels[code]: {
                    "learned": slot.learned,
                    "state": slot.detector.save_state(),
                }
                for code, slot in sorted(self.slots.items())
            },
        }

    def restore_state(self, state: Mapping[str, Any]) -> None:
        """Restore every bin saved; `StateError` if the state is not of these bins.

        Nothing changes unless every bin restores: a state of a detector
        without bins, of other edges, or naming a bin these edges do not make
        is refused rather than read as another bin's baseline.
        """
        if state.get("detector") != BASELINES_KIND:
            raise StateError(
                f"{self.name}: the saved state ({state.get('detector')!r}) was learned without "
                "operating bins: re-learn the asset to keep a baseline per bin"
            )
        if state.get("version") != BASELINES_STATE_VERSION:
            raise StateError(f"{self.name}: operating-bins state version {state.get('version')!r}")
        params = state.get("params")
        saved = params.get("operating_bins") if isinstance(params, Mapping) else None
        if saved != self.bins.plain():
            raise StateError(
                f"{self.name}: the baselines were learned for operating bins {saved}, "
                f"configured are {self.bins.plain()}: re-learn the asset to change them"
            )
        codes = {label: code for code, label in enumerate(self.bins.labels)}
        active = state.get("active")
        if active is not None and active != UNKNOWN_BIN and active not in codes:
            raise StateError(f"{self.name}: unknown operating bin {active!r}")
        saved_bins = state.get("bins")
        if not isinstance(saved_bins, Mapping):
            raise StateError(f"{self.name}: the saved state holds no bins")
        slots: dict[int, DetectorSlot] = {}
        for label, entry in saved_bins.items():
            if label not in codes:
                raise StateError(f"{self.name}: unknown operating bin {label!r} in the saved state")
            slots[codes[label]] = self._restored(codes[label], entry)
        self.slots = slots
        self.active = None if active is None else codes.get(active, UNKNOWN_CODE)

    def _restored(self, code: int, entry: Any) -> DetectorSlot:
        """A fresh slot for bin ``code`` holding ``entry``'s learned count and state."""
        try:
            state, learned = entry["state"], int(entry["learned"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(
                f"{self.name}: bin {self.bins.labels[code]!r}: state is incomplete: {exc}"
            ) from exc
        slot = self._bin_slot(code, self._factory())
        slot.detector.restore_state(state)
        slot.learned = learned
        return slot


class BinnedSlot(DetectorSlot):
    """A detector kept per operating bin: its `detector` is the bins' `OperatingBaselines`.

    ``learned`` and `learning_progress` are the last revolution's bin's, like
    the phase, so a status or a metric of the slot describes the operating
    state the machine is in.
    """

    def __init__(
        self, name: str, plugin: str, baselines: OperatingBaselines, learn_revolutions: int
    ) -> None:
        super().__init__(name, plugin, baselines, learn_revolutions)
        self.baselines = baselines

    @property
    def bins(self) -> OperatingBins:
        """The slot's bin edges."""
        return self.baselines.bins

    @property
    def learning_progress(self) -> float:
        """The last revolution's bin's progress (0 before the first, or if it was unknown)."""
        slot = self.baselines.active_slot
        return 0.0 if slot is None else slot.learning_progress

    def feed(
        self, block: Block, first: int, index: NDArray[np.int64] | None = None
    ) -> list[Scored]:
        """Revolutions without their operating state: all of them fall in the ``unknown`` bin."""
        codes = np.full(block.shape[0], UNKNOWN_CODE, dtype=np.intp)
        return self.feed_binned(block, first, index, codes)

    def feed_binned(
        self,
        block: Block,
        first: int,
        index: NDArray[np.int64] | None,
        codes: NDArray[np.intp],
    ) -> list[Scored]:
        """Learn on or score each row with its bin's detector (``codes``: `OperatingBins.route`)."""
        lives = first + np.arange(block.shape[0], dtype=np.int64) if index is None else index
        try:
            return self.baselines.feed(block, lives, codes)
        finally:
            slot = self.baselines.active_slot
            self.learned = 0 if slot is None else slot.learned

"""Several indicators of one `~gearwatch.plugins.gear.signals.GearSignals` at once.

The functions of `gearwatch.plugins.gear.indicators` each validate their
input and take their own means, one numpy call at a time on one signal; a
detector that wants seven of them on a 1,200-sample TSA spends more in those
calls' fixed cost (≈ 1–3 µs each, some 60 of them) than in arithmetic. Here
the signals a set needs are stacked once, and each step (centring, squaring,
every mean, every ratio) is one call over all of them.

**The same numbers.** Every value is the very expression of its function in
`~gearwatch.plugins.gear.indicators` (the same operations on the same
operands, in the same order: a mean is ``np.add.reduce(x, axis=-1) / p`` of
each row, a ratio one IEEE division where the denominator is positive),
so the results are equal bit for bit, not merely close
(``tests/plugins/gear/test_indicator_set.py`` holds them equal on swept
signals). Definitions and sources stay in the functions' docstrings.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np
from numpy.typing import NDArray

from gearwatch.plugins.gear.signals import GearSignals

__all__ = ["SET_INDICATORS", "SET_INDICATOR_ORDER", "indicator_set"]

SET_INDICATOR_ORDER = (
    "fm0",
    "fm4",
    "m6a",
    "m8a",
    "energy_ratio",
    "sideband_level",
    "tsa_rms",
    "tsa_crest",
    "tsa_kurtosis",
    "residual_kurtosis",
    "residual_m2",
    "residual_m4",
)
"""The indicators `indicator_set` computes, in the order gear_health lists its values."""

SET_INDICATORS = frozenset(SET_INDICATOR_ORDER)
"""The indicators `indicator_set` computes (all those of one `GearSignals` without a transform)."""

_RESIDUAL, _DIFFERENCE, _TSA, _REGULAR = range(4)
"""Rows of the stack: centred moments of the first three are taken, RMS of the last three."""


def _stacked(arrays: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """``np.stack(arrays)`` of equal-shape arrays, without its general-purpose overhead."""
    out = np.empty((len(arrays), *arrays[0].shape))
    for i, array in enumerate(arrays):
        out[i] = array
    return out


def _mean(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """Means along the last axis, as `~gearwatch.plugins.gear.indicators` takes them."""
    means: NDArray[np.float64] = np.add.reduce(rows, axis=-1) / rows.shape[-1]
    return means


def indicator_set(
    signals: GearSignals, names: Collection[str], *, teeth: int | None
) -> dict[str, NDArray[np.float64]]:
    """The indicators ``names`` (from `SET_INDICATORS`) of each row of ``signals``.

    Parameters
    ----------
    signals : GearSignals
        The signals of a TSA block (`~gearwatch.plugins.gear.gear_signals`).
    names : collection of str
        Indicators wanted; ``fm0`` and ``sideband_level`` need ``teeth``.
    teeth : int or None
        The tooth count the signals were cut with.

    Returns
    -------
    dict
        Name → one value per row, equal bit for bit to the indicator's function.

    Examples
    --------
    >>> from gearwatch.plugins.gear import fm4, gear_signals
    >>> rng = np.random.default_rng(0)
    >>> s = gear_signals(rng.standard_normal((2, 64)), teeth=None, shaft_harmonics=2)
    >>> values = indicator_set(s, ["fm4", "tsa_crest"], teeth=None)
    >>> bool(np.array_equal(values["fm4"], fm4(s.difference)))
    True
    """
    wanted_names = frozenset(names)
    unknown = sorted(wanted_names - SET_INDICATORS)
    if unknown:
        raise ValueError(f"indicator_set: unknown indicators {unknown}")
    stack = _stacked((signals.residual, signals.difference, signals.tsa, signals.regular))
    moments = stack[:_REGULAR]  # centred moments of the residual, difference and TSA
    centred = moments - _mean(moments)[..., None]
    squared = centred * centred
    m2 = _mean(squared)
    fourth = squared * squared
    m4 = _mean(fourth)
    plain = stack[_DIFFERENCE:]  # RMS about zero of the difference, TSA and regular signals
    rms = np.sqrt(_mean(plain * plain))
    d_rms, tsa_rms, regular_rms = rms
    ratios: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {
        "fm4": (m4[_DIFFERENCE], m2[_DIFFERENCE] * m2[_DIFFERENCE]),
        "tsa_kurtosis": (m4[_TSA], m2[_TSA] * m2[_TSA]),
        "residual_kurtosis": (m4[_RESIDUAL], m2[_RESIDUAL] * m2[_RESIDUAL]),
        "energy_ratio": (d_rms, regular_rms),
        "tsa_crest": (np.maximum.reduce(np.abs(signals.tsa), axis=1), tsa_rms),
    }
    if wanted_names & {"m6a", "m8a"}:
        power = squared[_DIFFERENCE] * squared[_DIFFERENCE]
        cube = m2[_DIFFERENCE] * m2[_DIFFERENCE]
        power = power * squared[_DIFFERENCE]
        cube = cube * m2[_DIFFERENCE]
        ratios["m6a"] = (_mean(power), cube)
        if "m8a" in wanted_names:
            ratios["m8a"] = (_mean(power * squared[_DIFFERENCE]), cube * m2[_DIFFERENCE])
    if wanted_names & {"fm0", "sideband_level"}:
        if teeth is None:
            raise ValueError("indicator_set: fm0 and sideband_level need teeth")
        amplitude = signals.spectrum
        tsa = signals.tsa
        orders = signals.masks.mesh_orders
        ratios["fm0"] = (tsa.max(axis=1) - tsa.min(axis=1), amplitude[:, orders].sum(axis=1))
        sidebands = amplitude[:, teeth - 1] + amplitude[:, teeth + 1]
        ratios["sideband_level"] = (sidebands, np.sqrt(m2[_TSA]))
    wanted = [n for n in ratios if n in wanted_names]
    out: dict[str, NDArray[np.float64]] = {}
    if wanted:
        numerators = _stacked([ratios[n][0] for n in wanted])
        denominators = _stacked([ratios[n][1] for n in wanted])
        quotients = np.divide(
            numerators, denominators, out=np.zeros(numerators.shape), where=denominators > 0
        )
        out.update(zip(wanted, quotients, strict=True))
    out.update({"tsa_rms": tsa_rms, "residual_m2": m2[_RESIDUAL], "residual_m4": m4[_RESIDUAL]})
    return {n: out[n] for n in names}

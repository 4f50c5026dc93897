"""Hypothesis strategies for the ``admission`` and ``asset_budget`` sections of the server config.

Each value is drawn near the documented bounds (one below, at, one above),
far outside them, or of another YAML type (null, booleans, floats incl. NaN,
strings, lists, mappings), so a section is sometimes valid and often invalid
by exactly one key; unknown keys appear too.
"""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

from gearwatch.common.wire import MAX_SAMPLES_PER_REV, MIN_SAMPLES_PER_REV

__all__ = ["BOUNDS", "limit_sections"]

BOUNDS: dict[str, dict[str, tuple[int, int]]] = {
    "admission": {"max_assets": (1, 2**31 - 1), "max_assets_per_identity": (1, 2**31 - 1)},
    "asset_budget": {
        "memory_bytes": (1 << 20, 2**40),
        "state_bytes": (1 << 20, 2**40),
        "max_samples_per_rev": (MIN_SAMPLES_PER_REV, MAX_SAMPLES_PER_REV),
    },
}
"""Each key's documented integer range, both ends included."""

_OTHER = st.one_of(
    st.none(),
    st.booleans(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["16MiB", "1e6", "0x100000", "2000"]),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _values(low: int, high: int) -> st.SearchStrategy[Any]:
    edges = [low - 1, low, low + 1, high - 1, high, high + 1, 0, -1, 2**63, -(2**63) - 1, 2**70]
    return st.one_of(st.integers(low, high), st.sampled_from(edges), st.integers(), _OTHER)


def limit_sections(name: str) -> st.SearchStrategy[Any]:
    """A value for the top-level key ``name``: usually a mapping of its keys, sometimes not."""
    keys = BOUNDS[name]
    entries = st.fixed_dictionaries(
        {}, optional={k: _values(low, high) for k, (low, high) in keys.items()}
    )
    unknown = st.dictionaries(
        st.sampled_from(["max_asset", "memory", "x", "1"]), st.integers(), max_size=1
    )
    mapping = st.builds(lambda a, b: {**a, **b}, entries, st.one_of(st.just({}), unknown))
    return st.one_of(mapping, mapping, mapping, _OTHER)

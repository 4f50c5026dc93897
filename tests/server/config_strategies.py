"""Hypothesis strategies for YAML-ish configuration documents, shared by the config properties.

A document is a mapping whose keys come mostly from the real configuration
vocabulary (so the parsers go deep instead of stopping at the first unknown
key), with values of every YAML type: null, booleans, huge and negative
integers, NaN and infinite floats, strings that look like paths, addresses or
durations, lists, and nested mappings with non-string keys.
"""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

__all__ = ["SECTIONS", "documents", "single_values", "yaml_values"]

KEYS = (
    # server
    "grpc",
    "metrics",
    "state",
    "default_pipeline",
    "unknown_assets",
    "assets",
    "tls",
    "auth",
    "listen",
    "max_workers",
    "max_streams",
    "max_message_bytes",
    "hello_timeout_seconds",
    "path",
    "cert",
    "key",
    "client_ca",
    "tokens",
    "certificates",
    "identity",
    "token_file",
    "token_sha256",
    "admin",
    "detector_work",
    "workers",
    "deadline_seconds",
    # pipeline
    "learn_revolutions",
    "detectors",
    "name",
    "plugin",
    "params",
    "sensor_faults",
    "clip_fraction",
    "clip_min_samples",
    "flat_run_fraction",
    "flat_min_run",
    "tolerance",
    "min_levels",
    "missed_pulse",
    "pulse_window",
    "pulse_max_noise",
    "pulse_min_calibration",
    # agent
    "server",
    "asset",
    "agent_id",
    "source",
    "type",
    "framing",
    "samples_per_rev",
    "fs",
    "rpm",
    "batch",
    "revolutions",
    "max_latency_seconds",
    "buffer",
    "max_revolutions",
    "max_bytes",
    "fsync",
    "connect_timeout_seconds",
    "ca",
    "server_name",
    "gearbox-01",
    "optimal_filter",
)

TEXT_VALUES = (
    "127.0.0.1:50051",
    "[::1]:0",
    "localhost:99999",
    "unix:/tmp/x",
    "accept",
    "refuse",
    "optimal_filter",
    "kurtosis",
    "memory",
    "disk",
    "batch",
    "max",
    "realtime",
    "simulator",
    "",
    " ",
    "~",
    "~nobody_gearwatch/x",
    "../../etc",
    "a\x00b",
    "gb1\n",
    "é",
)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.integers(-3, 70_000),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(TEXT_VALUES),
    st.text(max_size=12),
)
keys = st.one_of(
    st.sampled_from(KEYS), st.sampled_from(KEYS), st.text(max_size=8), st.integers(), st.none()
)


def yaml_values(depth: int = 3) -> st.SearchStrategy[Any]:
    """Any YAML value, nested at most ``depth`` levels."""
    return st.recursive(
        scalars,
        lambda inner: st.one_of(
            st.lists(inner, max_size=4), st.dictionaries(keys, inner, max_size=5)
        ),
        max_leaves=depth * 6,
    )


SECTIONS: dict[str, tuple[str, ...]] = {
    "grpc": ("listen", "max_workers", "max_streams", "max_message_bytes", "hello_timeout_seconds"),
    "metrics": ("listen", "tls"),
    "state": ("path",),
    "tls": ("cert", "key", "client_ca", "ca", "server_name"),
    "auth": ("tokens", "certificates"),
    "detector_work": ("workers", "deadline_seconds"),
    "default_pipeline": ("learn_revolutions", "detectors", "sensor_faults"),
    "assets": ("gearbox-01", "gb", "0042", "bad id"),
    "sensor_faults": (
        "clip_fraction",
        "clip_min_samples",
        "flat_run_fraction",
        "flat_min_run",
        "tolerance",
        "min_levels",
        "missed_pulse",
        "pulse_window",
        "pulse_max_noise",
        "pulse_min_calibration",
    ),
    "source": ("type", "paths", "rate", "revolutions_per_day", "start_day", "seed"),
    "framing": ("samples_per_rev", "fs", "rpm"),
    "batch": ("revolutions", "max_latency_seconds"),
    "buffer": ("type", "path", "max_revolutions", "max_bytes", "fsync"),
}
"""The keys each section really reads, so a drawn section is mostly made of them."""

_texts = st.sampled_from(TEXT_VALUES)
_leaf = st.one_of(_texts, scalars, yaml_values(2))

PATHS = ("~nobody_gearwatch/x", "~", "a\x00b", "", "/", "..", "state.sqlite", "missing/ca.crt")
ADDRESSES = ("127.0.0.1:0", "[::1]:50051", "0.0.0.0:65536", "host:-1", ":80", "[zz]:1", "a:b:c")
_HINTS: dict[str, st.SearchStrategy[Any]] = {
    **dict.fromkeys(
        ("path", "cert", "key", "client_ca", "ca", "token_file"), st.sampled_from(PATHS)
    ),
    **dict.fromkeys(("listen", "server"), st.sampled_from(ADDRESSES)),
}
"""Values typical of a key, so each parser sees the hard cases of its own type often."""


@st.composite
def _section(draw: st.DrawFn, name: str) -> Any:
    """A value for key ``name``: usually a mapping over its own keys, one level deeper too."""
    own = SECTIONS.get(name)
    if own is None or draw(st.integers(0, 4)) == 0:
        hint = _HINTS.get(name)
        return draw(_leaf if hint is None else st.one_of(hint, hint, _leaf))
    out: dict[Any, Any] = {}
    own_keys = st.sampled_from(own)
    for key in draw(st.lists(st.one_of(own_keys, own_keys, own_keys, keys), max_size=5)):
        out[key] = draw(_section(key)) if isinstance(key, str) else draw(_leaf)
    return out


@st.composite
def _document(draw: st.DrawFn, top: tuple[str, ...]) -> Any:
    out: dict[Any, Any] = {}
    for key in draw(st.lists(st.one_of(st.sampled_from(top), keys), max_size=8)):
        out[key] = draw(_section(key)) if isinstance(key, str) else draw(_leaf)
    return out


@st.composite
def _one_section(draw: st.DrawFn, top: tuple[str, ...]) -> Any:
    key = draw(st.sampled_from(top))
    return {key: draw(_section(key))}


@st.composite
def single_values(draw: st.DrawFn, top: tuple[str, ...]) -> Any:
    """One or two values in one place: ``{section: {key: value, ...}}`` or ``{key: value}``.

    The search space is small enough for every key to meet the hard values of its
    type (two keys, because some sections need a pair, such as ``cert`` and ``key``);
    a full document rarely gets that far.
    """
    name = draw(st.sampled_from(top))
    own = SECTIONS.get(name)
    if own is None:
        return {name: draw(_typical(name))}
    chosen = draw(st.lists(st.sampled_from(own), min_size=1, max_size=2, unique=True))
    return {name: {key: draw(_typical(key)) for key in chosen}}


def _typical(key: str) -> st.SearchStrategy[Any]:
    hint = _HINTS.get(key)
    return _section(key) if hint is None else st.one_of(hint, _leaf)


def documents(top: tuple[str, ...]) -> st.SearchStrategy[Any]:
    """A mapping over ``top`` keys (plus strays), a single section, or now and then any value.

    Single sections matter: in a full document the first wrong section ends the
    parse, so the later sections' parsers would rarely see a value at all.
    """
    return st.one_of(_document(top), _one_section(top), _one_section(top), yaml_values(1))

"""The ``/metrics`` text of many assets, from each asset's lines rendered once per change.

Building the exposition of every asset at every scrape held the interpreter
≈ 0.25 s for 1,000 assets (every ingest thread waited meanwhile). The results
board therefore keeps, per asset, its sample lines of each family, rendered by
prometheus_client itself (so the text is exactly what ``generate_latest``
writes) when the asset's values change; a scrape only joins them under each
family's ``# HELP``/``# TYPE`` header. The rest of the registry (process, GC,
the latency histogram) is rendered as usual. Requests for OpenMetrics, or
for some names only (``name[]``), are served the classic way.
"""

from __future__ import annotations

import gzip
import urllib.parse
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest, make_wsgi_app
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.metrics_core import Metric
from prometheus_client.samples import Sample
from prometheus_client.utils import floatToGoString

__all__ = [
    "FamilyLines",
    "compose",
    "family_lines",
    "family_text",
    "headers",
    "metrics_app",
    "reference_lines",
]

FamilyLines = dict[str, str]
"""One asset's sample lines, by family name as exposed (``_total`` for counters)."""

_Environ = dict[str, Any]
_StartResponse = Callable[..., Any]
_WsgiApp = Callable[[_Environ, _StartResponse], Iterable[bytes]]


class _Given:
    """A collector of given families (what ``generate_latest`` walks)."""

    def __init__(self, families: Sequence[Metric]) -> None:
        self._families = families

    def collect(self) -> Sequence[Metric]:
        return self._families


def _split(text: str) -> list[tuple[str, str, str]]:
    """(family name, header lines, sample lines) of each family in ``text``, in order.

    A family starts at its ``# HELP`` line; sample lines never start with ``#``.
    """
    out: list[tuple[str, str, list[str]]] = []
    lines = text.splitlines(keepends=True)
    i = 0
    while i < len(lines):
        name = lines[i][len("# HELP ") :].split(" ", 1)[0]
        header, samples = lines[i] + lines[i + 1], []
        i += 2
        while i < len(lines) and not lines[i].startswith("#"):
            samples.append(lines[i])
            i += 1
        out.append((name, header, samples))
    return [(name, header, "".join(samples)) for name, header, samples in out]


def headers(families: Sequence[Metric]) -> list[tuple[str, str]]:
    """Each family's name and ``# HELP``/``# TYPE`` lines, in exposition order."""
    text = generate_latest(_Given(families)).decode()
    return [(name, header) for name, header, _ in _split(text)]


def family_lines(families: Sequence[Metric]) -> FamilyLines:
    """The sample lines of ``families`` (one asset's), by family name, as ``generate_latest``.

    Written here rather than by ``generate_latest`` (4 times slower: it also
    renders every header): the same sorted labels, escaping and value format
    (``floatToGoString``); a test holds the two equal byte for byte.
    """
    out: FamilyLines = {}
    for family in families:
        if family.samples:
            name = f"{family.name}_total" if family.type == "counter" else family.name
            out[name] = "".join(map(_sample_line, family.samples))
    return out


_go_float: Callable[[float], str] = floatToGoString
"""prometheus_client's value format (untyped there)."""


def _sample_line(sample: Sample) -> str:
    if not sample.labels:
        return f"{sample.name} {_go_float(sample.value)}\n"
    labels = ",".join(f'{k}="{_escape(v)}"' for k, v in sorted(sample.labels.items()))
    return f"{sample.name}{{{labels}}} {_go_float(sample.value)}\n"


def _escape(value: str) -> str:
    return value.replace("\\", r"\\").replace("\n", r"\n").replace('"', r"\"")


def reference_lines(families: Sequence[Metric]) -> FamilyLines:
    """`family_lines` as ``generate_latest`` writes them (what the tests compare with)."""
    text = generate_latest(_Given(families)).decode()
    return {name: samples for name, _, samples in _split(text) if samples}


def family_text(families: Sequence[Metric]) -> str:
    """``families`` as exposition text (headers and samples)."""
    return generate_latest(_Given(families)).decode()


def compose(
    heads: Sequence[tuple[str, str]],
    assets: Iterable[FamilyLines],
    names: frozenset[str] | None = None,
) -> str:
    """The text of every family (of ``names`` only, if given): its header, every asset's lines."""
    chunks: dict[str, list[str]] = {name: [] for name, _ in heads if names is None or name in names}
    for lines in assets:
        for name, text in lines.items():
            if name in chunks:
                chunks[name].append(text)
    return "".join(header + "".join(chunks[name]) for name, header in heads if name in chunks)


def metrics_app(
    registry: CollectorRegistry,
    board_text: Callable[[frozenset[str] | None], str],
    without_board: Callable[[], Any],
) -> _WsgiApp:
    """``/metrics``: the registry without the board (``without_board()`` context) + its text.

    ``?name[]=...`` (what a scraper of one family asks) is served here too,
    the board's families filtered by name: building every family to filter
    them afterwards is the cost this module exists to avoid.
    """
    classic = make_wsgi_app(registry)

    def app(environ: _Environ, start_response: _StartResponse) -> Iterable[bytes]:
        accept = environ.get("HTTP_ACCEPT", "")
        query = urllib.parse.parse_qs(environ.get("QUERY_STRING", ""))
        if "openmetrics" in accept or set(query) - {"name[]"}:
            served: Iterable[bytes] = classic(environ, start_response)
            return served
        names = frozenset(query["name[]"]) if "name[]" in query else None
        rest_of = registry if names is None else registry.restricted_registry(names)
        with without_board():
            rest = generate_latest(rest_of)
        body = board_text(names).encode() + rest
        response_headers = [("Content-Type", CONTENT_TYPE_LATEST)]
        if "gzip" in environ.get("HTTP_ACCEPT_ENCODING", ""):
            body = gzip.compress(body, compresslevel=1)
            response_headers.append(("Content-Encoding", "gzip"))
        start_response("200 OK", response_headers)
        return [body]

    return app

"""The status page a person reads, on the metrics port: ``/`` the fleet, ``/asset/ID`` one asset.

It is served by the metrics endpoint's own HTTP server
(`gearwatch.server.metrics_http`), so it has exactly the TLS and client
certificates of ``/metrics``, and its connection cap and read timeout.

It must stay cheap when Prometheus scrapes beside it, so no request does the
work:

* a background thread samples every `SAMPLE_SECONDS` = 10 s: the ingest's
  ``status()`` and the page's metric families by name, read from the
  endpoint's own ``/metrics?name[]=...`` exposition (in-process, no socket;
  `gearwatch.server.status_page_data`), which become one immutable
  `FleetSnapshot` and one point of each trend ring; at 1,000 assets of four
  detectors a sample costs 65–75 ms of CPU, the cost of two to five
  ``/metrics`` scrapes (``benchmarks/bench_status_page.py``): under 1 % of a
  core;
* a page is rendered from the current snapshot at most once per sample and
  kept: the fleet table per page number (a new sample drops them), and the
  `ASSET_PAGES_CACHED` = 32 asset pages last asked for, each re-rendered at
  most once per sample. An asset page decodes the asset's evidence ring (at
  most 4 MiB, `gearwatch.server.evidence`), so it too is rendered once per
  sample however often it is reloaded;
* the fleet table lists `ASSETS_PER_PAGE` = 200 assets a page (flagged first),
  with links to the next pages: about 190 kB a page at four detectors.

Every page is sent with a Content-Security-Policy that allows no script at
all (the pages have none), so even a text that escaped escaping could not run.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

from gearwatch.common.ids import check_asset_id
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.evidence import decode_records
from gearwatch.server.status_page_data import (
    METRIC_NAMES,
    FleetSnapshot,
    TrendStore,
    build_snapshot,
    parse_exposition,
    read_registry,
)
from gearwatch.server.status_page_html import asset_page, error_page, fleet_page

__all__ = [
    "ASSETS_PER_PAGE",
    "ASSET_PAGES_CACHED",
    "SAMPLE_SECONDS",
    "StatusPage",
    "StatusSource",
]

log = logging.getLogger(__name__)

SAMPLE_SECONDS = 10.0
"""Seconds between two samples of the fleet; the pages reload at the same pace."""

ASSETS_PER_PAGE = 200
"""Assets the fleet table lists per page."""

ASSET_PAGES_CACHED = 32
"""Rendered asset pages kept (the most recently asked for)."""

_HEADERS = [
    ("Cache-Control", "no-cache"),
    ("X-Content-Type-Options", "nosniff"),
    ("Content-Security-Policy", "default-src 'none'; style-src 'unsafe-inline'"),
]

_StartResponse = Callable[..., Any]
_Environ = dict[str, Any]


class StatusSource(Protocol):
    """What the page reads besides the registry (``gearwatch.server.ingest.Ingest`` is one)."""

    def status(self) -> list[AssetStatusData]:
        """Every served asset's phases, S_d and C_dd per detector."""
        ...

    def evidence(self, asset: str) -> list[bytes] | None:
        """The asset's evidence records as JSON (`gearwatch.server.evidence`); None if unknown."""
        ...


class _RejectedError(Exception):
    """A request the page answers with an error page: status line and message."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


class StatusPage:
    """The status pages as a WSGI app, with the sampling thread that feeds them.

    Parameters
    ----------
    registry : prometheus_client.CollectorRegistry
        Where severity, scores, last revolution and connection are read.
    version : str
        Shown in the heading.
    sample_seconds : float
        Seconds between samples (`SAMPLE_SECONDS`).
    per_page : int
        Assets per fleet page (`ASSETS_PER_PAGE`).
    trends : TrendStore or None
        The trend rings (None: a store with the default budget).
    """

    def __init__(
        self,
        registry: Any,
        *,
        version: str,
        sample_seconds: float = SAMPLE_SECONDS,
        per_page: int = ASSETS_PER_PAGE,
        trends: TrendStore | None = None,
    ) -> None:
        if not sample_seconds > 0 or per_page < 1:
            raise ValueError(
                f"sample_seconds must be > 0 and per_page >= 1, got {sample_seconds}, {per_page}"
            )
        self._read_metrics: Callable[[], Any] = lambda: read_registry(registry)
        self.version = version
        self.sample_seconds = sample_seconds
        self.per_page = per_page
        self.trends = trends or TrendStore()
        self._source: StatusSource | None = None
        self._snapshot = FleetSnapshot(taken=time.time(), generation=0, assets=())
        self._fleet: dict[int, bytes] = {}
        self._fleet_generation = -1
        self._assets: collections.OrderedDict[str, tuple[int, bytes]] = collections.OrderedDict()
        self._render_lock = threading.Lock()
        self._sample_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.renders = 0
        """Pages rendered so far (what the cache saves shows in tests and benchmarks)."""

    # -- sampling -----------------------------------------------------------------------------

    def read_metrics_from(self, exposition: Callable[[Sequence[str]], str]) -> None:
        """Read the values from ``exposition(names)``: the text ``/metrics?name[]=...`` serves.

        The metrics endpoint hands its own app in (`gearwatch.server.metrics_http`),
        so a sample costs what a filtered scrape costs, a tenth of collecting
        the registry; without it the registry is collected by name.
        """
        self._read_metrics = lambda: parse_exposition(exposition(METRIC_NAMES))

    def attach(self, source: StatusSource) -> None:
        """Read ``source`` from now on and start sampling it (the first sample at once)."""
        self._source = source
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="status-page", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the sampling thread; idempotent. The pages keep the last snapshot."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.sample()
            except Exception:  # a page must never take the server down
                log.exception("status page: sampling failed")
            self._stop.wait(self.sample_seconds)

    def sample(self) -> FleetSnapshot:
        """Take one sample now: a new snapshot and one point of every trend."""
        source = self._source
        rows = [] if source is None else source.status()
        with self._sample_lock:
            snapshot = build_snapshot(
                rows,
                self._read_metrics(),
                taken=time.time(),
                generation=self._snapshot.generation + 1,
            )
            self.trends.add(snapshot)
            self._snapshot = snapshot
        return snapshot

    @property
    def snapshot(self) -> FleetSnapshot:
        """The latest sample."""
        return self._snapshot

    # -- pages --------------------------------------------------------------------------------

    def fleet(self, page: int = 1) -> bytes:
        """The fleet table's ``page`` (from 1), rendered at most once per sample."""
        snapshot = self._snapshot
        pages = max(1, -(-len(snapshot.assets) // self.per_page))
        if not 1 <= page <= pages:
            raise _RejectedError("404 Not Found", f"no page {page}: the fleet table has {pages}")
        with self._render_lock:
            if self._fleet_generation != snapshot.generation:
                self._fleet, self._fleet_generation = {}, snapshot.generation
            body = self._fleet.get(page)
            if body is None:
                body = fleet_page(
                    snapshot,
                    version=self.version,
                    page=page,
                    per_page=self.per_page,
                    refresh=self.sample_seconds,
                )
                self._fleet[page] = body
                self.renders += 1
        return body

    def asset(self, asset: str) -> bytes:
        """``asset``'s page, rendered at most once per sample; `_RejectedError` if unknown."""
        snapshot = self._snapshot
        view = snapshot.find(asset)
        if view is None:
            raise _RejectedError("404 Not Found", f"no asset {asset!r} on this server")
        with self._render_lock:
            kept = self._assets.get(asset)
            if kept is not None and kept[0] == snapshot.generation:
                self._assets.move_to_end(asset)
                return kept[1]
            source = self._source
            raw = None if source is None else source.evidence(asset)
            records = None if raw is None else _decoded(asset, raw)
            body = asset_page(
                view,
                self.trends.trend(asset),
                records,
                version=self.version,
                taken=snapshot.taken,
                refresh=self.sample_seconds,
                sample_seconds=self.sample_seconds,
            )
            self.renders += 1
            self._assets[asset] = (snapshot.generation, body)
            self._assets.move_to_end(asset)
            while len(self._assets) > ASSET_PAGES_CACHED:
                self._assets.popitem(last=False)
        return body

    def handles(self, path: str) -> bool:
        """Whether ``path`` is one of the page's: ``/`` or ``/asset/...``."""
        return path == "/" or path.startswith("/asset/")

    def __call__(self, environ: _Environ, start_response: _StartResponse) -> Iterable[bytes]:
        """Serve ``/`` (``?page=N``) and ``/asset/ID`` as HTML; errors as small HTML pages."""
        try:
            if environ.get("REQUEST_METHOD") != "GET":
                start_response("405 Method Not Allowed", [("Allow", "GET")])
                return [b""]
            body = self._route(environ)
            status = "200 OK"
        except _RejectedError as rejected:
            status, body = rejected.status, error_page(rejected.status, str(rejected))
        start_response(
            status,
            [
                ("Content-Type", "text/html; charset=utf-8"),
                ("Content-Length", str(len(body))),
                *_HEADERS,
            ],
        )
        return [body]

    def _route(self, environ: _Environ) -> bytes:
        path = _path(environ)
        if path == "/":
            return self.fleet(_page_number(environ.get("QUERY_STRING", "")))
        asset = path.removeprefix("/asset/")
        try:
            check_asset_id(asset)
        except ValueError as exc:
            raise _RejectedError("400 Bad Request", str(exc)) from None
        return self.asset(asset)


def _path(environ: _Environ) -> str:
    """PATH_INFO as text: WSGI hands it over as latin-1-decoded bytes of the UTF-8 path."""
    raw = str(environ.get("PATH_INFO", ""))
    try:
        return raw.encode("latin-1").decode("utf-8", "replace")
    except UnicodeEncodeError:
        return raw


def _page_number(query: str) -> int:
    values = urllib.parse.parse_qs(query).get("page")
    if not values:
        return 1
    text = values[-1]
    if not text.isascii() or not text.isdigit() or len(text) > 9:
        raise _RejectedError(
            "400 Bad Request", f"page must be a positive integer, got {text[:32]!r}"
        )
    return int(text)


def _decoded(asset: str, raw: list[bytes]) -> list[dict[str, Any]] | None:
    """The evidence records as dicts; None (logged) if they cannot be read."""
    try:
        return decode_records(raw)
    except (ValueError, json.JSONDecodeError):
        log.exception("status page: asset %s: evidence records unreadable", asset)
        return None

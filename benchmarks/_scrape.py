"""Reading the server's ``/metrics`` as Prometheus would, from a benchmark.

Two uses: a scraper thread that polls one family while the fleet streams (to
check that a result is on ``/metrics`` by the time its ack arrives), and
bucket quantiles of the server's own ``gearwatch_processing_latency_seconds``
histogram between two scrapes.
"""

from __future__ import annotations

import threading
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field

from prometheus_client.parser import text_string_to_metric_families

__all__ = ["Scrape", "Scraper", "bucket_quantile", "fetch", "histogram_buckets"]

_TIMEOUT_SECONDS = 30.0


def fetch(url: str, names: tuple[str, ...] = ()) -> tuple[str, float]:
    """The exposition text (only the ``names`` families if given) and the seconds it took."""
    if names:
        url += "?" + urllib.parse.urlencode([("name[]", n) for n in names])
    started = time.monotonic()
    with urllib.request.urlopen(url, timeout=_TIMEOUT_SECONDS) as response:
        text: str = response.read().decode()
    return text, time.monotonic() - started


def histogram_buckets(text: str, name: str) -> dict[float, float]:
    """Cumulative counts by upper bound ``le`` of histogram ``name`` in ``text``."""
    buckets: dict[float, float] = {}
    for family in text_string_to_metric_families(text):
        if family.name != name:
            continue
        for sample in family.samples:
            if sample.name == f"{name}_bucket":
                buckets[float(sample.labels["le"])] = sample.value
    return buckets


def bucket_quantile(
    before: dict[float, float], after: dict[float, float], quantile: float
) -> float | None:
    """Upper bound of the bucket holding ``quantile`` of what was observed between two scrapes."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    if not counts or counts[-1] <= 0:
        return None
    for bound, count in zip(bounds, counts, strict=True):
        if count >= quantile * counts[-1]:
            return bound
    return bounds[-1]


@dataclass(frozen=True)
class Scrape:
    """One poll: when it started and ended (monotonic), and the values per asset."""

    started: float
    ended: float
    values: dict[str, float]


@dataclass
class Scraper:
    """Polls one per-asset gauge family every ``interval`` seconds in a thread, until stopped."""

    url: str
    family: str
    interval: float = 0.5
    scrapes: list[Scrape] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        """Begin polling."""
        self._thread = threading.Thread(target=self._loop, name="scraper", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop polling and wait for the last scrape (bounded by the fetch timeout)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * _TIMEOUT_SECONDS)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            started = time.monotonic()
            text, _ = fetch(self.url, (self.family,))
            ended = time.monotonic()
            values = {
                sample.labels["asset"]: sample.value
                for family in text_string_to_metric_families(text)
                for sample in family.samples
                if sample.name == self.family
            }
            self.scrapes.append(Scrape(started, ended, values))

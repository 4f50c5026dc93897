"""The status page's HTML: the fleet table, an asset's page, and the error pages.

Server-rendered, one self-contained document per page (inline CSS, inline
SVG charts from `gearwatch.server.status_page_svg`), no script: the page
reloads itself with a meta refresh. Every text that comes from outside the
code (asset ids, detector and plugin names, evidence fields) goes through
`html.escape`, in attributes and in text alike.

Size: a table row is about 0.25 kB per detector, so a page of
`gearwatch.server.status_page.ASSETS_PER_PAGE` = 200 assets of four
detectors is about 190 kB (``benchmarks/bench_status_page.py``); an asset
page is a few charts of at most
`gearwatch.server.status_page_svg.MAX_LINE_POINTS` vertices a line, about
130 kB with a full evidence ring.
"""

from __future__ import annotations

import html
import math
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gearwatch.server.status_page_data import AssetView, DetectorView, FleetSnapshot, Trend
from gearwatch.server.status_page_svg import Line, Marks, line_chart

__all__ = ["asset_page", "error_page", "fleet_page"]

_STYLE = """
body { font-family: sans-serif; margin: 1em 2em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #bbb; padding: 2px 8px; text-align: left; }
th { background: #e8e8e8; }
td { white-space: nowrap; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.alarm td { background: #f4b6b6; }
tr.warn td { background: #fde9a8; }
tr.ok td { background: #ffffff; }
.muted { color: #666; }
nav a { margin-right: 1em; }
h2 { margin-top: 1.5em; }
"""

_SCORE, _THRESHOLD, _FLAG = "#1f5fbf", "#d62728", "#c00000"
_TSA, _RESIDUAL, _DIFFERENCE, _ORDERS = "#1f5fbf", "#2e8b57", "#8b4513", "#1f5fbf"


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _number(value: float | None, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value:.{digits}g}"


def _when(timestamp: float | None, now: float) -> str:
    if timestamp is None:
        return "–"
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(timestamp))
    age = max(0.0, now - timestamp)
    if age < 120:
        ago = f"{age:.0f} s ago"
    elif age < 7200:
        ago = f"{age / 60:.0f} min ago"
    elif age < 172800:
        ago = f"{age / 3600:.0f} h ago"
    else:
        ago = f"{age / 86400:.0f} days ago"
    return f"{stamp} ({ago})"


def _connection(view: AssetView) -> str:
    if view.connected is None:
        return "–"
    return "connected" if view.connected else "not connected"


def _document(title: str, body: Sequence[str], *, refresh: float | None) -> bytes:
    meta = (
        "" if refresh is None else f'<meta http-equiv="refresh" content="{max(1, round(refresh))}">'
    )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta name="viewport" content="width=device-width">{meta}'
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    ).encode("utf-8")


def _row_class(view: AssetView) -> str:
    return ("alarm", "warn", "ok")[view.tier]


def _phase(d: DetectorView) -> str:
    if d.phase == "learning":
        return f"learning {100 * d.learning_progress:.0f} %"
    return d.phase


def _detector_cells(d: DetectorView) -> str:
    return (
        f"<td>{_e(d.name)}</td><td>{_e(_phase(d))}</td>"
        f'<td class="num">{d.cdd}</td><td class="num">{_number(d.severity, 3)}</td>'
        f'<td class="num">{_number(d.score)}</td><td class="num">{_number(d.threshold)}</td>'
    )


_DETECTOR_HEADERS = "<th>detector</th><th>phase</th><th>C_dd</th><th>severity</th>"
_DETECTOR_HEADERS += "<th>score</th><th>S_d</th>"


def _fleet_rows(view: AssetView, now: float) -> list[str]:
    css = _row_class(view)
    link = "asset/" + urllib.parse.quote(view.asset, safe="")
    detectors = view.detectors or (None,)
    span = f' rowspan="{len(detectors)}"' if len(detectors) > 1 else ""
    head = (
        f'<td{span}><a href="{_e(link)}">{_e(view.asset)}</a></td>'
        f"<td{span}>{_e(_connection(view))}</td>"
        f"<td{span}>{_e(_when(view.last_revolution, now))}</td>"
        f'<td{span} class="num">{view.revolutions}</td>'
    )
    rows = []
    for i, d in enumerate(detectors):
        cells = (
            '<td colspan="6" class="muted">no detector</td>' if d is None else _detector_cells(d)
        )
        rows.append(
            f'<tr class="{css}" data-asset="{_e(view.asset)}">{head if i == 0 else ""}{cells}</tr>'
        )
    return rows


def fleet_page(
    snapshot: FleetSnapshot,
    *,
    version: str,
    page: int,
    per_page: int,
    refresh: float,
) -> bytes:
    """The fleet table: one row per asset and detector, flagged assets first, one page of them.

    ``page`` counts from 1 and must be within the snapshot's pages (the caller
    checks); the page says which assets of how many it lists.
    """
    total = len(snapshot.assets)
    pages = max(1, math.ceil(total / per_page))
    first = (page - 1) * per_page
    shown = snapshot.assets[first : first + per_page]
    now = snapshot.taken
    body = [
        f"<h1>gearwatch {_e(version)}: fleet status</h1>",
        f'<p>{total} assets, <strong id="flagged">{snapshot.flagged} flagged</strong> '
        f"(C_dd = 1 on the last revolution). Sampled {_e(_when(now, now))}; "
        f"this page reloads every {round(refresh)} s. "
        '<a href="/metrics">Metrics</a> for Prometheus.</p>',
    ]
    if total > per_page:
        body.append(_pager(page, pages, first, len(shown), total))
    if not shown:
        body.append("<p>No asset yet: the table fills as agents connect.</p>")
    else:
        body.append(
            '<table id="fleet"><thead><tr><th>asset</th><th>connection</th>'
            f"<th>last revolution</th><th>revolutions</th>{_DETECTOR_HEADERS}</tr></thead><tbody>"
        )
        for view in shown:
            body.extend(_fleet_rows(view, now))
        body.append("</tbody></table>")
    body.append(
        '<p class="muted">Red: a detector flags the last revolution (C_dd = 1); '
        "yellow: severity at or above 0.75 (warning). Connection “–”: this server "
        "exposes no per-asset connection state.</p>"
    )
    return _document(f"gearwatch: {snapshot.flagged} flagged", body, refresh=refresh)


def _pager(page: int, pages: int, first: int, count: int, total: int) -> str:
    links = []
    if page > 1:
        links.append(f'<a href="?page={page - 1}">previous</a>')
    if page < pages:
        links.append(f'<a href="?page={page + 1}">next</a>')
    return (
        f"<nav>Assets {first + 1}–{first + count} of {total} (page {page} of {pages}, "
        f"flagged first). {' '.join(links)}</nav>"
    )


# -- an asset's page --------------------------------------------------------------------------


def _trend_chart(name: str, trend: Trend, now: float) -> str:
    score, threshold, cdd = trend.series[name]
    ago = trend.times - now
    unit = "seconds"
    if ago.size and float(np.nanmin(ago)) < -120:
        ago, unit = ago / 60.0, "minutes"
    s, t = score.astype(np.float64), threshold.astype(np.float64)
    flagged = cdd == 1
    both = np.concatenate([s, t])
    finite = both[np.isfinite(both) & (both > 0)]
    log_y = bool(finite.size) and float(finite.max()) > 100 * float(finite.min())
    return line_chart(
        [Line("score", ago, s, _SCORE), Line("S_d", ago, t, _THRESHOLD, dashed=True)],
        marks=[Marks("C_dd = 1", ago[flagged], s[flagged], _FLAG)],
        x_label=f"{unit} before the last sample",
        y_label=f"{name}: score against S_d" + (" (log scale)" if log_y else ""),
        log_y=log_y,
        title=f"{name} trend",
    )


def _life_trend_chart(record: Mapping[str, Any]) -> str:
    revolution = record.get("revolution") or []
    score, threshold = record.get("score") or [], record.get("threshold") or []
    cdd = record.get("cdd") or []
    flagged = [i for i, c in enumerate(cdd) if c == 1 and i < len(score)]
    name = str(record.get("detector", ""))
    return line_chart(
        [
            Line("score", revolution, score, _SCORE),
            Line("S_d", revolution, threshold, _THRESHOLD, dashed=True),
        ],
        marks=[
            Marks(
                "C_dd = 1",
                [revolution[i] for i in flagged],
                [score[i] for i in flagged],
                _FLAG,
            )
        ],
        x_label="life revolution",
        y_label=f"{name}: score against S_d since the server started",
        title=f"{name} life trend",
        height=220,
    )


def _latest_tsa(flags: Sequence[Mapping[str, Any]]) -> Mapping[str, Any] | None:
    """The most recent flag record whose evidence holds a TSA (``kind: "tsa"``)."""
    for record in reversed(flags):
        evidence: object = record.get("evidence")
        if isinstance(evidence, Mapping) and evidence.get("kind") == "tsa" and evidence.get("tsa"):
            found: Mapping[str, Any] = record
            return found
    return None


def _evidence_charts(record: Mapping[str, Any]) -> list[str]:
    evidence: Mapping[str, Any] = record["evidence"]
    tsa = list(evidence.get("tsa") or [])
    count = len(tsa)
    angle = [360.0 * i / count for i in range(count)]
    out = [
        f"<h3>Synchronous average (TSA) of {_e(record.get('detector'))}, revolution "
        f"{_e(record.get('evidence_revolution'))}</h3>",
        line_chart(
            [Line("TSA", angle, tsa, _TSA)],
            x_label="shaft angle from the once-per-revolution mark (degrees)",
            y_label="TSA",
            title="TSA",
            height=200,
        ),
    ]
    for key, label, colour in (
        ("residual", "residual", _RESIDUAL),
        ("difference", "difference signal", _DIFFERENCE),
    ):
        values = list(evidence.get(key) or [])
        if values:
            out.append(
                line_chart(
                    [Line(label, angle[: len(values)], values, colour)],
                    x_label="shaft angle (degrees)",
                    y_label=label,
                    title=label,
                    height=160,
                )
            )
    orders = list(evidence.get("orders") or [])
    if orders:
        mesh = [int(o) for o in evidence.get("mesh_orders") or [] if int(o) < len(orders)]
        out += [
            "<h3>Order spectrum of that TSA</h3>",
            line_chart(
                [Line("amplitude", list(range(len(orders))), orders, _ORDERS, width=1.0)],
                marks=[Marks("mesh harmonics", mesh, [orders[o] for o in mesh], _THRESHOLD)],
                x_label="order (cycles per shaft revolution)",
                y_label="amplitude (log scale)",
                log_y=True,
                title="order spectrum",
            ),
        ]
    return out


def _flag_table(flags: Sequence[Mapping[str, Any]], now: float) -> list[str]:
    latest: dict[str, Mapping[str, Any]] = {}
    for record in flags:
        latest[str(record.get("detector"))] = record
    rows = [
        '<table id="flags"><thead><tr><th>detector</th><th>when</th><th>revolution</th>'
        "<th>score</th><th>S_d</th><th>severity</th><th>evidence</th></tr></thead><tbody>"
    ]
    for name, r in sorted(latest.items()):
        stamp = r.get("timestamp")
        evidence = r.get("evidence")
        kind = evidence.get("kind", "kept") if isinstance(evidence, Mapping) else None
        what = kind or r.get("evidence_omitted") or "none"
        rows.append(
            f"<tr><td>{_e(name)}</td><td>{_e(_when(_float(stamp), now))}</td>"
            f'<td class="num">{_e(r.get("revolution"))}</td>'
            f'<td class="num">{_number(_float(r.get("score")))}</td>'
            f'<td class="num">{_number(_float(r.get("threshold")))}</td>'
            f'<td class="num">{_number(_float(r.get("severity")), 3)}</td><td>{_e(what)}</td></tr>'
        )
    rows.append("</tbody></table>")
    return rows


def _float(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _evidence_section(records: Sequence[Mapping[str, Any]] | None, now: float) -> list[str]:
    out = ["<h2>Latest alarm evidence</h2>"]
    if records is None:
        return [*out, "<p>No evidence is kept for this asset.</p>"]
    summary = next((r for r in records if r.get("type") == "summary"), {})
    flags = [r for r in records if r.get("type") == "flag"]
    trends = [r for r in records if r.get("type") == "trend"]
    out.append(
        f"<p>{_e(summary.get('flagged', 0))} flagged revolutions since the server started, "
        f"{len(flags)} records kept in memory (at most {_e(summary.get('max_records', '–'))}, "
        f"one per detector every {_e(summary.get('capture_every', '–'))} revolutions); "
        "<code>gearwatch inspect</code> writes them with the plots.</p>"
    )
    if flags:
        out += _flag_table(flags, now)
        tsa = _latest_tsa(flags)
        out += (
            _evidence_charts(tsa)
            if tsa is not None
            else [
                "<p>No TSA evidence among the kept records (this asset's detectors give none).</p>"
            ]
        )
    else:
        out.append(
            "<p>No flagged revolution recorded: nothing alarmed since the server started.</p>"
        )
    for record in trends:
        out.append(_life_trend_chart(record))
    return out


def asset_page(
    view: AssetView,
    trend: Trend | None,
    records: Sequence[Mapping[str, Any]] | None,
    *,
    version: str,
    taken: float,
    refresh: float,
    sample_seconds: float,
) -> bytes:
    """One asset: its detectors, the score/S_d trend per detector, and its latest evidence.

    ``records`` are the asset's decoded evidence records
    (`gearwatch.server.evidence`), None if the server keeps none for it;
    ``trend`` is None when the asset has no trend ring (over the cap).
    """
    body = [
        '<nav><a href="../">fleet</a><a href="../metrics">metrics</a></nav>',
        f"<h1>{_e(view.asset)}</h1>",
        f"<p>Connection: {_e(_connection(view))}; last revolution "
        f"{_e(_when(view.last_revolution, taken))}; "
        f"{view.revolutions} revolutions over its life; committed sequence "
        f"{_e('–' if view.committed_sequence is None else view.committed_sequence)}.</p>",
        f'<table id="detectors"><thead><tr>{_DETECTOR_HEADERS}</tr></thead><tbody>',
    ]
    for d in view.detectors:
        row = "alarm" if d.cdd == 1 else ("warn" if (d.severity or 0) >= 0.75 else "ok")
        body.append(f'<tr class="{row}">{_detector_cells(d)}</tr>')
    body.append("</tbody></table>")
    body.append(f"<h2>Score against S_d, sampled every {sample_seconds:g} s</h2>")
    if trend is None or trend.times.shape[0] == 0:
        body.append(
            "<p>No trend for this asset yet (the first sample is due, or the server "
            "follows more assets than the trend cap).</p>"
        )
    else:
        for name in trend.series:
            body.append(_trend_chart(name, trend, taken))
    body += _evidence_section(records, taken)
    return _document(f"gearwatch: {view.asset}", body, refresh=refresh)


def error_page(status: str, message: str) -> bytes:
    """A small page for ``404 Not Found`` and ``400 Bad Request``, the message escaped."""
    return _document(
        f"gearwatch: {status}",
        [f"<h1>{_e(status)}</h1>", f"<p>{_e(message)}</p>", '<p><a href="/">Fleet status</a></p>'],
        refresh=None,
    )

"""Line charts as hand-written SVG, for the status page: no plotting library on the server.

The server must not need matplotlib (it is the ``plots`` extra, for the
offline tools), and a chart of a few hundred points is a few kilobytes of SVG
the browser draws itself. Every text that goes into the SVG is escaped, and
every line is reduced to at most `MAX_LINE_POINTS` vertices (the smallest and
largest value of each bucket, so an impact in a TSA stays visible), so a chart
is bounded in size whatever it is given: about 25 kB per line at most.

Non-finite values break a line (a gap), they are never drawn as zero.
"""

from __future__ import annotations

import html
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MAX_LINE_POINTS", "Line", "Marks", "line_chart", "reduce_points"]

MAX_LINE_POINTS = 1200
"""Vertices a line keeps at most (a chart is about 800 px wide: more cannot be seen)."""

_FONT = 'font-family="sans-serif" font-size="12"'
_MARGIN_LEFT, _MARGIN_RIGHT, _MARGIN_TOP, _MARGIN_BOTTOM = 64, 16, 28, 36


@dataclass(frozen=True)
class Line:
    """One line of a chart: ``x`` and ``y`` of equal length, a CSS colour, a legend name."""

    name: str
    x: ArrayLike
    y: ArrayLike
    colour: str
    dashed: bool = False
    width: float = 1.5


@dataclass(frozen=True)
class Marks:
    """Points drawn as dots (e.g. the revolutions with C_dd = 1), with a legend name."""

    name: str
    x: ArrayLike
    y: ArrayLike
    colour: str


def reduce_points(
    x: NDArray[np.float64], y: NDArray[np.float64], limit: int = MAX_LINE_POINTS
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """At most ``limit`` points of a line: each bucket's smallest and largest ``y``, in order.

    Examples
    --------
    >>> x = np.arange(10.0)
    >>> y = np.array([0, 0, 9, 0, 0, 0, 0, -9, 0, 0.0])
    >>> reduce_points(x, y, limit=4)[1].tolist()
    [0.0, 9.0, 0.0, -9.0]
    """
    if x.shape[0] <= limit:
        return x, y
    buckets = max(1, limit // 2)
    edges = np.linspace(0, x.shape[0], buckets + 1).astype(np.int64)
    keep: list[int] = []
    for start, stop in itertools.pairwise(edges.tolist()):
        if stop <= start:
            continue
        part = y[start:stop]
        if not np.isfinite(part).any():
            keep.append(int(start))
            continue
        low = int(start + np.nanargmin(part))
        high = int(start + np.nanargmax(part))
        keep.extend(sorted({low, high}))
    index = np.asarray(keep, dtype=np.int64)
    return x[index], y[index]


def _nice_step(span: float, count: int) -> float:
    """A 1, 2 or 5 times a power of ten step giving about ``count`` ticks over ``span``."""
    raw = span / max(count, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    for factor in (1.0, 2.0, 5.0, 10.0):
        if raw <= factor * power:
            return factor * power
    return 10.0 * power  # pragma: no cover - the loop always returns


def _ticks(low: float, high: float, count: int = 5) -> list[float]:
    step = _nice_step(high - low, count)
    first = math.ceil(low / step) * step
    ticks = []
    value = first
    while value <= high + step * 1e-9:
        ticks.append(0.0 if abs(value) < step * 1e-9 else value)
        value += step
    return ticks


def _label(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e5 or abs(value) < 1e-3:
        return f"{value:.2g}"
    return f"{value:.6g}"


def _range(values: Sequence[NDArray[np.float64]]) -> tuple[float, float] | None:
    finite = [v[np.isfinite(v)] for v in values]
    finite = [v for v in finite if v.size]
    if not finite:
        return None
    low = min(float(v.min()) for v in finite)
    high = max(float(v.max()) for v in finite)
    if high == low:
        pad = abs(high) * 0.1 or 1.0
        return low - pad, high + pad
    pad = (high - low) * 0.05
    return low - pad, high + pad


class _Frame:
    """The plotting area and the data-to-pixel mapping of one chart."""

    def __init__(
        self,
        width: int,
        height: int,
        xs: tuple[float, float],
        ys: tuple[float, float],
        log_y: bool,
    ) -> None:
        self.left, self.top = _MARGIN_LEFT, _MARGIN_TOP
        self.right, self.bottom = width - _MARGIN_RIGHT, height - _MARGIN_BOTTOM
        self.xs, self.ys, self.log_y = xs, ys, log_y

    def px(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        low, high = self.xs
        scale = (self.right - self.left) / ((high - low) or 1.0)
        out: NDArray[np.float64] = self.left + (x - low) * scale
        return out

    def py(self, y: NDArray[np.float64]) -> NDArray[np.float64]:
        low, high = self.ys
        scale = (self.bottom - self.top) / ((high - low) or 1.0)
        out: NDArray[np.float64] = self.bottom - (y - low) * scale
        return out


def _as_floats(values: ArrayLike) -> NDArray[np.float64]:
    """``values`` as a float array, None (JSON null) as NaN."""
    array = np.asarray(values, dtype=object if isinstance(values, list) else None)
    if array.dtype == object:
        array = np.array([np.nan if v is None else v for v in array.ravel()], dtype=np.float64)
    return np.asarray(array, dtype=np.float64).ravel()


def _path(frame: _Frame, x: NDArray[np.float64], y: NDArray[np.float64]) -> str:
    """An SVG path ``d`` drawing the line, a new segment after each non-finite point."""
    x, y = reduce_points(x, y)
    ok = np.isfinite(x) & np.isfinite(y)
    px, py = frame.px(np.where(ok, x, 0.0)), frame.py(np.where(ok, y, 0.0))
    parts: list[str] = []
    pen_down = False
    for good, a, b in zip(ok.tolist(), px.tolist(), py.tolist(), strict=True):
        if not good:
            pen_down = False
            continue
        parts.append(f"{'L' if pen_down else 'M'}{a:.1f} {b:.1f}")
        pen_down = True
    return "".join(parts)


def _axes(frame: _Frame, x_label: str, y_label: str) -> list[str]:
    out = [
        f'<rect x="{frame.left}" y="{frame.top}" width="{frame.right - frame.left}" '
        f'height="{frame.bottom - frame.top}" fill="#ffffff" stroke="#888888" '
        'shape-rendering="crispEdges"/>'
    ]
    for value in _ticks(*frame.xs):
        x = float(frame.px(np.array([value]))[0])
        out.append(
            f'<line x1="{x:.1f}" y1="{frame.bottom}" x2="{x:.1f}" y2="{frame.bottom + 4}" '
            f'stroke="#888888"/><text x="{x:.1f}" y="{frame.bottom + 16}" '
            f'text-anchor="middle" {_FONT}>{html.escape(_label(value))}</text>'
        )
    for value in _ticks(*frame.ys):
        y = float(frame.py(np.array([value]))[0])
        shown = _label(10.0**value) if frame.log_y else _label(value)
        out.append(
            f'<line x1="{frame.left}" y1="{y:.1f}" x2="{frame.right}" y2="{y:.1f}" '
            f'stroke="#eeeeee"/><text x="{frame.left - 4}" y="{y + 4:.1f}" '
            f'text-anchor="end" {_FONT}>{html.escape(shown)}</text>'
        )
    middle = (frame.left + frame.right) / 2
    out.append(
        f'<text x="{middle:.0f}" y="{frame.bottom + 32}" text-anchor="middle" {_FONT}>'
        f"{html.escape(x_label)}</text>"
    )
    if y_label:
        out.append(
            f'<text x="{frame.left}" y="{frame.top - 8}" {_FONT}>{html.escape(y_label)}</text>'
        )
    return out


def _legend(frame: _Frame, items: Sequence[tuple[str, str]]) -> list[str]:
    out, x = [], float(frame.right)
    for name, colour in reversed(items):
        x -= 12 + 7 * len(name)
        out.append(
            f'<rect x="{x:.0f}" y="{frame.top - 18}" width="10" height="10" fill="{colour}"/>'
            f'<text x="{x + 13:.0f}" y="{frame.top - 9}" {_FONT}>{html.escape(name)}</text>'
        )
        x -= 8
    return out


def line_chart(
    lines: Sequence[Line],
    *,
    marks: Sequence[Marks] = (),
    width: int = 800,
    height: int = 260,
    x_label: str = "",
    y_label: str = "",
    log_y: bool = False,
    title: str = "",
) -> str:
    """An ``<svg>`` element drawing ``lines`` (and ``marks``) on shared axes.

    Parameters
    ----------
    lines, marks : sequence of Line, Marks
        What to draw; None in a value list (JSON null) and NaN are gaps.
    width, height : int
        Size in CSS pixels.
    x_label, y_label, title : str
        Axis labels and an accessible title (all escaped).
    log_y : bool
        Plot ``log10(y)`` (non-positive values become gaps); tick labels show ``y``.

    Returns
    -------
    str
        The SVG markup, or a placeholder ``<p>`` when nothing is finite.

    Examples
    --------
    >>> svg = line_chart([Line("score", [0, 1, 2], [1.0, None, 3.0], "#1f77b4")], title="a<b")
    >>> svg.startswith("<svg") and "a&lt;b" in svg and svg.count("M") == 2
    True
    """
    items: list[Line | Marks] = [*lines, *marks]
    data: list[tuple[Line | Marks, NDArray[np.float64], NDArray[np.float64]]] = []
    for item in items:
        x, y = _as_floats(item.x), _as_floats(item.y)
        if log_y:
            with np.errstate(divide="ignore", invalid="ignore"):
                y = np.where(y > 0, np.log10(np.where(y > 0, y, 1.0)), np.nan)
        data.append((item, x, y))
    xs = _range([x for _, x, _ in data])
    ys = _range([y for _, _, y in data])
    if xs is None or ys is None:
        return f'<p class="nodata">{html.escape(title or "chart")}: no data yet</p>'
    frame = _Frame(width, height, xs, ys, log_y)
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img"><title>{html.escape(title)}</title>',
        *_axes(frame, x_label, y_label),
    ]
    for item, x, y in data:
        if isinstance(item, Line):
            dash = ' stroke-dasharray="6 4"' if item.dashed else ""
            out.append(
                f'<path d="{_path(frame, x, y)}" fill="none" stroke="{item.colour}" '
                f'stroke-width="{item.width}"{dash}/>'
            )
        else:
            x, y = reduce_points(x, y)
            ok = np.isfinite(x) & np.isfinite(y)
            for a, b in zip(frame.px(x[ok]).tolist(), frame.py(y[ok]).tolist(), strict=True):
                out.append(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3" fill="{item.colour}"/>')
    out += _legend(frame, [(item.name, item.colour) for item, _, _ in data])
    out.append("</svg>")
    return "".join(out)

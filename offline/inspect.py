"""The inspection plots a vibration analyst reads when an asset alarms, and an offline collector.

`write_inspection` takes the records of the server's ``Evidence`` call (or of
an `EvidenceCollector` fed by a replay; the layout is in
``docs/diagnostics.md``) and writes, beside the records as ``evidence.json``:

``tsa.png``
    The TSA of the most recent flagged revolution that has one, over shaft
    angle, with its residual and difference signals and the tooth pitches
    from ``teeth`` marked; the largest |difference| is labelled with its
    tooth. A local tooth fault is a burst inside one pitch.
``orders.png``
    The order spectrum of that TSA, with the shaft orders, the mesh
    harmonics and their ±sidebands marked, and a zoom on the first three mesh
    harmonics: sidebands growing about the mesh are modulation (a tooth, an
    eccentric shaft).
``trends.png``
    Each detector's score against its S_d over life revolutions, learning
    shaded, flagged samples and kept records marked; below each detector with
    extra values (``gear_health``'s indicators), those values over their
    learning median, so the indicator that moved stands out.

A figure whose data is missing (no flagged revolution with TSA evidence yet)
is not written; the returned list says which were. matplotlib is the optional
extra ``gearwatch[plot]``: without it the JSON is still written and
`PlotUnavailableError` says what to install.

Offline, `EvidenceCollector` keeps what the server would keep (the same
`gearwatch.server.evidence.EvidenceStore`, capturing every 16 revolutions
rather than 256, as a replay holds far fewer revolutions)::

    collector = EvidenceCollector()
    for block in blocks:
        collector.observe(pipeline, pipeline.process(block))
    write_inspection(collector.records(), Path("inspect"))
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gearwatch.offline.replay_plot import PlotUnavailableError
from gearwatch.server.evidence import (
    MAX_BYTES,
    MAX_RECORDS,
    TREND_EVERY,
    EvidenceStore,
    Stamped,
    decode_records,
)
from gearwatch.server.pipeline import AssetPipeline, Scored

__all__ = ["EvidenceCollector", "PlotUnavailableError", "load_records", "write_inspection"]

Record = Mapping[str, Any]

_ZOOM_HARMONICS = 3
_ZOOM_HALF_WIDTH = 4


class EvidenceCollector:
    """The server's evidence ring for one asset, fed from pipeline results offline.

    Parameters
    ----------
    asset : str
        The asset id written into the records.
    capture_every : int
        Revolutions between two records of a detector (the server's is 256).
    max_records, max_bytes : int
        The ring's budget, as on the server.

    Examples
    --------
    >>> collector = EvidenceCollector()
    >>> [r["type"] for r in collector.records()]
    ['summary']
    """

    def __init__(
        self,
        asset: str = "replay",
        *,
        capture_every: int = TREND_EVERY,
        max_records: int = MAX_RECORDS,
        max_bytes: int = MAX_BYTES,
    ) -> None:
        self.asset = asset
        self._store = EvidenceStore(
            capture_every=capture_every, max_records=max_records, max_bytes=max_bytes
        )

    def observe(
        self, pipeline: AssetPipeline, scored: Sequence[Scored], frames: Sequence[Stamped] = ()
    ) -> None:
        """Take in what ``pipeline.process`` just returned (call it before the next block)."""
        self._store.observe(self.asset, pipeline, scored, frames)

    __call__ = observe

    def records(self) -> list[dict[str, Any]]:
        """The records an ``Evidence`` call would return now, decoded."""
        return decode_records(self._store.records(self.asset))

    def write(self, out_dir: Path, *, title: str | None = None) -> list[Path]:
        """`write_inspection` of the records kept so far."""
        return write_inspection(self.records(), out_dir, title=title)


def load_records(path: Path) -> list[dict[str, Any]]:
    """The records of an ``evidence.json`` that `write_inspection` wrote."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise ValueError(f"{path}: expected a JSON list of evidence records")
    return data


def write_inspection(
    records: Sequence[Record | bytes], out_dir: Path, *, title: str | None = None
) -> list[Path]:
    """Write ``evidence.json`` and the figures that have data; return the paths written.

    Raises `PlotUnavailableError` (after writing the JSON) without matplotlib.
    """
    decoded = [json.loads(r) if isinstance(r, bytes) else dict(r) for r in records]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "evidence.json"
    target.write_text("[\n" + ",\n".join(json.dumps(r) for r in decoded) + "\n]\n", "utf-8")
    written = [target]
    plt = _pyplot()
    flags = [r for r in decoded if r.get("type") == "flag"]
    trends = [r for r in decoded if r.get("type") == "trend"]
    shown = _tsa_record(flags)
    heading = title or _asset_of(decoded)
    if shown is not None:
        written.append(_save(plt, _plot_tsa(plt, shown, heading), out / "tsa.png"))
        written.append(_save(plt, _plot_orders(plt, shown, heading), out / "orders.png"))
    if trends or flags:
        marked = None if shown is None else int(shown["revolution"])
        figure = _plot_trends(plt, trends, flags, heading, marked=marked)
        written.append(_save(plt, figure, out / "trends.png"))
    return written


# -- choosing and helpers -----------------------------------------------------------------


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PlotUnavailableError(
            "inspection plots need matplotlib: pip install 'gearwatch[plot]'"
        ) from exc
    return plt


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _asset_of(records: Sequence[Record]) -> str:
    return next((str(r["asset"]) for r in records if r.get("asset")), "gearwatch")


def _tsa_record(flags: Sequence[Record]) -> Record | None:
    """The latest flagged record with TSA evidence; at one revolution, the most severe."""
    usable = [f for f in flags if isinstance(f.get("evidence"), Mapping)]
    usable = [f for f in usable if f["evidence"].get("kind") == "tsa"]
    if not usable:
        return None
    return max(usable, key=lambda f: (f["revolution"], _number(f.get("severity"))))


def _number(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _floats(values: Sequence[Any]) -> np.ndarray:
    return np.array([_number(v) for v in values], dtype=np.float64)


def _describe(record: Record) -> str:
    sequence = record.get("sequence")
    where = f"revolution {record['revolution']}"
    if sequence is not None:
        where += f" (sequence {sequence})"
    score, threshold = _number(record.get("score")), _number(record.get("threshold"))
    return f"{_detector_name(record)} flagged {where}: score {score:.4g}, S_d {threshold:.4g}"


def _detector_name(record: Record) -> str:
    """The detector's name, with its channel for an asset of several (``fm4 on nde``)."""
    channel = record.get("channel")
    return f"{record.get('detector')} on {channel}" if channel else str(record.get("detector"))


def _same_pipeline(a: Record, b: Record) -> bool:
    """Whether two records are of one detector of one channel."""
    return a.get("detector") == b.get("detector") and (a.get("channel") or "") == (
        b.get("channel") or ""
    )


def _indicator_lines(evidence: Mapping[str, Any]) -> list[str]:
    """The indicators, those that moved most first when z is known."""
    values: Mapping[str, Any] = evidence.get("indicators") or {}
    z: Mapping[str, Any] = evidence.get("z") or {}
    healthy: Mapping[str, Any] = evidence.get("healthy") or {}
    names = sorted(values, key=lambda n: -abs(_number(z.get(n, 0.0))))
    width = max((len(n) for n in names), default=0)
    lines = []
    for name in names:
        line = f"{name:<{width}} {_number(values[name]):9.4g}"
        if name in healthy:
            line += f"  healthy {_number(healthy[name]):7.3g}  z {_number(z.get(name)):+6.1f}"
        lines.append(line)
    return lines


# -- the figures --------------------------------------------------------------------------


def _angles(evidence: Mapping[str, Any], count: int) -> np.ndarray:
    p, step = int(evidence["samples_per_rev"]), int(evidence.get("decimation", 1))
    centre = 0.5 if step > 1 else 0.0
    return (np.arange(count) + centre) * step * 360.0 / p


def _mark_teeth(ax: Any, teeth: int | None, *, labels: bool) -> None:
    """A line at each tooth's position, k·360/teeth; numbered on the top axis if ``labels``."""
    if not teeth:
        return
    pitch = 360.0 / teeth
    for k in range(teeth):
        ax.axvline(k * pitch, color="0.8", lw=0.6, zorder=0)
    if labels:
        every = max(1, teeth // 24)
        top = ax.secondary_xaxis("top")
        ticks = [k * pitch for k in range(0, teeth, every)]
        top.set_xticks(ticks, [str(k) for k in range(0, teeth, every)], fontsize="x-small")
        top.set_xlabel("tooth (tooth 0 at the once-per-revolution mark)", fontsize="small")


def _nearest_tooth(angle: float, teeth: int) -> int:
    return round(angle * teeth / 360.0) % teeth


def _plot_tsa(plt: Any, record: Record, heading: str) -> Any:
    """TSA, residual and difference over shaft angle, tooth pitches marked; returns the figure."""
    evidence: Mapping[str, Any] = record["evidence"]
    teeth = evidence.get("teeth")
    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    fig.subplots_adjust(left=0.07, right=0.68, top=0.86, bottom=0.08, hspace=0.12)
    names = (("tsa", "TSA"), ("residual", "residual"), ("difference", "difference"))
    for ax, (key, label) in zip(axes, names, strict=True):
        values = _floats(evidence.get(key) or [])
        ax.plot(_angles(evidence, values.shape[0]), values, lw=0.7, color="C0")
        ax.set_ylabel(label)
        _mark_teeth(ax, teeth, labels=ax is axes[0])
    difference = _floats(evidence.get("difference") or [])
    if difference.size and np.isfinite(difference).any():
        i = int(np.nanargmax(np.abs(difference)))
        angle = float(_angles(evidence, difference.shape[0])[i])
        where = f"{angle:.0f}°" + (f", tooth {_nearest_tooth(angle, teeth)}" if teeth else "")
        axes[2].plot([angle], [difference[i]], "rv", ms=7)
        axes[2].annotate(
            f"largest |difference| at {where}",
            (angle, difference[i]),
            xytext=(8, -12),
            textcoords="offset points",
            color="r",
            fontsize="small",
        )
    axes[2].set_xlim(0, 360)
    axes[2].set_xticks(np.arange(0, 361, 45))
    axes[2].set_xlabel("shaft angle (degrees from the once-per-revolution mark)")
    averaged = evidence.get("revolutions_averaged")
    config = f"TSA of {averaged} revolutions, teeth {teeth if teeth else 'not given'}"
    fig.suptitle(f"{heading}: {_describe(record)}\n{config}", fontsize="medium")
    lines = "\n".join(["indicators at the last hop:", *_indicator_lines(evidence)])
    fig.text(0.70, 0.86, lines, va="top", fontsize="x-small", family="monospace")
    return fig


def _order_marks(ax: Any, evidence: Mapping[str, Any], amplitude: np.ndarray) -> None:
    top = amplitude.shape[0] - 1
    for key, colour, label in (
        ("shaft_orders", "0.5", "shaft orders"),
        ("sideband_orders", "C1", "mesh ± sidebands"),
    ):
        orders = [k for k in evidence.get(key) or [] if 0 < k <= top]
        if orders:
            ax.plot(orders, amplitude[orders], "o", ms=4, color=colour, label=label, zorder=3)
    for h, k in enumerate(o for o in evidence.get("mesh_orders") or [] if 0 < o <= top):
        ax.axvline(k, color="C3", lw=0.8, ls="--", label="mesh harmonics" if h == 0 else None)


def _plot_orders(plt: Any, record: Record, heading: str) -> Any:
    """The TSA's order spectrum with mesh, sideband and shaft orders; zooms on the mesh."""
    evidence: Mapping[str, Any] = record["evidence"]
    amplitude = np.nan_to_num(_floats(evidence.get("orders") or []))
    mesh = [int(k) for k in evidence.get("mesh_orders") or [] if k < amplitude.shape[0]]
    zooms = mesh[:_ZOOM_HARMONICS]
    fig = plt.figure(figsize=(12, 8 if zooms else 5))
    rows = 2 if zooms else 1
    grid = fig.add_gridspec(rows, max(len(zooms), 1), height_ratios=[3, 2][:rows])
    full = fig.add_subplot(grid[0, :])
    orders = np.arange(amplitude.shape[0])
    floor = max(float(amplitude[1:].max(initial=0.0)) * 1e-5, 1e-12)
    full.vlines(orders[1:], floor, np.maximum(amplitude[1:], floor), lw=0.8, color="C0")
    full.set_yscale("log")
    full.set_ylim(bottom=floor)
    full.set_xlim(0, orders[-1] + 1)
    _order_marks(full, evidence, amplitude)
    full.set_xlabel("order (cycles per shaft revolution)")
    full.set_ylabel("amplitude")
    full.legend(loc="upper right", fontsize="small")
    sidebands = int(evidence.get("sidebands") or 0)
    for column, k in enumerate(zooms):
        ax = fig.add_subplot(grid[1, column])
        low, high = max(k - _ZOOM_HALF_WIDTH, 1), min(k + _ZOOM_HALF_WIDTH, orders[-1])
        span = np.arange(low, high + 1)
        colours = ["C3" if o == k else "C1" if 0 < abs(o - k) <= sidebands else "0.6" for o in span]
        ax.bar(span, amplitude[span], color=colours, width=0.7)
        ax.set_xticks(span, [_offset(o, k) for o in span], fontsize="x-small")
        ax.set_title(f"mesh harmonic {column + 1} (order {k})", fontsize="small")
    fig.suptitle(f"{heading}: order spectrum of the TSA\n{_describe(record)}", fontsize="medium")
    fig.tight_layout()
    return fig


def _offset(order: int, mesh: int) -> str:
    return "mesh" if order == mesh else f"{order - mesh:+d}"


def _trend_panel(ax: Any, trend: Record, flags: Sequence[Record]) -> None:
    x = np.array(trend.get("revolution") or [], dtype=np.int64)
    score, threshold = _floats(trend.get("score") or []), _floats(trend.get("threshold") or [])
    learning = np.array(trend.get("learning") or [False] * x.shape[0], dtype=bool)
    cdd = np.array(trend.get("cdd") or [0] * x.shape[0], dtype=np.int64) == 1
    ax.plot(x[~learning], score[~learning], ".-", ms=3, lw=0.6, color="C0", label="score")
    if learning.any():
        ax.plot(x[learning], score[learning], ".", ms=3, color="0.5", label="learning")
        ax.axvspan(x[learning].min(), x[learning].max(), color="0.92", zorder=0)
    ax.step(x, threshold, where="post", color="r", lw=1, label="S_d")
    ax.plot(x[cdd], score[cdd], "o", ms=3, color="r", label="C_dd = 1")
    kept = [f for f in flags if _same_pipeline(f, trend)]
    if kept:
        xs = [f["revolution"] for f in kept]
        ax.plot(xs, [_number(f.get("score")) for f in kept], "kx", ms=6, label="kept record")
    finite = score[np.isfinite(score) & (score > 0)]
    if finite.size and finite.max() / max(finite.min(), 1e-300) > 100:
        ax.set_yscale("log")
    ax.set_ylabel(_detector_name(trend))
    ax.legend(loc="upper left", fontsize="x-small", ncol=5)


def _extras_panel(ax: Any, trend: Record) -> None:
    x = np.array(trend.get("revolution") or [], dtype=np.int64)
    learning = np.array(trend.get("learning") or [False] * x.shape[0], dtype=bool)
    for name, raw in (trend.get("extras") or {}).items():
        values = _floats(raw)
        base = values[learning] if learning.any() else values[: max(1, values.shape[0] // 10)]
        reference = float(np.nanmedian(base)) if np.isfinite(base).any() else float("nan")
        if np.isfinite(reference) and reference > 0:
            ax.plot(x, values / reference, ".-", ms=2, lw=0.6, label=name)
    ax.axhline(1.0, color="0.4", lw=0.8)
    ax.set_yscale("log")
    ax.set_ylabel(f"{_detector_name(trend)}:\nvalue / learning median", fontsize="small")
    ax.legend(loc="upper left", fontsize="x-small", ncol=4)


def _plot_trends(
    plt: Any,
    trends: Sequence[Record],
    flags: Sequence[Record],
    heading: str,
    *,
    marked: int | None = None,
) -> Any:
    """Each detector's score against S_d over revolutions, and its extras; returns the figure."""
    known = {(str(t.get("detector")), t.get("channel") or "") for t in trends}
    loose = sorted({(str(f["detector"]), f.get("channel") or "") for f in flags} - known)
    panels: list[tuple[str, Record]] = []
    for trend in trends:
        panels.append(("score", trend))
        if trend.get("extras"):
            panels.append(("extras", trend))
    for name, channel in loose:  # a detector with records but no trend: its records alone
        empty: dict[str, Any] = {"revolution": [], "score": [], "threshold": []}
        panels.append(("score", {"detector": name, "channel": channel, **empty}))
    size = (12, 1.0 + 2.3 * len(panels))
    fig, axes = plt.subplots(len(panels), 1, figsize=size, sharex=True, squeeze=False)
    for ax, (kind, trend) in zip(axes[:, 0], panels, strict=True):
        if kind == "score":
            _trend_panel(ax, trend, flags)
        else:
            _extras_panel(ax, trend)
        if marked is not None:
            ax.axvline(marked, color="k", lw=0.6, ls=":")
    axes[-1, 0].set_xlabel("life revolution")
    note = "" if marked is None else f"; dotted: the revolution of tsa.png ({marked})"
    fig.suptitle(f"{heading}: scores against S_d{note}", fontsize="medium")
    fig.tight_layout()
    return fig

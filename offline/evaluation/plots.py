"""The report's figures, drawn from the summaries (so a figure and its table agree).

With some eighteen detectors, per-detector panels or bars would be unreadable;
most figures are therefore maps: one row per detector, one column per record
(or day, or case), the colour the flagged fraction (or the AUC), so a reader
sees at a glance which detectors light up where.

matplotlib is an optional extra (``pip install 'gearwatch[plot]'``); it is
imported when a figure is drawn, and `PlotUnavailableError` says what to
install when it is missing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.offline.evaluation.metrics import DetectorSummary, detector_order
from gearwatch.offline.evaluation.runner import CaseResult
from gearwatch.offline.evaluation.scoring import RMS_FACTOR
from gearwatch.offline.evaluation.summaries import (
    FM_CURVE,
    FlaggedTable,
    LifeSummary,
    Separability,
    Stretch,
    false_alarm_curve,
)
from gearwatch.offline.replay_plot import PlotUnavailableError

__all__ = [
    "PlotUnavailableError",
    "plot_days",
    "plot_false_alarm_curves",
    "plot_flag_map",
    "plot_life",
    "plot_seed_alarms",
    "plot_separability",
    "pyplot",
]


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend; `PlotUnavailableError` without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PlotUnavailableError(
            "the evaluation report draws plots with matplotlib: pip install 'gearwatch[plot]'"
        ) from exc
    return plt


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    pyplot().close(fig)


def _matrix(fractions: Mapping[str, NDArray[np.float64]]) -> tuple[list[str], NDArray[np.float64]]:
    names = detector_order(fractions)
    return names, np.array([fractions[n] for n in names], dtype=np.float64)


def _map(ax: Any, values: NDArray[np.float64], names: Sequence[str], x: Any = None) -> Any:
    """Flagged fractions as a map, grey where undefined (learning), rows labelled."""
    plt = pyplot()
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")
    masked = np.ma.masked_invalid(values)
    if x is None:
        image = ax.imshow(masked, aspect="auto", cmap=cmap, vmin=0, vmax=1, interpolation="none")
    else:
        edges = np.concatenate([[x[0] - 0.5], (x[1:] + x[:-1]) / 2, [x[-1] + 0.5]])
        rows = np.arange(len(names) + 1) - 0.5
        image = ax.pcolormesh(edges, rows, masked, cmap=cmap, vmin=0, vmax=1)
        ax.set_ylim(len(names) - 0.5, -0.5)
    ax.set_yticks(range(len(names)), names, fontsize="small")
    return image


def plot_life(life: LifeSummary, path: Path) -> None:
    """A run to failure: RMS on top, below each detector's flagged fraction per record as a map."""
    plt = pyplot()
    x = np.array([int(r) for r in life.records], dtype=np.float64)
    names, values = _matrix(life.fractions)
    fig, (top, ax) = plt.subplots(
        2, 1, figsize=(11, 2.4 + 0.3 * len(names)), sharex=True, height_ratios=(1, 2.2)
    )
    early = float(np.median(life.rms[: life.learning_records]))
    top.semilogy(x, life.rms, "k.", ms=2, label="RMS of the record")
    top.axhline(RMS_FACTOR * early, color="0.4", ls="--", lw=0.8, label="2 × early level")
    top.set_ylabel("RMS (g)")
    _plain_log_ticks(top)
    top.legend(loc="upper left", fontsize="small")
    image = _map(ax, values, names, x)
    for row, name in enumerate(names):
        alarm = life.alarms[name]
        if alarm is not None:
            ax.plot([x[alarm]], [row], marker="|", color="r", ms=9, mew=2)
    if life.rms_doubling is not None:
        for axis in (top, ax):
            axis.axvline(x[life.rms_doubling], color="k", lw=0.8, ls=":")
    fig.colorbar(image, ax=[top, ax], label="flagged fraction", pad=0.01, fraction=0.03)
    ax.set_xlabel(
        "original record number (10 s apart; grey: learning; red: first sustained alarm; "
        "dotted: RMS doubles)"
    )
    fig.suptitle(f"FEMTO {life.case}: flagged fraction per record over the whole life")
    fig.savefig(path, dpi=100, bbox_inches="tight")  # tight_layout cannot place a shared colorbar
    plt.close(fig)


def _plain_log_ticks(ax: Any) -> None:
    """Log-axis labels as plain numbers (0.5, 1, 2) rather than powers of ten."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_flag_map(table: FlaggedTable, path: Path, *, title: str) -> None:
    """Flagged fraction of each record (columns) for each detector (rows), values written in."""
    plt = pyplot()
    names, values = _matrix(table.fractions)
    fig, ax = plt.subplots(figsize=(1.2 * len(table.rows) + 3, 0.32 * len(names) + 1.4))
    image = _map(ax, values, names)
    for (row, col), value in np.ndenumerate(values):
        if np.isfinite(value):
            colour = "k" if value > 0.6 else "w"
            ax.text(
                col, row, f"{100 * value:.0f}", ha="center", va="center", fontsize=7, color=colour
            )
    ax.set_xticks(range(len(table.rows)), table.rows, fontsize="small")
    fig.colorbar(image, ax=ax, label="flagged fraction", pad=0.01)
    ax.set_title(title)
    _save(fig, path)


def plot_days(tables: Sequence[FlaggedTable], path: Path) -> None:
    """Per-day flagged fraction of each detector, one map per run."""
    plt = pyplot()
    height = 0.3 * max(len(t.fractions) for t in tables) + 1.6
    fig, axes = plt.subplots(1, len(tables), figsize=(5.8 * len(tables) + 1, height))
    image = None
    for k, (ax, table) in enumerate(zip(np.atleast_1d(axes), tables, strict=True)):
        names, values = _matrix(table.fractions)
        image = _map(ax, values, names)
        if k:
            ax.set_yticklabels([])
        days = [label.removeprefix("day ").lstrip("0") for label in table.rows]
        ax.set_xticks(range(len(days)), days, fontsize="small")
        ax.set_xlabel("day (grey: learning)")
        ax.set_title(table.case, fontsize="medium")
    if image is not None:
        fig.colorbar(image, ax=list(np.atleast_1d(axes)), label="flagged fraction", pad=0.01)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def plot_seed_alarms(
    summaries: Mapping[str, DetectorSummary], runs: Sequence[CaseResult], path: Path
) -> None:
    """First sustained alarm day of every seed, one row per detector (right: never)."""
    plt = pyplot()
    names = detector_order(summaries)
    days = len(runs[0].case.records)
    never = days + 1.5
    fig, ax = plt.subplots(figsize=(8, 0.3 * len(names) + 1.4))
    rng = np.random.default_rng(0)  # jitter only, so equal days stay visible
    for row, name in enumerate(names):
        found = []
        for outcome in summaries[name].cases:
            found.append(never if outcome.alarm is None else outcome.alarm + 1.0)
        jitter = rng.uniform(-0.25, 0.25, len(found))
        ax.plot(np.array(found), row + jitter, "o", ms=3.5, color="C0", alpha=0.7)
    onset = next(c.reference for c in summaries[names[0]].cases if c.reference is not None)
    ax.axvline(onset + 1, color="r", lw=0.8, ls=":")
    ax.set_yticks(range(len(names)), names, fontsize="small")
    ax.set_ylim(len(names) - 0.5, -0.5)
    ax.set_xticks([*range(2, days + 1), never], [*map(str, range(2, days + 1)), "never"])
    ax.set_xlabel("first sustained alarm, day (dotted: spall onset); one dot per seed")
    _save(fig, path)


def _max_mean(stretches: Sequence[Stretch], name: str) -> bool:
    """Whether ``name`` runs under the paper's max · f_m wherever it runs (it then has an f_m)."""
    traces = [r.traces[name] for s in stretches for r, _ in s.parts if name in r.traces]
    return all(t.policy_name == "max_mean" for t in traces)


def plot_separability(rows: Sequence[Separability], path: Path) -> None:
    """AUC of each detector (rows) on each case (columns), 0.5 white, 0 and 1 saturated."""
    plt = pyplot()
    cases = list(dict.fromkeys(r.case for r in rows))
    names = detector_order(r.detector for r in rows)
    values = np.full((len(names), len(cases)), np.nan)
    for r in rows:
        values[names.index(r.detector), cases.index(r.case)] = r.auc
    fig, ax = plt.subplots(figsize=(0.5 * len(cases) + 4, 0.3 * len(names) + 2))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.85")
    image = ax.imshow(np.ma.masked_invalid(values), aspect="auto", cmap=cmap, vmin=0, vmax=1)
    labels = [c.replace("load ", "").replace(" %, ", "\n") for c in cases]
    ax.set_xticks(range(len(cases)), labels, fontsize="x-small")
    ax.set_yticks(range(len(names)), names, fontsize="small")
    ax.set_xlabel("load (%) and channel (grey: not run)")
    fig.colorbar(image, ax=ax, label="AUC, P(broken > healthy)", pad=0.01)
    _save(fig, path)


def plot_false_alarm_curves(stretches: Sequence[Stretch], path: Path) -> None:
    """False alarms per revolution against f_m: a panel per max_mean detector, a line a stretch."""
    plt = pyplot()
    names = [
        n
        for n in detector_order({d for s in stretches for d in s.detectors()})
        if _max_mean(stretches, n)
    ]
    columns = 5
    rows = -(-len(names) // columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(3.2 * columns, 2.6 * rows + 1), sharey=True, squeeze=False
    )
    lines: dict[str, Any] = {}
    for ax, name in zip(axes.flat, names, strict=False):
        for k, stretch in enumerate(stretches):
            if name in stretch.detectors():
                rates = 100.0 * false_alarm_curve(stretch, name)
                label = f"S{k + 1}: {stretch.name}"
                (lines[label],) = ax.plot(FM_CURVE, rates, lw=1.1, color=f"C{k % 10}")
        ax.axvline(1.21, color="0.4", ls=":", lw=0.8)
        ax.set_yscale("symlog", linthresh=0.1)
        ax.set_title(name, fontsize="medium")
    spare = list(axes.flat[len(names) :])
    for ax in spare:
        ax.set_axis_off()
    for ax in axes[:, 0]:
        ax.set_ylabel("false alarms / rev (%)")
    for ax in axes.flat[: len(names)][-columns:]:
        ax.set_xlabel("f_m (dotted: the paper's 1.21)")
    handles, labels = list(lines.values()), list(lines)
    if spare:
        spare[0].legend(handles, labels, loc="center left", fontsize="small", frameon=False)
        _save(fig, path)
        return
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize="small")
    fig.tight_layout(rect=(0, 0.04 + 0.03 * (len(lines) + 1) / 2, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)

"""The benchmark table: each figure beside its same-run baseline, its target and the verdict.

Rows are built from the result dictionaries of the ``bench_*`` modules (the
same ones saved as JSON), so the printed table and the saved file cannot
disagree. A missed target says by how much; the notes under the table say
where the time (or the memory) goes, from the profile and the cost split.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["Row", "notes", "render", "rows"]


@dataclass(frozen=True)
class Row:
    """One line of the table."""

    benchmark: str
    figure: str
    baseline: str
    ratio: str
    target: str
    verdict: str

    def as_dict(self) -> dict[str, str]:
        """The row as plain data, for the JSON file."""
        return asdict(self)


def _n(value: float, unit: str = "") -> str:
    """A figure with thousands separators and no false precision."""
    if value >= 100:
        text = f"{value:,.0f}"
    elif value >= 10:
        text = f"{value:.1f}"
    else:
        text = f"{value:.2f}"
    return f"{text} {unit}".strip()


def _times(factor: float) -> str:
    return f"{factor:.2f}×" if factor < 2 else f"{factor:.1f}×"


def _verdict_at_least(value: float, target: float) -> str:
    return "met" if value >= target else f"MISSED: {_times(target / value)} too low"


def _verdict_below(value: float, target: float) -> str:
    return "met" if value < target else f"MISSED: {_times(value / target)} too high"


def _detector_rows(result: dict[str, Any]) -> list[Row]:
    rates = result["revolutions_per_cpu_second"]
    loop = rates["kalman_loop"]
    out = []
    for name, ratio in result["ratio_vs_kalman_loop"].items():
        is_filter = name == "optimal_filter"
        out.append(
            Row(
                f"1 detector {name}",
                _n(rates[name], "rev/s/core"),
                f"per-sample Kalman loop {_n(loop, 'rev/s')}",
                f"{ratio:,.0f}×",
                "≥ 1,000×" if is_filter else "-",
                _verdict_at_least(ratio, result["target_ratio"]) if is_filter else "-",
            )
        )
    return out


def _server_rows(result: dict[str, Any]) -> list[Row]:
    median = result["median"]
    target = result["target_revolutions_per_cpu_second"]
    out = []
    for pipeline in ("all", "optimal_filter", "noop"):
        for batch, figures in median.get(pipeline, {}).items():
            rate = figures["revolutions_per_cpu_second"]
            noop = median["noop"][batch]["revolutions_per_cpu_second"]
            one = median[pipeline]["1"]["revolutions_per_cpu_second"]
            baseline = f"no-op server {_n(noop)}" if pipeline != "noop" else "-"
            ratio = f"{rate / noop:.2f}× no-op" if pipeline != "noop" else ""
            if batch != "1":
                ratio += f"{', ' if ratio else ''}{rate / one:.1f}× 1 rev/msg"
            is_target = pipeline == "all"
            out.append(
                Row(
                    f"2 server {pipeline}, {batch} rev/msg",
                    f"{_n(rate, 'rev/s/core')} ({_n(figures['revolutions_per_second'])} wall)",
                    baseline,
                    ratio or "-",
                    "≥ 33,000" if is_target else "-",
                    _verdict_at_least(rate, target) if is_target else "-",
                )
            )
    out.extend(_bare_rows(result.get("issue_12")))
    return out


def _bare_rows(issue: dict[str, Any] | None) -> list[Row]:
    """Issue #12's rows: the default pipeline against the no-op and the bare grpc.aio server."""
    out: list[Row] = []
    if issue is None:
        return out
    for batch in ("16", "64"):
        f = issue[batch]
        headline = batch == "16"
        out.append(
            Row(
                f"2 server all vs bare grpc.aio, {batch} rev/msg",
                _n(f["all_revolutions_per_cpu_second"], "rev/s/core"),
                f"bare aio {_n(f['bare_revolutions_per_cpu_second'])}",
                f"{f['all_vs_bare']:.2f}× bare, {f['all_vs_noop']:.2f}× no-op",
                "≥ 20,000, ≥ 0.8× no-op, ≥ 0.25× bare" if headline else "-",
                _verdict_at_least(f["all_revolutions_per_cpu_second"], 20_000) if headline else "-",
            )
        )
    return out


def _latency_rows(result: dict[str, Any]) -> list[Row]:
    out = []
    target = result["target_p99_ms"]
    for name in ("within_capacity", "within_capacity_scraped", "nominal"):
        if name not in result:
            continue
        run = result[name]
        p50, p99 = run["latency_p50_ms"], run["latency_p99_ms"]
        if p99 is None:
            continue
        offered = run["offered_revolutions_per_second"]
        kept = "kept up" if run["kept_up"] else "SATURATED"
        out.append(
            Row(
                f"3 latency {result['assets']} assets, {name} "
                f"({_n(offered)} rev/s offered, {kept})",
                f"p50 {_n(p50, 'ms')}, p99 {_n(p99, 'ms')}",
                f"server processing p99 ≤ {_n(run['server_processing_p99_ms_at_most'] or 0)} ms",
                "-",
                "p99 < 100 ms",
                _verdict_below(p99, target),
            )
        )
    return out


def _memory_rows(result: dict[str, Any], scaling: dict[str, Any] | None) -> list[Row]:
    traced = result["traced_bytes_per_asset"]
    groups = result["by_group_bytes_per_asset"]
    out = [
        Row(
            f"4 memory, {result['assets']} assets (tracemalloc)",
            _n(traced / 1e3, "kB/asset"),
            f"detectors {_n(groups.get('detector_state', 0) / 1e3)} kB, "
            f"server {_n(groups.get('server_bookkeeping', 0) / 1e3)} kB",
            "-",
            "< 50 kB",
            _verdict_below(traced, result["target_bytes"]),
        ),
        Row(
            "4 persisted state per asset",
            _n(result["persisted_state_bytes_per_asset"] / 1e3, "kB"),
            "-",
            "-",
            "-",
            "-",
        ),
    ]
    if scaling is not None:
        last = scaling["points"][-1]
        out.append(
            Row(
                f"4 server RSS, {last['assets']} assets",
                f"restored {_n(last['rss_restored_bytes_per_asset'] / 1e3)} kB, "
                f"stream open {_n(last['rss_connected_bytes_per_asset'] / 1e3)} kB",
                "vs an empty server",
                "-",
                "< 50 kB",
                _verdict_below(last["rss_connected_bytes_per_asset"], 50_000),
            )
        )
    return out


def _commit_rows(result: dict[str, Any]) -> list[Row]:
    out = []
    for pipeline, r in result["pipelines"].items():
        written, whole = r["bytes_per_asset_batch"], r["whole_record_bytes"]
        is_target = pipeline == "all"
        out.append(
            Row(
                f"6 commit {pipeline}, {r['assets']} assets, 16 rev/batch",
                f"{_n(written / 1e3)} kB/asset·batch, "
                f"{r['records_per_transaction']:.1f} assets per fsync",
                f"whole record {_n(whole / 1e3)} kB, 1 asset per fsync",
                f"{_times(whole / written)} fewer bytes",
                "≤ 2 kB" if is_target else "-",
                _verdict_below(written, result["target_bytes"] + 1) if is_target else "-",
            )
        )
    return out


def _scaling_rows(result: dict[str, Any]) -> list[Row]:
    first = result["points"][0]["revolutions_per_cpu_second"]
    return [
        Row(
            f"5 scaling {p['assets']} assets",
            f"{_n(p['revolutions_per_cpu_second'], 'rev/s/core')}, "
            f"start {p['server_start_seconds']:.1f} s",
            "1 asset",
            f"{p['revolutions_per_cpu_second'] / first:.2f}×",
            "-",
            f"RSS/asset {_n(p['rss_connected_bytes_per_asset'] / 1e3)} kB connected, "
            f"{_n(p['rss_streaming_bytes_per_asset'] / 1e3)} kB saturated",
        )
        for p in result["points"]
    ]


def rows(results: dict[str, Any]) -> list[Row]:
    """Every row for the benchmarks present in ``results``."""
    out: list[Row] = []
    if "detectors" in results:
        out += _detector_rows(results["detectors"])
    if "server" in results:
        out += _server_rows(results["server"])
    if "latency" in results:
        out += _latency_rows(results["latency"])
    if "memory" in results:
        out += _memory_rows(results["memory"], results.get("scaling"))
    if "commit" in results:
        out += _commit_rows(results["commit"])
    if "scaling" in results:
        out += _scaling_rows(results["scaling"])
    return out


def render(table: list[Row]) -> str:
    """The rows as an aligned plain-text table."""
    header = Row("benchmark", "figure", "baseline (same run)", "ratio", "target", "verdict")
    cells = [list(asdict(r).values()) for r in (header, *table)]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cells[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def notes(results: dict[str, Any]) -> str:
    """Where the time and memory go: the cost split, the profile shares, the top allocations."""
    out: list[str] = []
    server = results.get("server")
    if server is not None:
        c = server["cpu_costs"]
        out.append(
            "Server CPU split (no-op server at 1 and 64 rev/msg, all-detector server at 64): "
            f"{c['noop_us_per_message']:.0f} µs per message + "
            f"{c['noop_us_per_revolution']:.1f} µs per revolution without detectors, "
            f"+ {c['detectors_us_per_revolution']:.1f} µs per revolution for the default detectors."
        )
    profile = results.get("profile")
    if profile is not None:
        out.append(
            f"Profile of the server ({profile['pipeline']}, {profile['batch']} rev/msg), "
            f"cumulative share of its profiled CPU (full listing: {profile['text']}):"
        )
        out += [f"  {share:6.1%}  {label}" for label, share in profile["shares"].items()]
    memory = results.get("memory")
    if memory is not None:
        out.append("Largest allocations per asset (tracemalloc):")
        out += [
            f"  {line['bytes'] / 1e3:7.1f} kB  {line['where']}"
            for line in memory["top_lines_bytes_per_asset"][:5]
        ]
    latency = results.get("latency")
    if latency is not None and "full_scrape" in latency:
        scrape = latency["full_scrape"]
        out.append(
            f"One full /metrics scrape of {latency['assets']} assets: "
            f"{scrape['bytes'] / 1e6:.1f} MB in {scrape['seconds']:.2f} s, "
            f"{scrape['server_cpu_seconds']:.2f} s of server CPU."
        )
    return "\n".join(out)

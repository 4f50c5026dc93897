"""``gearwatch replay`` and ``gearwatch compare``: detectors over recordings, offline.

Both take the same inputs (files, framing, detectors, learning length). replay
writes one row per revolution and detector (JSON Lines or CSV) and can draw
the paper's figures; compare prints the per-file flagged-fraction table.

Baselines: ``--baseline-out FILE`` saves the pipeline's state after the last
recording (refused while a detector is still learning), ``--baseline FILE``
starts from such a file instead of learning, so every revolution is scored:
learn on one recording, monitor others. The baseline must fit: the same
detectors with the same plugin, parameters, threshold policy and learning
length, and the same revolution length (``--samples-per-rev`` and the learning
length default to the baseline's); a misfit is refused naming what differs.

Bad input: an unreadable file is reported on stderr with its name and the
problem and skipped (``--stop-on-error`` stops instead); a file whose framing
reads but makes no sense (a timestamp column, a revolution resampled from far
fewer samples) is replayed with a warning giving the numbers. The exit status
is 1 if any file was skipped, a detector failed (its error is on stderr, and
compare's table marks its column failed) or the baseline could not be saved
because a detector is still learning; 2 for a usage or configuration error (a
damaged or unfitting baseline among them); 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

from gearwatch.agent.framing import Framing
from gearwatch.cli.inspect import LOW_CONFIDENCE, add_period_arguments, describe_period, period_of
from gearwatch.common.config_file import load_yaml
from gearwatch.offline.baseline_file import read_baseline, replay_baseline, write_baseline
from gearwatch.offline.compare import compare_rows, format_table
from gearwatch.offline.inspect import EvidenceCollector
from gearwatch.offline.replay import FileReport, ReplayError, ReplayRow, ReplaySummary, replay
from gearwatch.offline.replay_output import FORMATS, write_rows
from gearwatch.offline.replay_plot import PlotUnavailableError, plot_replay
from gearwatch.server.baseline import Baseline, BaselineError
from gearwatch.server.pipeline_config import (
    COMPARE_PIPELINE,
    PIPELINE_KEYS,
    ConfigError,
    DetectorSpec,
    PipelineConfig,
    parse_pipeline,
)
from gearwatch.server.plugin_host import PluginError, PluginHost

__all__ = ["OFFLINE_PIPELINE", "register"]

OFFLINE_PIPELINE = COMPARE_PIPELINE
"""What replay and compare run without ``--detector`` or ``--config``: the same for both.

It holds every detector of the server's default pipeline with the same
parameters (so ``--baseline-out`` fits a default server, and a replay
computes what it would) and the comparisons the README's tables are measured
with (the relative optimal filter, RMS, FM4): the server's default alone
would leave those figures unreproducible by their documented command.
"""

DEFAULT_SAMPLES_PER_REV = 1200
"""Samples a revolution without ``--samples-per-rev``, a config's framing or a baseline."""


def _default_detectors() -> str:
    """The default detectors for ``--help``, each with its plugin and parameters if not plain."""
    names = []
    for spec in OFFLINE_PIPELINE.detectors:
        params = ", ".join(f"{k}: {json.dumps(v)}" for k, v in spec.params.items())
        plain = spec.plugin == spec.name and not params
        names.append(spec.name if plain else f"{spec.name} ({spec.plugin} {{{params}}})")
    return (
        "default detectors (without --detector or --config), the same for replay and "
        f"compare:\n  {', '.join(names)}\n"
        f"learning: the first {OFFLINE_PIPELINE.learn_revolutions} revolutions; "
        f"framing: {DEFAULT_SAMPLES_PER_REV} samples a revolution"
    )


def _add_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "files",
        nargs="+",
        type=Path,
        metavar="FILE",
        help="recordings in time order (.npy, .csv, .csv.gz, .txt, .wav, .mat)",
    )
    p.add_argument(
        "--detector",
        action="append",
        metavar="NAME",
        help="detector to run (repeatable): a name from --config or a registered one",
    )
    p.add_argument(
        "--samples-per-rev",
        type=int,
        metavar="N",
        help="samples per revolution (default 1200, or the config's framing, or the baseline's)",
    )
    p.add_argument(
        "--fs",
        type=float,
        metavar="HZ",
        help="sampling rate of a time-sampled recording (with --rpm)",
    )
    p.add_argument(
        "--rpm",
        type=float,
        metavar="RPM",
        help="nominal shaft speed of a time-sampled recording (with --fs)",
    )
    p.add_argument(
        "--channel",
        metavar="C",
        help="0-based column of a CSV or channel of a WAV/.npy, or a CSV column's header name",
    )
    p.add_argument("--variable", metavar="NAME", help="array to read from a .mat file")
    period = p.add_argument_group("a recording of unknown sampling rate")
    period.add_argument(
        "--period",
        metavar="N|estimate",
        help="samples per revolution of the input (instead of --fs and --rpm); estimate: "
        "measured on the first FILE (gearwatch inspect FILE --period shows it first)",
    )
    period.add_argument(
        "--estimate-period",
        action="store_const",
        const="estimate",
        dest="period",
        help="the same as --period estimate",
    )
    add_period_arguments(period)
    p.add_argument(
        "--learn-revolutions",
        type=int,
        metavar="N",
        help="healthy revolutions to learn on (default 50, or the baseline's)",
    )
    p.add_argument(
        "--config",
        type=Path,
        metavar="YAML",
        help="pipeline file: learn_revolutions, detectors, framing",
    )
    p.add_argument(
        "--baseline",
        type=Path,
        metavar="FILE",
        help="start from this baseline instead of learning: every revolution is scored",
    )
    p.add_argument(
        "--baseline-out",
        type=Path,
        metavar="FILE",
        help="save the learned state after the last recording (atomically)",
    )
    p.add_argument("--plot", type=Path, metavar="PNG", help="draw σ_r², S_d and C_dd to PNG")
    p.add_argument(
        "--inspect",
        type=Path,
        metavar="DIR",
        help="write the evidence of flagged revolutions and its plots to DIR "
        "(as `gearwatch inspect` does for a server; docs/diagnostics.md)",
    )
    p.add_argument(
        "--stop-on-error",
        action="store_true",
        help="stop at the first unreadable file instead of skipping it",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def register(subparsers: Any) -> None:
    """Add the ``replay`` and ``compare`` subcommands to the ``gearwatch`` parser."""
    rp = subparsers.add_parser(
        "replay",
        help="run detectors over recordings, offline",
        description=__doc__,
        epilog=_default_detectors(),
        formatter_class=argparse.RawTextHelpFormatter,
    )
    _add_inputs(rp)
    rp.add_argument("--out", type=Path, metavar="PATH", help="output file (default stdout)")
    rp.add_argument("--format", choices=FORMATS, help="jsonl (default) or csv")
    rp.set_defaults(func=_run_replay)
    cp = subparsers.add_parser(
        "compare",
        help="flagged fraction per file and detector",
        description=__doc__,
        epilog=_default_detectors(),
        formatter_class=argparse.RawTextHelpFormatter,
    )
    _add_inputs(cp)
    cp.add_argument(
        "--alarm-fraction",
        type=float,
        default=0.5,
        metavar="F",
        help="share of a file's revolutions flagged for an alarm (default 0.5)",
    )
    cp.add_argument("--out", type=Path, metavar="PATH", help="write the markdown table here too")
    cp.set_defaults(func=_run_compare)


def _config_file(path: Path | None) -> Mapping[str, Any]:
    if path is None:
        return {}
    data = load_yaml(path)
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    expected = PIPELINE_KEYS | {"framing"}
    unknown = set(data) - expected
    if unknown:
        raise ConfigError(
            f"{path}: unknown keys {sorted(unknown, key=str)} "
            f"(expected {', '.join(sorted(expected))})"
        )
    return data


def _framing(
    args: argparse.Namespace,
    config: Mapping[str, Any],
    where: str,
    default_spr: int = DEFAULT_SAMPLES_PER_REV,
) -> Framing:
    section = config.get("framing") or {}
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where}: framing: expected a mapping")
    unknown = set(section) - {"samples_per_rev", "fs", "rpm"}
    if unknown:
        raise ConfigError(f"{where}: framing: unknown keys {sorted(unknown)}")
    spr = args.samples_per_rev or section.get("samples_per_rev", default_spr)
    fs = args.fs if args.fs is not None else section.get("fs")
    rpm = args.rpm if args.rpm is not None else section.get("rpm")
    if args.period is not None:
        if fs is not None or rpm is not None:
            raise ConfigError("--period: no value with --fs or --rpm (they set the period)")
        fs, rpm = _period(args), 60.0  # one revolution a second, of `period` samples
    elif args.period_range is not None or args.period_teeth is not None:
        raise ConfigError("--period-range and --period-teeth go with --period estimate")
    try:
        return Framing(samples_per_rev=spr, fs=fs, rpm=rpm)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"framing: {exc}") from exc


def _period(args: argparse.Namespace) -> float:
    """``--period``: a number, or estimated on the first file (said on stderr)."""
    if args.period != "estimate":
        try:
            value = float(args.period)
        except ValueError:
            value = 0.0
        if not value > 1:
            raise ConfigError(
                f"--period: expected estimate or samples a revolution > 1, got {args.period!r}"
            )
        return value
    path = args.files[0]
    channel = (
        int(args.channel) if args.channel is not None and str(args.channel).isdigit() else None
    )
    if args.channel is not None and channel is None:
        raise ConfigError("--period estimate: --channel must be a 0-based number")
    try:
        found, size = period_of(path, channel=channel, variable=args.variable, args=args)
    except ValueError as exc:
        raise ConfigError(f"--period estimate: {exc}") from None
    if found is None:
        raise ConfigError(
            f"--period estimate: {path}: no clear mesh line of {args.period_teeth} teeth in the "
            "range: give --period as a number"
        )
    if found.confidence < LOW_CONFIDENCE:
        raise ConfigError(
            f"--period estimate: {path}: {found.samples:.3f} samples a revolution, but with a "
            f"confidence of {found.confidence:.2f} only: check with gearwatch inspect FILE "
            "--period, then give --period as a number"
        )
    for line in describe_period(path, found, size):
        print(f"gearwatch: {line.strip()}", file=sys.stderr)
    print(
        f"gearwatch: every file is framed at {found.samples:.3f} samples a revolution",
        file=sys.stderr,
    )
    return found.samples


def _pipeline(
    args: argparse.Namespace, config: Mapping[str, Any], where: str, default: PipelineConfig
) -> PipelineConfig:
    section = {k: v for k, v in config.items() if k != "framing"}
    pipeline = parse_pipeline(section or None, where, default)
    if args.detector:
        known = {d.name: d for d in pipeline.detectors}
        specs = tuple(known.get(name, DetectorSpec(name, name)) for name in args.detector)
        pipeline = replace(pipeline, detectors=specs)
    if args.learn_revolutions is not None:
        if args.learn_revolutions < 1:
            raise ConfigError("--learn-revolutions: expected a positive integer")
        pipeline = replace(pipeline, learn_revolutions=args.learn_revolutions)
    return pipeline


def _progress(quiet: bool) -> Any:
    def report(index: int, total: int, file: FileReport) -> None:
        if file.error is not None:
            print(f"gearwatch: skipped {file.error}", file=sys.stderr)
            return
        if quiet:
            return
        dropped = f", {file.dropped_samples} samples dropped" if file.dropped_samples else ""
        if file.sensor_faults:
            dropped += f", {file.sensor_faults} kept out for sensor faults"
        print(
            f"[{index}/{total}] {file.file}: {file.revolutions} revolutions{dropped}",
            file=sys.stderr,
        )

    return report


def _warn(file: FileReport, warning: str) -> None:
    """A framing warning, at once and also with ``--quiet``: it is about the results."""
    print(f"gearwatch: warning: {file.file}: {warning}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class _Inputs:
    """What a replay or compare runs with, read from the arguments and the config file."""

    framing: Framing
    pipeline: PipelineConfig
    host: PluginHost
    baseline: Baseline | None
    evidence: EvidenceCollector | None = None


def _time_sampled(pipeline: PipelineConfig, framing: Framing) -> PipelineConfig:
    """Tell the sensor checks that revolutions cut by time have no encoder pulse to miss.

    A recording framed with ``--fs``/``--rpm`` (or a tacho) is resampled to
    angle: the missed-pulse check has nothing to find there, and would only
    turn itself off with a warning on every replay
    (`gearwatch.server.sensor_faults.encoder_slip`).
    """
    faults = pipeline.sensor_faults
    if framing.angular or faults is None or not faults.encoder_clocked:
        return pipeline
    return replace(pipeline, sensor_faults=replace(faults, encoder_clocked=False))


def _inputs(args: argparse.Namespace, default: PipelineConfig) -> _Inputs:
    """Framing, pipeline and baseline; what the user leaves out comes from the baseline."""
    where = str(args.config) if args.config else "--config"
    config = _config_file(args.config)
    baseline = None if args.baseline is None else read_baseline(args.baseline)
    spr = DEFAULT_SAMPLES_PER_REV if baseline is None else baseline.samples_per_rev
    framing = _framing(args, config, where, spr)
    pipeline = _time_sampled(_pipeline(args, config, where, default), framing)
    if (
        baseline is not None
        and args.learn_revolutions is None
        and "learn_revolutions" not in config
    ):
        pipeline = replace(pipeline, learn_revolutions=baseline.state.learn_revolutions)
    host = PluginHost()
    for spec in pipeline.detectors:  # fail on a bad name or parameter before reading data
        host.create(spec.plugin, spec.params)
    evidence = None if args.inspect is None else EvidenceCollector("replay")
    return _Inputs(framing, pipeline, host, baseline, evidence)


def _rows(args: argparse.Namespace, inputs: _Inputs, summary: ReplaySummary) -> Iterator[ReplayRow]:
    """The replay's rows; a baseline is restored (or refused) before this returns."""
    if inputs.baseline is not None and not args.quiet:
        print(f"gearwatch: baseline {args.baseline}: {inputs.baseline.describe()}", file=sys.stderr)
    rows = replay(
        args.files,
        framing=inputs.framing,
        pipeline=inputs.pipeline,
        host=inputs.host,
        summary=summary,
        channel=args.channel,
        variable=args.variable,
        stop_on_error=args.stop_on_error,
        progress=_progress(args.quiet),
        baseline=inputs.baseline,
        baseline_name=str(args.baseline),
        observe=inputs.evidence,
        warn=_warn,
    )
    _report_restored(summary)
    return rows


def _report_restored(summary: ReplaySummary) -> None:
    """Say what the baseline could not give (detectors it has that are not run, versions)."""
    restored = summary.restored
    if restored is None:
        return
    if restored.ignored:
        print(
            f"gearwatch: baseline detectors not run here (ignored): {', '.join(restored.ignored)}",
            file=sys.stderr,
        )
    for note in restored.notes:
        print(f"gearwatch: baseline: {note}", file=sys.stderr)


def _save_baseline(args: argparse.Namespace, inputs: _Inputs, summary: ReplaySummary) -> None:
    """Write ``--baseline-out``; a still-learning pipeline is a `ReplayError` (exit 1)."""
    path: Path | None = args.baseline_out
    if path is None:
        return
    try:
        baseline = replay_baseline(summary, inputs.host, inputs.framing.samples_per_rev)
    except BaselineError as exc:
        raise ReplayError(f"{path}: baseline not written: {exc}") from None
    write_baseline(path, baseline)
    if not args.quiet:
        print(f"gearwatch: baseline written to {path}: {baseline.describe()}", file=sys.stderr)


def _write_inspection(args: argparse.Namespace, inputs: _Inputs) -> None:
    """``--inspect DIR``: the evidence kept over the replay, and its plots."""
    if inputs.evidence is None:
        return
    written = inputs.evidence.write(args.inspect, title=f"gearwatch {args.command}")
    if not args.quiet:
        names = ", ".join(p.name for p in written)
        print(f"gearwatch: inspection written to {args.inspect}: {names}", file=sys.stderr)


def _finish(summary: ReplaySummary, rows: list[ReplayRow], plot: Path | None) -> int:
    """Report failed detectors, draw the plot; 1 if a file was skipped or a detector failed."""
    for name, error in summary.detector_errors.items():
        print(f"gearwatch: detector {name} failed: {error}", file=sys.stderr)
    if plot is not None and rows:
        plot_replay(rows, plot)
        print(f"gearwatch: plot written to {plot}", file=sys.stderr)
    return 1 if summary.failed_files or summary.detector_errors else 0


def _guarded(run: Any, args: argparse.Namespace) -> int:
    try:
        return int(run(args))
    except (ConfigError, PluginError, PlotUnavailableError, BaselineError) as exc:
        print(f"gearwatch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ReplayError as exc:
        print(f"gearwatch {args.command}: {exc}", file=sys.stderr)
        return 1


def _open_out(stack: ExitStack, path: Path | None) -> IO[str]:
    if path is None:
        return sys.stdout
    try:
        return stack.enter_context(path.open("w", encoding="utf-8", newline=""))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write: {exc.strerror or exc}") from exc


def _replay(args: argparse.Namespace) -> int:
    fmt = args.format or ("csv" if args.out and args.out.suffix == ".csv" else "jsonl")
    summary = ReplaySummary()
    kept: list[ReplayRow] = []

    def keep(rows: Iterator[ReplayRow]) -> Iterator[ReplayRow]:
        for row in rows:
            if args.plot is not None:
                kept.append(row)
            yield row

    inputs = _inputs(args, OFFLINE_PIPELINE)
    rows = _rows(args, inputs, summary)  # a baseline that does not fit stops here, --out untouched
    with ExitStack() as stack:
        out = _open_out(stack, args.out)
        write_rows(keep(rows), out, fmt)
    _save_baseline(args, inputs, summary)
    _write_inspection(args, inputs)
    return _finish(summary, kept, args.plot)


def _compare(args: argparse.Namespace) -> int:
    summary = ReplaySummary()
    inputs = _inputs(args, OFFLINE_PIPELINE)
    rows = list(_rows(args, inputs, summary))
    comparison = compare_rows(
        rows,
        alarm_fraction=args.alarm_fraction,
        detectors=[d.name for d in inputs.pipeline.detectors],
        failed=summary.detector_errors,
    )
    table = format_table(comparison)
    print(table)
    if args.out is not None:
        with ExitStack() as stack:
            _open_out(stack, args.out).write(table + "\n")
    _save_baseline(args, inputs, summary)
    _write_inspection(args, inputs)
    return _finish(summary, rows, args.plot)


def _run_replay(args: argparse.Namespace) -> int:
    return _guarded(_replay, args)


def _run_compare(args: argparse.Namespace) -> int:
    return _guarded(_compare, args)

r"""The ``gearwatch-agent`` command (also ``gearwatch agent``): stream one asset to a server.

Everything can come from a YAML file (``--config``, see
``configs/agent.example.yaml``), from options, or both (options win)::

    gearwatch-agent --server localhost:50051 --asset gb1 --source file \
        --samples-per-rev 1200 --fs 20000 --rpm 1000 --rate max run1.npy run2.npy
    daq-tool | gearwatch-agent --server localhost:50051 --asset gb1 --source stdin \
        --samples-per-rev 1200

Sources: simulator, file, tacho, stdin, pipe, soundcard, and those of installed plugins
(``gearwatch plugins`` lists them; docs/acquisition.md gives command lines).

Several sensors per asset: ``--channel 0,2`` (channels ``ch0``, ``ch2``) or
``--vibration-channels drive_end=0,nde=2`` cut every listed channel at the same
revolution boundaries and send one frame per channel per revolution, numbered
consecutively; the server runs a pipeline per channel and labels its series
``channel``. A single ``--channel C`` is the asset's default channel, as before.

Logging: INFO by default (``--log-level`` changes it; ``gearwatch --log-level
DEBUG agent`` also works): a line on connect (server, assets, the server's
committed position), on reconnect after an outage (downtime, revolutions
resent), on every gap (range, reason), a summary every
``--summary-interval`` seconds (60 by default: revolutions sent, acknowledged,
buffered, rejections by reason, lost in acquisition, reconnects), and rejected
frames at most one line per reason per interval, with their count.

Exit status: 0 once every revolution is acknowledged; 1 if the server rejected
some (the reasons and counts are printed); 2 for a configuration error; 3 if
the server stayed unreachable past ``--connect-timeout``; 4 for any other fatal
error (the server refused the asset or the stream, the source failed); 130 if
interrupted before everything was acknowledged.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from gearwatch.agent.activity import DEFAULT_SUMMARY_INTERVAL
from gearwatch.agent.config import (
    AgentConfig,
    ConfigError,
    parse_config,
    read_yaml,
    with_overrides,
)
from gearwatch.agent.credentials import add_security_arguments, load_security, security_overrides
from gearwatch.agent.disk_buffer import DiskBufferError
from gearwatch.agent.record_stores import open_store
from gearwatch.agent.source_plugins import build_source
from gearwatch.agent.sources import ReportingSource, Source
from gearwatch.agent.transport import (
    ServerUnreachableError,
    StreamClient,
    TransportError,
    TransportResult,
)
from gearwatch.cli.parsing import CommandParser

__all__ = [
    "DEFAULT_LOG_LEVEL",
    "EXIT_FATAL",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_REJECTED",
    "EXIT_UNREACHABLE",
    "EXIT_USAGE",
    "add_arguments",
    "config_from_args",
    "configure_logging",
    "main",
    "register",
    "run",
]

EXIT_OK = 0
EXIT_REJECTED = 1
EXIT_USAGE = 2
EXIT_UNREACHABLE = 3
EXIT_FATAL = 4
EXIT_INTERRUPTED = 130

_PROG = "gearwatch-agent"

DEFAULT_LOG_LEVEL = "INFO"
"""The agent's log level without ``--log-level``: connects, gaps and summaries show."""

_LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def _rate(text: str) -> str | float:
    if text in ("realtime", "max"):
        return text
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0:
        raise argparse.ArgumentTypeError("expected realtime, max or revolutions per second > 0")
    return value


def _period(text: str | None) -> str | float | None:
    """``--period``: ``estimate`` or a number (checked with the source's other keys)."""
    if text is None or text == "estimate":
        return text
    try:
        return float(text)
    except ValueError:
        return text  # the source's schema names the key and what it expects


def _channel_columns(text: str) -> int | list[int]:
    """``--channel``: one column (the default channel), or ``0,2,3`` (channels ch0, ch2, ch3)."""
    try:
        columns = [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError("expected C or a list C,C,... of columns") from None
    return columns[0] if "," not in text else columns


def _named_channels(text: str) -> list[dict[str, Any]]:
    """``--vibration-channels drive_end=0,nde=2``: named channels and their columns."""
    out = []
    for part in text.split(","):
        name, sep, column = part.partition("=")
        if not sep or not name or not column.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected NAME=COLUMN,..., got {part!r}")
        out.append({"name": name.strip(), "column": int(column)})
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The agent's options, shared by ``gearwatch-agent`` and ``gearwatch agent``."""
    parser.add_argument("files", nargs="*", type=Path, metavar="FILE", help="recordings to send")
    parser.add_argument("--config", type=Path, metavar="YAML", help="agent configuration file")
    parser.add_argument("--server", metavar="HOST:PORT", help="the gearwatch server")
    parser.add_argument("--asset", metavar="ID", help="the asset id")
    parser.add_argument("--agent-id", metavar="NAME", help="names this agent in server logs")
    parser.add_argument(
        "--source",
        metavar="TYPE",
        help="simulator, file, tacho, stdin, pipe, soundcard, or a plugin's (gearwatch plugins)",
    )
    framing = parser.add_argument_group("framing")
    framing.add_argument("--samples-per-rev", type=int, metavar="N", help="default 1200")
    framing.add_argument("--fs", type=float, metavar="HZ", help="sampling rate of the files")
    framing.add_argument("--rpm", type=float, metavar="RPM", help="constant shaft speed")
    files = parser.add_argument_group("file, tacho, stdin and pipe sources")
    files.add_argument(
        "--channel",
        type=_channel_columns,
        metavar="C[,C...]",
        help="0-based vibration channel; stdin, pipe, soundcard: a list for several sensors "
        "(0,2: channels ch0 and ch2, one frame each per revolution)",
    )
    files.add_argument(
        "--vibration-channels",
        type=_named_channels,
        metavar="NAME=C,...",
        help="stdin, pipe, soundcard: several sensors with names (drive_end=0,nde=2), each "
        "cut at the same revolutions and labelled channel=NAME on the server",
    )
    files.add_argument("--tacho-channel", type=int, metavar="C", help="0-based pulse channel")
    files.add_argument(
        "--channels", type=int, metavar="N", help="stdin, pipe: interleaved float32 channels (1)"
    )
    files.add_argument(
        "--load-channel",
        type=int,
        metavar="C",
        help="stdin, pipe: 0-based load channel; each revolution's mean is sent as its load",
    )
    files.add_argument(
        "--path", metavar="PATH", help="pipe: a named pipe to read or a UNIX socket to connect to"
    )
    files.add_argument(
        "--tacho-level", type=float, metavar="V", help="stdin, pipe: the pulse's edge level"
    )
    files.add_argument("--variable", metavar="NAME", help="array in a .mat file")
    files.add_argument(
        "--mesh-teeth",
        type=int,
        metavar="Z",
        help="no tacho: speed from the mesh line of a Z-tooth gear (needs --fs, --rpm)",
    )
    files.add_argument(
        "--period",
        metavar="estimate|N",
        help="file: samples per revolution of a recording of unknown rate (estimate: measured)",
    )
    files.add_argument(
        "--period-teeth", type=int, metavar="Z", help="file: --period estimate from the mesh line"
    )
    files.add_argument(
        "--period-range",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        help="file: samples per revolution lie in this range (for --period estimate)",
    )
    files.add_argument(
        "--rate",
        type=_rate,
        metavar="realtime|max|N",
        help="pace: the recording's own speed, as fast as acknowledged, or N revolutions/s",
    )
    link = parser.add_argument_group("transport")
    link.add_argument("--batch-revolutions", type=int, metavar="N", help="per message (16)")
    link.add_argument("--max-latency", type=float, metavar="S", help="batch wait bound (0.5)")
    link.add_argument("--buffer-revolutions", type=int, metavar="N", help="unacked kept (4096)")
    link.add_argument(
        "--buffer-dir", metavar="DIR", help="keep unacknowledged revolutions on disk in DIR"
    )
    link.add_argument(
        "--buffer-max-bytes", type=int, metavar="N", help="disk buffer bound (256 MiB)"
    )
    link.add_argument(
        "--buffer-fsync", choices=["always", "batch", "never"], help="disk buffer fsync (batch)"
    )
    link.add_argument(
        "--connect-timeout", type=float, metavar="S", help="longest outage before giving up (30)"
    )
    link.add_argument(
        "--summary-interval",
        type=float,
        metavar="S",
        help=f"seconds between summary lines and between rejection lines of one reason "
        f"({DEFAULT_SUMMARY_INTERVAL:g})",
    )
    parser.add_argument(
        "--log-level",
        dest="agent_log_level",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help=f"default {DEFAULT_LOG_LEVEL}: connects, reconnects, gaps and a periodic summary",
    )
    add_security_arguments(parser)


def register(subparsers: Any) -> None:
    """Add the ``agent`` subcommand to the ``gearwatch`` parser (it sets ``func``)."""
    parser = subparsers.add_parser(
        "agent",
        help="stream an asset's revolutions to a gearwatch server",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def _overrides(args: argparse.Namespace, base: Any) -> dict[str, Any]:
    """The options given, as dotted configuration keys."""
    out: dict[str, Any] = {}
    base_source = base.get("source") if isinstance(base, dict) else None
    base_type = base_source.get("type") if isinstance(base_source, dict) else None
    if args.source is not None and args.source != base_type:
        out["source"] = {"type": args.source}  # another type: the file's keys do not apply
    pairs = {
        "server": args.server,
        "asset": args.asset,
        "agent_id": args.agent_id,
        "framing.samples_per_rev": args.samples_per_rev,
        "framing.fs": args.fs,
        "framing.rpm": args.rpm,
        "source.channel": args.channel,
        "source.vibration_channels": args.vibration_channels,
        "source.tacho_channel": args.tacho_channel,
        "source.channels": args.channels,
        "source.load_channel": args.load_channel,
        "source.path": args.path,
        "source.tacho_level": args.tacho_level,
        "source.variable": args.variable,
        "source.mesh_teeth": args.mesh_teeth,
        "source.period": _period(args.period),
        "source.period_teeth": args.period_teeth,
        "source.period_range": args.period_range,
        "source.rate": args.rate,
        "source.paths": [str(f) for f in args.files] or None,
        "batch.revolutions": args.batch_revolutions,
        "batch.max_latency_seconds": args.max_latency,
        "buffer.max_revolutions": args.buffer_revolutions,
        "buffer.path": args.buffer_dir,
        "buffer.max_bytes": args.buffer_max_bytes,
        "buffer.fsync": args.buffer_fsync,
        "connect_timeout_seconds": args.connect_timeout,
        "summary_interval_seconds": args.summary_interval,
    }
    out.update({key: value for key, value in pairs.items() if value is not None})
    out.update(security_overrides(args, base))
    return out


def config_from_args(args: argparse.Namespace) -> AgentConfig:
    """The configuration file (if any) with the options applied, checked."""
    base = read_yaml(args.config) if args.config is not None else None
    origin = "command line" if args.config is None else str(args.config)
    overrides = _overrides(args, base)
    if args.config is not None and overrides:
        origin = f"{args.config} (with command-line options)"
    return parse_config(with_overrides(base, overrides, origin), origin)


@contextlib.contextmanager
def _signals(client: StreamClient) -> Iterator[None]:
    """SIGTERM or a first Ctrl-C: finish what is buffered; a second Ctrl-C: stop now."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    interrupts = 0

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal interrupts
        interrupts += 1
        if signum == signal.SIGINT and interrupts > 1:
            client.abort()
        else:
            print(f"{_PROG}: stopping after the buffered revolutions", file=sys.stderr)
            client.stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _report(config: AgentConfig, source: Source, result: TransportResult) -> int:
    if isinstance(source, ReportingSource):
        for line in source.problems():
            print(f"{_PROG}: {line}", file=sys.stderr)
    print(
        f"{config.asset}: {result.sent} revolutions sent, {result.acknowledged} acknowledged, "
        f"{result.rejected_total} rejected ({result.resent} resent, "
        f"{result.reconnects} reconnects)"
    )
    if result.overruns:
        print(
            f"{_PROG}: {result.overruns} revolutions lost in acquisition (overruns); "
            "reported to the server as gaps",
            file=sys.stderr,
        )
    if result.dropped or result.damaged:
        print(
            f"{_PROG}: the buffer lost {result.dropped} revolutions (full) and found "
            f"{result.damaged} damaged; both were reported to the server",
            file=sys.stderr,
        )
    if result.rejected_total:
        print(f"{_PROG}: the server rejected {result.rejected_total} revolutions:", file=sys.stderr)
        for reason, count in sorted(result.rejected.items()):
            print(f"  {reason}: {count} (e.g. {result.examples.get(reason, '')})", file=sys.stderr)
        return EXIT_REJECTED
    if result.unacknowledged:
        print(
            f"{_PROG}: interrupted with {result.unacknowledged} revolutions unacknowledged",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    return EXIT_OK


def configure_logging(level: str | None) -> None:
    """The agent's log level: ``level`` if given, else INFO (DEBUG if already set).

    ``gearwatch`` configures logging before the subcommand runs, at its own
    ``--log-level`` (WARNING unless given); an agent is read through its log,
    so without its own ``--log-level`` it lowers that to INFO, and keeps a
    DEBUG asked for on the ``gearwatch`` command line.
    """
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(format=_LOG_FORMAT)
    if level is not None:
        root.setLevel(level)
    elif root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(DEFAULT_LOG_LEVEL)


def run(args: argparse.Namespace) -> int:
    """Run the agent with parsed options; returns the exit status."""
    configure_logging(getattr(args, "agent_log_level", None))
    try:
        config = config_from_args(args)
        source = build_source(config.source, config.framing)
        security = load_security(config.tls, config.token_file, where=config.origin)
    except ConfigError as exc:
        print(f"{_PROG}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        store = open_store(config.buffer, config.asset)
    except DiskBufferError as exc:
        print(f"{_PROG}: {exc}", file=sys.stderr)
        return EXIT_FATAL
    timeout = config.connect_timeout_seconds
    client = StreamClient(
        config.server,
        config.asset,
        agent_id=config.agent_id,
        batch_revolutions=config.batch.revolutions,
        max_latency_seconds=config.batch.max_latency_seconds,
        max_buffer_revolutions=config.buffer.max_revolutions,
        connect_timeout_seconds=timeout,
        handshake_timeout_seconds=10.0 if timeout is None else min(10.0, timeout),
        security=security,
        store=store,
        summary_interval_seconds=config.summary_interval_seconds,
        heartbeat_seconds=config.heartbeat_seconds,
        ack_timeout_seconds=config.ack_timeout_seconds,
    )
    try:
        with _signals(client):
            result = client.run(source.blocks())
    except ServerUnreachableError as exc:
        print(f"{_PROG}: server unreachable: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except TransportError as exc:
        print(f"{_PROG}: {exc}", file=sys.stderr)
        return EXIT_FATAL
    finally:
        if store is not None:
            store.close()
    return _report(config, source, result)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``gearwatch-agent``; returns the exit status."""
    parser = CommandParser(
        prog=_PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())

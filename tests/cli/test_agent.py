"""``gearwatch-agent``: exit codes against a real server on loopback."""

from __future__ import annotations

import argparse
import socket
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from gearwatch.cli import agent as cli
from gearwatch.server.admin_service import AssetStatusData
from gearwatch.server.frames import Rejection, ValidFrame
from gearwatch.server.grpc_service import build_grpc_server

SPR = 8


@dataclass
class Sink:
    """Commits in memory; ``established`` fixes each asset's revolution length."""

    established: dict[str, int] = field(default_factory=dict)
    applied: list[int] = field(default_factory=list)
    rejected: list[Rejection] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        return {a: None for a in assets}

    def samples_per_rev(self, asset: str) -> int | None:
        return self.established.get(asset)

    def channels(self, asset: str) -> frozenset[str]:
        return frozenset()  # none held before a stream: the stream's own are counted

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        with self.lock:
            self.applied.extend(f.sequence for f in frames)
            return frames[-1].sequence

    def reject(self, rejection: Rejection) -> None:
        self.rejected.append(rejection)

    def agent_connected(self, delta: int) -> None:
        pass


class NoAdmin:
    def relearn(self, asset: str) -> bool:
        return False

    def status(self) -> list[AssetStatusData]:
        return []


@pytest.fixture
def sink() -> Sink:
    return Sink()


@pytest.fixture
def target(sink: Sink) -> Iterator[str]:
    server, _, port = build_grpc_server(sink, NoAdmin(), "127.0.0.1:0", max_workers=8)
    server.start()
    try:
        yield f"127.0.0.1:{port}"
    finally:
        server.stop(0).wait(10)


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    path = tmp_path / "run.npy"
    np.save(path, np.sin(np.arange(25 * SPR) / 3.0))  # 25 angular revolutions
    return path


def agent(target: str, *extra: str) -> list[str]:
    return [
        "--server",
        target,
        "--asset",
        "gb1",
        "--source",
        "file",
        "--samples-per-rev",
        str(SPR),
        "--rate",
        "max",
        "--connect-timeout",
        "5",
        *extra,
    ]


def test_exit_0_once_every_frame_is_acknowledged(
    target: str, sink: Sink, recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(agent(target, str(recording), str(recording))) == cli.EXIT_OK
    assert sink.applied == list(range(50))
    out = capsys.readouterr().out
    assert "50 revolutions sent, 50 acknowledged, 0 rejected" in out


def test_nonzero_with_reasons_and_counts_when_frames_are_rejected(
    target: str, sink: Sink, recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sink.established["gb1"] = 2 * SPR  # the server knows this asset with another length
    assert cli.main(agent(target, str(recording))) == cli.EXIT_REJECTED
    err = capsys.readouterr().err
    assert "rejected 25 revolutions" in err
    assert "wrong_length: 25" in err
    assert sink.applied == []


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_nonzero_with_a_clear_message_when_the_server_is_unreachable(
    recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = agent(f"127.0.0.1:{free_port()}", str(recording))
    args[args.index("--connect-timeout") + 1] = "0.5"
    assert cli.main(args) == cli.EXIT_UNREACHABLE
    err = capsys.readouterr().err
    assert "server unreachable" in err and "0.5 s" in err


def test_configuration_errors_exit_2_naming_the_key(
    target: str, recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = agent(target, str(recording))
    args[args.index("--asset") + 1] = "not an id"
    assert cli.main(args) == cli.EXIT_USAGE
    assert "command line: asset: expected" in capsys.readouterr().err


def test_config_file_with_overrides(
    target: str, sink: Sink, recording: Path, tmp_path: Path
) -> None:
    config = tmp_path / "agent.yaml"
    config.write_text(
        "server: localhost:1\n"
        "asset: gb1\n"
        "source: {type: simulator, rate: max, max_revolutions: 5}\n"
        f"framing: {{samples_per_rev: {SPR}}}\n"
        "batch: {revolutions: 4, max_latency_seconds: 0.1}\n"
    )
    # --server wins over the file, and --source file replaces the simulator's keys.
    args = ["--config", str(config), "--server", target, "--source", "file", str(recording)]
    assert cli.main(args) == cli.EXIT_OK
    assert sink.applied == list(range(25))


def test_missing_file_is_a_fatal_source_error(
    target: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(agent(target, str(tmp_path / "absent.npy"))) == cli.EXIT_FATAL
    assert "absent.npy" in capsys.readouterr().err


def test_register_adds_the_agent_subcommand() -> None:
    parser = argparse.ArgumentParser(prog="gearwatch")
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["agent", "--server", "h:1", "--asset", "gb1", "f.npy"])
    assert args.func is cli.run
    assert args.server == "h:1" and args.files == [Path("f.npy")]

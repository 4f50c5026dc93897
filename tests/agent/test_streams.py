"""The stdin and pipe sources: interleaved float32 in reads of any size, bad input counted."""

from __future__ import annotations

import io
import os
import socket
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.agent.channels import ChannelCutter, VibrationChannel
from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.source_plugins import build_source
from gearwatch.agent.sources import RevolutionBlock, Source
from gearwatch.agent.stream_framing import AngularCutter
from gearwatch.agent.streams import StreamSource

SPR = 16


class Trickle:
    """A byte stream that answers each read with a few bytes, splitting samples."""

    def __init__(self, data: bytes, sizes: tuple[int, ...] = (1, 3, 7, 64, 5)) -> None:
        self._data, self._sizes, self._k, self.closed = data, sizes, 0, False

    def read(self, size: int) -> bytes:
        take = min(size, self._sizes[self._k % len(self._sizes)])
        self._k += 1
        chunk, self._data = self._data[:take], self._data[take:]
        return chunk

    def close(self) -> None:
        self.closed = True


def frames(revolutions: int, channels: int = 1) -> NDArray[np.float32]:
    values = np.arange(revolutions * SPR * channels, dtype=np.float32)
    return values.reshape(-1, channels)


def rows(source: Source) -> tuple[NDArray[np.float64], list[RevolutionBlock]]:
    blocks = list(source.blocks())
    return np.concatenate([b.samples for b in blocks]), blocks


def stream_source(data: bytes, channels: int = 1, channel: int = 0) -> tuple[StreamSource, Trickle]:
    trickle = Trickle(data)
    source = StreamSource(
        "test",
        lambda: trickle,
        samples_per_rev=SPR,
        channels=channels,
        tacho_channel=None,
        cutter=ChannelCutter((VibrationChannel("", channel),), lambda: AngularCutter(SPR)),
        speed_rpm=900.0,
    )
    return source, trickle


def test_samples_split_across_reads_are_put_together() -> None:
    data = frames(5, channels=3)
    source, trickle = stream_source(data.astype("<f4").tobytes(), channels=3, channel=2)
    got, blocks = rows(source)
    np.testing.assert_array_equal(got, data[:, 2].reshape(5, SPR))
    assert trickle.closed and source.problems() == []
    assert all(b.speeds() == [900.0] * len(b) for b in blocks)
    stamps = np.concatenate([b.timestamps for b in blocks])
    assert np.all(np.diff(stamps) >= 0)


def test_nan_revolutions_and_a_trailing_partial_sample_are_left_out_and_counted() -> None:
    data = frames(4)
    data[SPR + 3, 0] = np.nan  # the second revolution
    data[3 * SPR, 0] = np.inf  # the fourth
    source, _ = stream_source(data.astype("<f4").tobytes() + b"\x00\x01")
    got, _ = rows(source)
    np.testing.assert_array_equal(
        got, data[[*range(SPR), *range(2 * SPR, 3 * SPR)], 0].reshape(2, SPR)
    )
    assert source.problems() == [
        "test: 2 revolutions with NaN or infinite samples left out (not sent)",
        "test: the input ended inside a sample: 2 trailing bytes ignored (frames are 1 × 4 bytes)",
    ]


def config(kind: str, **options: object) -> SourceConfig:
    return SourceConfig(kind, {"type": kind, **options}, "agent.yaml")


def test_stdin_source_reads_the_process_standard_input(monkeypatch: pytest.MonkeyPatch) -> None:
    data = frames(7, channels=2)
    raw = io.BytesIO(data.astype("<f4").tobytes())
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(raw))
    source = build_source(
        config("stdin", channels=2, channel=1), FramingConfig(samples_per_rev=SPR)
    )
    got, blocks = rows(source)
    np.testing.assert_array_equal(got, data[:, 1].reshape(7, SPR))
    assert blocks[0].speed_rpm is None


def test_a_tacho_channel_gives_one_revolution_between_pulses_and_its_speed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fs, period, pulses = 8000.0, 400, 12
    n = period * pulses + 200
    t = np.arange(n)
    tacho = ((t % period) < 30).astype(np.float32) * 4.0
    tacho[:100] = 0.0  # the first pulse at 400: every revolution's kernel lies inside
    data = np.column_stack([tacho, np.sin(t / 9.0)]).astype("<f4")
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(data.tobytes())))
    source = build_source(
        config("stdin", channels=2, channel=1, tacho_channel=0),
        FramingConfig(samples_per_rev=SPR * 4, fs=fs),
    )
    got, blocks = rows(source)
    assert got.shape == (pulses - 1, SPR * 4)  # edges at 400 … 4800: 12 edges, 11 revolutions
    speeds = [s for b in blocks for s in b.speeds()]
    assert speeds == pytest.approx([60.0 * fs / period] * (pulses - 1))


@pytest.mark.parametrize(
    ("kind", "options", "framing", "match"),
    [
        ("stdin", {"channel": 2}, FramingConfig(), r"source\.channel: expected a channel below"),
        ("stdin", {"channels": 0}, FramingConfig(), r"source\.channels: expected an integer >= 1"),
        ("stdin", {"channels": 2, "tacho_channel": 1}, FramingConfig(), r"framing\.fs: expected"),
        ("stdin", {}, FramingConfig(fs=1000.0), r"framing\.rpm: expected the shaft speed"),
        ("stdin", {"rate": "max"}, FramingConfig(), r"unknown key\(s\) in source: rate"),
        ("stdin", {"tacho_level": 1.0}, FramingConfig(), r"source\.tacho_level: expected no value"),
        ("pipe", {}, FramingConfig(), r"source\.path: required key is missing"),
        (
            "pipe",
            {"path": "/no/such/fifo"},
            FramingConfig(),
            r"source\.path: expected a named pipe",
        ),
    ],
)
def test_stream_configuration_errors_name_the_key(
    kind: str, options: dict[str, object], framing: FramingConfig, match: str
) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        build_source(config(kind, **options), framing)
    assert str(info.value).startswith("agent.yaml: ")


def test_pipe_source_reads_a_named_pipe_until_the_writer_closes(tmp_path: Path) -> None:
    fifo = tmp_path / "daq.fifo"
    os.mkfifo(fifo)
    data = frames(9).astype("<f4").tobytes()

    def write() -> None:
        with open(fifo, "wb") as out:  # blocks until the agent opens its end
            for start in range(0, len(data), 100):
                out.write(data[start : start + 100])
                out.flush()

    writer = threading.Thread(target=write)
    writer.start()
    source = build_source(config("pipe", path=str(fifo)), FramingConfig(samples_per_rev=SPR))
    got, _ = rows(source)
    writer.join(10)
    assert got.shape == (9, SPR)


@pytest.fixture
def served_socket(tmp_path: Path) -> Iterator[tuple[Path, bytes]]:
    path = Path(f"/tmp/gw-{os.getpid()}-{tmp_path.name[-8:]}.sock")  # sun_path is short
    data = frames(6).astype("<f4").tobytes()
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            for start in range(0, len(data), 37):
                conn.sendall(data[start : start + 37])

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        yield path, data
    finally:
        thread.join(10)
        server.close()
        path.unlink(missing_ok=True)


def test_pipe_source_connects_to_a_unix_socket(served_socket: tuple[Path, bytes]) -> None:
    path, data = served_socket
    source = build_source(config("pipe", path=str(path)), FramingConfig(samples_per_rev=SPR))
    got, _ = rows(source)
    np.testing.assert_array_equal(got.ravel(), np.frombuffer(data, dtype="<f4"))

"""The ``soundcard`` source through a real PortAudio stream: JACK's dummy backend, no mocks.

A JACK server (``jackd --no-realtime -d dummy -r 48000``, its own server name
so parallel runs do not meet) carries a known signal from a JACK client of
this test into the ``PortAudio:in_*`` ports that ``sounddevice.InputStream``
opens (``PortAudio``, or ``PortAudio-01`` when this process's own PortAudio
already holds the name): a 0.5-amplitude sine at order 100 of a 600 rpm shaft (1 kHz) on
channel 0, a once-per-revolution pulse on channel 1, for exactly 20
revolutions. The source must cut the 19 revolutions between the 20 pulses,
each of RMS 0.5/√2 and speed 600 rpm. Needs Debian's ``jackd2`` and
``libportaudio2`` and the Python ``sounddevice`` and ``JACK-Client``
packages (``tests/run.sh`` installs them); without them the test skips, and
in CI (``CI`` set) it fails.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from gearwatch.agent.config import FramingConfig, SourceConfig
from gearwatch.agent.sources import RevolutionBlock, build_source

FS = 48_000
REVOLUTION = 4800  # samples: 10 rev/s, 600 rpm
ORDER = 100  # 1 kHz
AMPLITUDE = 0.5
PLAYED = 20  # revolutions played, each starting with a pulse
SPR = 1024
LEAD = FS // 4  # silence first: the first pulse's rising edge must be seen
PERIOD = 4096  # JACK frames per cycle: long cycles make xruns on a busy machine rarer
ATTEMPTS = 3
CAPTURE = 3  # JACK capture ports, so PortAudio offers 3 inputs: vibration, tacho, load
SERVERS = itertools.count()
LOAD_MEAN, LOAD_SWING = 0.3, 0.2  # the load channel's signal (`played_load`)


def missing(message: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{message}; CI is set, so this fails instead of skipping")
    pytest.skip(message)


@pytest.fixture
def jack_server(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A JACK dummy server of this test's own, and PortAudio re-initialised to see it."""
    if shutil.which("jackd") is None:
        missing("jackd not found: apt-get install jackd2 libportaudio2")
    try:
        import jack  # noqa: F401
        import sounddevice
    except (ImportError, OSError) as exc:
        missing(
            f"sounddevice/JACK-Client not importable ({exc}): pip install sounddevice JACK-Client"
        )
    name = f"gearwatch-test-{os.getpid()}-{next(SERVERS)}"  # a fresh name per test
    monkeypatch.setenv("JACK_DEFAULT_SERVER", name)
    monkeypatch.setenv("JACK_NO_AUDIO_RESERVATION", "1")
    server = subprocess.Popen(
        [
            *("jackd", "--no-realtime", "-n", name, "-d", "dummy"),
            *("-r", str(FS), "-p", str(PERIOD), "-C", str(CAPTURE)),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for_server(name, server)
        sounddevice._terminate()  # PortAudio lists JACK's devices only if it runs at init
        sounddevice._initialize()
        yield name
    finally:
        sounddevice._terminate()  # before jackd goes: PortAudio's JACK host asserts otherwise
        server.terminate()
        server.wait(10)
        sounddevice._initialize()


def wait_for_server(name: str, server: subprocess.Popen[bytes]) -> None:
    import jack

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if server.poll() is not None:
            err = server.stderr.read().decode(errors="replace") if server.stderr else ""
            pytest.fail(f"jackd exited with {server.returncode}: {err[-500:]}")
        try:
            jack.Client("probe", servername=name, no_start_server=True).close()
            return
        except jack.JackError:
            time.sleep(0.1)
    pytest.fail("jackd did not start in 10 s")


def played_load(n: np.ndarray) -> np.ndarray:
    """The load played on the third output: a slow swing, sample ``n`` from the first pulse."""
    return LOAD_MEAN + LOAD_SWING * np.sin(2 * np.pi * n / (PLAYED * REVOLUTION))


class Player:
    """A JACK client playing the test signal, ``PLAYED`` revolutions from `go` on."""

    def __init__(self, server: str) -> None:
        import jack

        self.client = jack.Client("gearwatch-player", servername=server, no_start_server=True)
        self.outs = [self.client.outports.register(f"out_{i}") for i in range(CAPTURE)]
        self.started = threading.Event()
        self.position = 0
        self.client.set_process_callback(self.process)
        self.client.activate()

    def process(self, frames: int) -> None:
        vibration, pulse, load = (port.get_array() for port in self.outs)
        if not self.started.is_set():
            vibration[:] = 0.0
            pulse[:] = 0.0
            load[:] = 0.0
            return
        n = np.arange(self.position, self.position + frames) - LEAD
        playing = (n >= 0) & (n < PLAYED * REVOLUTION)
        vibration[:] = np.where(playing, AMPLITUDE * np.sin(2 * np.pi * ORDER * n / REVOLUTION), 0)
        pulse[:] = np.where(playing & (n % REVOLUTION < REVOLUTION // 10), 1.0, 0.0)
        load[:] = np.where(playing, played_load(n), 0.0)
        self.position += frames

    def wait_for(self, prefix: str, seconds: float) -> bool:
        """True once an input port named ``prefix…`` exists (within ``seconds``)."""
        deadline = time.monotonic() + seconds
        while not self.client.get_ports(prefix, is_input=True, is_audio=True):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def connect_to(self, prefix: str) -> None:
        deadline = time.monotonic() + 10
        while not (ports := self.client.get_ports(prefix, is_input=True, is_audio=True)):
            if time.monotonic() > deadline:
                pytest.fail(f"no JACK input port {prefix}*: {self.client.get_ports()}")
            time.sleep(0.05)
        for out, port in zip(self.outs, ports, strict=False):
            self.client.connect(out, port)

    def close(self) -> None:
        self.client.deactivate()
        self.client.close()


def record(server: str, device: int, **more: Any) -> list[RevolutionBlock]:
    """Play the signal once into the source's PortAudio stream; the blocks it cut."""
    options: dict[str, Any] = {
        "type": "soundcard",
        "device": device,
        "channels": 2,
        "tacho_channel": 1,
        "tacho_level": 0.5,
        "seconds": 4.0,
        **more,
    }
    source = build_source(
        SourceConfig("soundcard", options, "test"), FramingConfig(samples_per_rev=SPR, fs=FS)
    )
    player = Player(server)
    got: list[RevolutionBlock] = []
    reader = threading.Thread(target=lambda: got.extend(source.blocks()), daemon=True)
    try:
        reader.start()
        player.connect_to("PortAudio.*:in_")
        player.started.set()
        reader.join(15)
    finally:
        player.close()
    assert not reader.is_alive(), "the source did not stop after its 4 s"
    return got


def test_revolutions_recorded_through_portaudio_have_the_played_count_and_amplitude(
    jack_server: str,
) -> None:
    import sounddevice

    device = next(
        i for i, d in enumerate(sounddevice.query_devices()) if d["max_input_channels"] >= 2
    )
    for attempt in range(ATTEMPTS):
        got = record(jack_server, device)
        lost = sum(b.lost_before for b in got)
        if got and not lost:
            break
        # An xrun on a busy shared machine, or a stream that never got the
        # player's samples (the JACK graph not connected in time): reported, but
        # the count can then not be checked; try again, and say so.
        print(
            f"attempt {attempt + 1}: {len(got)} blocks recorded, "
            f"PortAudio reported overruns of {lost} revolutions"
        )
    else:
        pytest.fail(f"an overrun or no samples in each of {ATTEMPTS} attempts: machine too busy?")
    rows = np.concatenate([b.samples for b in got])
    speeds = np.concatenate([b.speeds() for b in got]).astype(float)
    rms = np.sqrt(np.mean(rows**2, axis=1))
    spectrum = np.abs(np.fft.rfft(rows, axis=1)).mean(axis=0)
    print(
        f"recorded {rows.shape[0]} revolutions, RMS {rms.min():.5f}..{rms.max():.5f}, "
        f"speed {speeds.min():.3f}..{speeds.max():.3f} rpm, peak at order {spectrum.argmax()}"
    )
    assert rows.shape == (PLAYED - 1, SPR)  # the revolutions between the 20 pulses
    np.testing.assert_allclose(rms, AMPLITUDE / np.sqrt(2), rtol=0.005)
    np.testing.assert_allclose(speeds, 600.0, rtol=1e-3)
    assert spectrum.argmax() == ORDER

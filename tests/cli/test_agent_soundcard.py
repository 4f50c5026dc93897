"""``gearwatch agent --source soundcard`` end to end: JACK → PortAudio → agent → gRPC → server.

The JACK dummy server and the player are those of ``tests/agent/test_soundcard.py``
(skip without JACK, fail in CI); the agent is a real process, the server a
real one, and its count of the asset's revolutions on /metrics the proof.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

from gearwatch.server.app import ServerApp
from tests.agent.test_soundcard import FS, PLAYED, Player, jack_server
from tests.cli.test_agent_sources import agent_command, counted, server

pytestmark = pytest.mark.integration

__all__ = ["jack_server", "server"]  # fixtures, imported to be found

ATTEMPTS = 3


def test_the_server_counts_the_revolutions_played_into_the_sound_card(
    jack_server: str, server: ServerApp, tmp_path: Path
) -> None:
    import sounddevice

    device = next(
        i for i, d in enumerate(sounddevice.query_devices()) if d["max_input_channels"] >= 2
    )
    config = tmp_path / "agent.yaml"
    config.write_text(
        "source:\n  type: soundcard\n"
        f"  device: {device}\n  channels: 2\n  tacho_channel: 1\n  tacho_level: 0.5\n"
        "  seconds: 5\n"
        f"framing:\n  samples_per_rev: 1024\n  fs: {FS}\n"
    )
    for attempt in range(ATTEMPTS):
        asset = f"card-{attempt}"
        command = agent_command(server, asset, "--config", str(config))
        agent = subprocess.Popen(
            # gearwatch --log-level INFO agent ...: the connect is logged at INFO
            [*command[:3], "--log-level", "INFO", *command[3:]],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        player = Player(jack_server)
        try:
            if not player.wait_for("PortAudio.*:in_", 20):
                agent.kill()
                ports = player.client.get_ports()
                pytest.fail(f"no PortAudio input ({ports}): {agent.communicate()[1]}")
            player.connect_to("PortAudio.*:in_")
            player.started.set()
            out, err = agent.communicate(timeout=60)
        finally:
            player.close()
            if agent.poll() is None:
                agent.kill()
        assert agent.returncode == 0, err
        if "lost in acquisition" not in err:
            break
        print(f"attempt {attempt + 1}: an xrun on a busy machine, reported as a gap; again")
    else:
        pytest.fail(f"an overrun in each of {ATTEMPTS} attempts: machine too busy?")
    assert f"{asset}: {PLAYED - 1} revolutions sent, {PLAYED - 1} acknowledged" in out, out + err
    assert "connected to 127.0.0.1" in err, err
    deadline = time.monotonic() + 10
    while counted(server, asset) < PLAYED - 1 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert counted(server, asset) == PLAYED - 1

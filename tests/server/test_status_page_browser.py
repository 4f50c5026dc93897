"""The status page in a real headless browser (Debian's ``chromium``): screenshots and the DOM.

The server is real (`tests.server.status_fleet`: a spalled gearbox and two
healthy ones over real gRPC); chromium loads ``/`` and ``/asset/ID`` from its
metrics port, and the screenshots are decoded here (PNG with ``zlib`` and
numpy) to find what a person would see: the table's header, the flagged
row's red right below it, and the trend plot's score and S_d lines inside the
chart's frame. ``--dump-dom`` gives the rows the browser parsed.

Without chromium the test skips, except under ``CI=true`` where it fails:
``tests/run.sh`` installs it as root.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.server.app import ServerApp
from tests.server.status_fleet import FAULTY, HEALTHY, fleet_server

pytestmark = pytest.mark.integration

WIDTH, HEIGHT = 1000, 900
HEADER = (0xE8, 0xE8, 0xE8)  # th background
ALARM = (0xF4, 0xB6, 0xB6)  # tr.alarm td background
FRAME = (0x88, 0x88, 0x88)  # the chart's frame


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is missing under CI: tests/run.sh installs Debian's chromium")
        pytest.skip("chromium is not installed (Debian's `chromium`; tests/run.sh installs it)")
    return found


def browse(url: str, profile: Path, *options: str) -> subprocess.CompletedProcess[str]:
    """Run headless chromium on ``url`` with ``options``; its status and output."""
    command = [
        _chromium(),
        "--headless",
        "--disable-gpu",
        "--hide-scrollbars",
        "--no-first-run",
        f"--user-data-dir={profile}",
        f"--window-size={WIDTH},{HEIGHT}",
        *(["--no-sandbox"] if os.geteuid() == 0 else []),
        *options,
        url,
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def screenshot(url: str, tmp: Path, name: str) -> NDArray[np.uint8]:
    """The page as chromium draws it: an (HEIGHT, WIDTH, 3) RGB array."""
    path = tmp / f"{name}.png"
    browse(url, tmp / f"profile-{name}", f"--screenshot={path}")
    return decode_png(path.read_bytes())


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else b if pb <= pc else c


def decode_png(data: bytes) -> NDArray[np.uint8]:
    """An 8-bit RGB or RGBA, non-interlaced PNG as an RGB array (what chromium writes)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", b""
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat += body
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", header)
    assert depth == 8 and colour in (2, 6) and interlace == 0, (depth, colour, interlace)
    channels = 3 if colour == 2 else 4
    stride = width * channels
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, stride + 1)
    out = np.zeros((height, stride), dtype=np.uint8)
    previous = np.zeros(stride, dtype=np.uint8)
    for y in range(height):
        kind, line = int(raw[y, 0]), raw[y, 1:]
        if kind == 0:
            row = line.copy()
        elif kind == 1:
            row = np.cumsum(line.reshape(width, channels), axis=0, dtype=np.uint8).ravel()
        elif kind == 2:
            row = line + previous
        else:
            row = np.zeros(stride, dtype=np.uint8)
            cur, up, given = row, previous.tolist(), line.tolist()
            for x in range(stride):
                left = int(cur[x - channels]) if x >= channels else 0
                corner = up[x - channels] if x >= channels else 0
                guess = (left + up[x]) // 2 if kind == 3 else _paeth(left, up[x], corner)
                cur[x] = (given[x] + guess) & 0xFF
        out[y], previous = row, row
    return out.reshape(height, width, channels)[:, :, :3]


def near(
    image: NDArray[np.uint8], colour: tuple[int, int, int], tolerance: int = 24
) -> NDArray[np.bool_]:
    """Where ``image`` has ``colour`` (each channel within ``tolerance``)."""
    difference = np.abs(image.astype(np.int16) - np.array(colour, dtype=np.int16))
    found: NDArray[np.bool_] = (difference <= tolerance).all(axis=2)
    return found


def rows_of(mask: NDArray[np.bool_], least: int) -> NDArray[np.intp]:
    """The image rows holding at least ``least`` pixels of ``mask``."""
    return np.flatnonzero(mask.sum(axis=1) >= least)


@pytest.fixture(scope="module", params=range(3), ids=lambda seed: f"seed{seed}")
def server(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerApp]:
    _chromium()
    state = tmp_path_factory.mktemp("browser") / "state.sqlite"
    with fleet_server(state, seed=request.param) as app:
        assert app.status_page is not None
        for _ in range(5):  # five points on each trend
            app.status_page.sample()
        yield app


def test_the_fleet_table_in_the_browser_has_the_flagged_row_first(
    server: ServerApp, tmp_path: Path
) -> None:
    url = f"http://127.0.0.1:{server.metrics_port}/"
    dom = browse(url, tmp_path / "profile-dom", "--dump-dom").stdout
    parsed = re.findall(r'<tr class="(\w+)" data-asset="([^"]+)">', dom)
    assets = [asset for _, asset in parsed]
    assert set(assets) == {FAULTY, *HEALTHY}
    assert parsed[0] == ("alarm", FAULTY)
    order = list(dict.fromkeys(assets))  # each asset once, in the table's order
    flagged = sorted({asset for css, asset in parsed if css == "alarm"})
    assert order[: len(flagged)] == flagged  # flagged first, by id

    image = screenshot(url, tmp_path, "fleet")
    header = rows_of(near(image, HEADER, 4), 300)  # the header row spans the table
    alarm = rows_of(near(image, ALARM, 4), 300)
    assert header.size >= 10 and alarm.size >= 10, (header.size, alarm.size)
    assert 0 < alarm.min() - header.max() <= 3  # the red rows start right under the header
    assert header.min() > 60  # below the page heading


def test_the_asset_page_in_the_browser_draws_the_trend_against_s_d(
    server: ServerApp, tmp_path: Path
) -> None:
    url = f"http://127.0.0.1:{server.metrics_port}/asset/{FAULTY}"
    dom = browse(url, tmp_path / "profile-dom", "--dump-dom").stdout
    assert f"<h1>{FAULTY}</h1>" in dom
    assert dom.count("<svg") >= 6 and "gear_health trend" in dom and "order spectrum" in dom

    image = screenshot(url, tmp_path, "asset")
    frame = near(image, FRAME, 6)
    frame_rows = rows_of(frame, 400)  # the top and bottom edges of each chart's frame
    assert frame_rows.size >= 2
    top = int(frame_rows.min())
    bottom = int(next(r for r in frame_rows if r > top + 100))  # the first chart's bottom edge
    inside = image[top + 2 : bottom - 1, :].astype(np.int16)
    red, green, blue = inside[:, :, 0], inside[:, :, 1], inside[:, :, 2]
    # hues, not exact colours: an anti-aliased line is its colour blended with white
    score = (blue - red >= 60) & (blue - green >= 30)
    threshold = (red - green >= 60) & (red - blue >= 60)
    score_columns = np.flatnonzero(score.any(axis=0))
    threshold_columns = np.flatnonzero(threshold.any(axis=0))
    # both lines are drawn across the chart (five samples span it); S_d dashed, so
    # its columns are more than the five C_dd = 1 dots (also red) could make
    assert score_columns.size >= 300, score_columns.size
    assert np.ptp(score_columns) >= 400
    assert threshold_columns.size >= 150, threshold_columns.size
    assert np.ptp(threshold_columns) >= 400

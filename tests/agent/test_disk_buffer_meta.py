"""The disk buffer's metadata is checksummed: a damaged or edited one is refused, not reread.

Issue 13, item 7: ``acked`` raised from 199 to 799 in ``meta.json`` made an
agent send nothing and exit 0 (300 buffered and 100 new revolutions lost), and
an ``offset`` of -150 silently dropped 150. The checksum is recomputed here
from the documented form (docs/delivery.md), not with the buffer's code.
"""

from __future__ import annotations

import json
import logging
import zlib
from pathlib import Path
from typing import Any

import pytest

from gearwatch.agent.disk_buffer import DiskBuffer, DiskBufferError
from gearwatch.cli.agent import EXIT_FATAL
from gearwatch.cli.agent import main as agent_main

MB = 1 << 20


def _filled(folder: Path, count: int = 500, acked: int = 199, offset: int = 0) -> None:
    with DiskBuffer(folder, max_bytes=MB, owner="gb1") as log:
        for i in range(count):
            log.append(f"rev-{i}".encode())
        log.offset = offset
        log.release(acked)


def _meta(folder: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((folder / "meta.json").read_text())
    return data


def _crc(fields: dict[str, Any]) -> str:
    """CRC-32 of every field but ``crc32``, as canonical JSON (sorted keys, no spaces)."""
    body = {k: v for k, v in fields.items() if k != "crc32"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return f"{zlib.crc32(text.encode()):08x}"


def _write(folder: Path, data: dict[str, Any]) -> None:
    (folder / "meta.json").write_text(json.dumps(data))


def _snapshot(folder: Path) -> dict[str, int]:
    return {p.name: zlib.crc32(p.read_bytes()) for p in folder.iterdir() if p.name != "lock"}


def test_the_checksum_is_the_documented_one(tmp_path: Path) -> None:
    _filled(tmp_path)
    data = _meta(tmp_path)
    assert data["format"] == 2 and data["acked"] == 199
    assert data["crc32"] == _crc(data)


@pytest.mark.parametrize(
    ("field", "value"),
    [("acked", 799), ("offset", -150), ("next", 900), ("gaps", [[0, 10, "buffer_full"]])],
)
def test_an_edited_field_is_refused_with_the_path_named(
    tmp_path: Path, field: str, value: object
) -> None:
    _filled(tmp_path)
    data = _meta(tmp_path)
    data[field] = value
    _write(tmp_path, data)
    before = _snapshot(tmp_path)
    with pytest.raises(DiskBufferError) as info:
        DiskBuffer(tmp_path, max_bytes=MB, owner="gb1")
    message = str(info.value)
    assert message.startswith(f"{tmp_path / 'meta.json'}: unreadable buffer metadata")
    assert "checksum" in message and "move the folder away" in message.lower()
    assert _snapshot(tmp_path) == before  # nothing reinterpreted, nothing rewritten


def test_the_agent_refuses_to_start_instead_of_exiting_0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """What the attack did: the agent sent nothing and reported success."""
    buffer = tmp_path / "buffer"
    _filled(buffer)
    data = _meta(buffer)
    data["acked"] = 799
    _write(buffer, data)
    code = agent_main(
        [
            "--server", "127.0.0.1:1", "--asset", "gb1", "--source", "simulator",
            "--buffer-dir", str(buffer), "--connect-timeout", "1",
        ]
    )  # fmt: skip
    assert code == EXIT_FATAL
    assert f"{buffer / 'meta.json'}: unreadable buffer metadata" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("changes", "why"),
    [
        ({"acked": 799}, "acked 799 is not below next 500"),
        ({"offset": -250}, "offset -250 gives record 200 a negative sequence number"),
        ({"gaps": [[450, 520, "buffer_full"]]}, "gap 450..520 outside"),
        ({"gaps": [[1, 2, "lost"]]}, "is not \\[first, last, reason\\]"),
        ({"acked": 10.0}, "acked is 10.0, expected an integer"),
        ({"offset": True}, "offset is True, expected an integer"),
    ],
)
def test_a_checksummed_file_no_buffer_writes_is_refused_too(
    tmp_path: Path, changes: dict[str, Any], why: str
) -> None:
    """The checksum guards against damage; the invariants against a consistent lie."""
    _filled(tmp_path)
    data = {**_meta(tmp_path), **changes}
    data["crc32"] = _crc(data)
    _write(tmp_path, data)
    with pytest.raises(DiskBufferError, match=why):
        DiskBuffer(tmp_path, max_bytes=MB, owner="gb1")


def test_a_missing_checksum_is_refused(tmp_path: Path) -> None:
    _filled(tmp_path)
    data = _meta(tmp_path)
    del data["crc32"]
    _write(tmp_path, data)
    with pytest.raises(DiskBufferError, match="checksum None does not match"):
        DiskBuffer(tmp_path, max_bytes=MB, owner="gb1")


def test_a_format_1_file_is_read_once_with_a_warning_and_rewritten(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A buffer left by an agent before the checksum (an upgrade mid-outage) is not lost."""
    _filled(tmp_path)
    data = _meta(tmp_path)
    del data["crc32"]
    data["format"] = 1
    _write(tmp_path, data)
    with caplog.at_level(logging.WARNING), DiskBuffer(tmp_path, max_bytes=MB, owner="gb1") as log:
        assert (log.first_sequence, log.held, log.offset) == (200, 300, 0)
    assert "without a checksum" in caplog.text
    rewritten = _meta(tmp_path)
    assert rewritten["format"] == 2 and rewritten["crc32"] == _crc(rewritten)


def test_a_format_1_file_breaking_the_invariants_is_refused(tmp_path: Path) -> None:
    _filled(tmp_path)
    data = {**_meta(tmp_path), "format": 1, "acked": 799}
    del data["crc32"]
    _write(tmp_path, data)
    with pytest.raises(DiskBufferError, match="acked 799 is not below next 500"):
        DiskBuffer(tmp_path, max_bytes=MB, owner="gb1")


def _state(log: DiskBuffer) -> tuple[object, ...]:
    return (log.first_sequence, log.next_sequence, log.held, log.offset, log.gaps)


def test_no_single_byte_change_is_read_as_something_else(tmp_path: Path) -> None:
    """Every byte of the file, three ways: refused, or read exactly as written."""
    _filled(tmp_path, count=50, acked=9, offset=1000)
    with DiskBuffer(tmp_path, max_bytes=MB, owner="gb1") as log:
        expected = _state(log)
    original = (tmp_path / "meta.json").read_bytes()
    accepted = 0
    for at in range(len(original)):
        for mask in (0x01, 0x20, 0xFF):
            data = bytearray(original)
            data[at] ^= mask
            (tmp_path / "meta.json").write_bytes(bytes(data))
            try:
                log = DiskBuffer(tmp_path, max_bytes=MB, owner="gb1")
            except DiskBufferError:
                continue
            with log:
                assert _state(log) == expected, (at, mask)
            accepted += 1
            (tmp_path / "meta.json").write_bytes(original)  # opening rewrote it
    assert accepted < len(original)  # only changes JSON ignores (spacing) may pass

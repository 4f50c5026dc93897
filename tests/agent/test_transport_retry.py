"""Which stream ends the agent retries: grpcio's real statuses for resets, from a raw HTTP/2 peer.

`RawPeer` is a minimal HTTP/2 server on a loopback socket that answers every
stream the way a proxy in trouble does (an ``RST_STREAM`` with a given error
code, an HTTP 500, a response without a gRPC status, a reply that does not
parse), so the statuses and details below are the ones grpcio really reports,
not strings copied by hand. The agent must keep retrying the resets (until
its connect timeout, since the peer never welcomes it) and stop at once on
the others.
"""

from __future__ import annotations

import logging
import random
import socket
import struct
import threading
from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from gearwatch.agent.activity import ActivityCounts, summary_line
from gearwatch.agent.sources import RevolutionBlock
from gearwatch.agent.transport import (
    Backoff,
    ServerUnreachableError,
    StreamClient,
    TransportError,
)
from gearwatch.agent.transport_retry import (
    AGENT_SIDE_CANCELS,
    RESET_SIGNATURES,
    RETRYABLE,
    classify,
)
from gearwatch.v1 import ingest_pb2

TIMEOUT = 10.0
SPR = 8
_GRPC_HEADERS = b"\x88\x0f\x10\x10application/grpc"  # :status 200, content-type (HPACK)
_STATUS_500 = b"\x8e"  # :status 500 (HPACK static table)


def _frame(kind: int, flags: int, stream: int, payload: bytes = b"") -> bytes:
    return (
        struct.pack(">I", len(payload))[1:]
        + bytes([kind, flags])
        + struct.pack(">I", stream)
        + payload
    )


class RawPeer:
    """An HTTP/2 server that answers each stream's HEADERS with ``mode`` (see `_answer`)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.streams = 0
        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen()
        self.port = int(self._sock.getsockname()[1])
        threading.Thread(target=self._accept, daemon=True).start()

    def close(self) -> None:
        self._sock.close()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            try:
                self._read(conn, 24)  # the client preface
                conn.sendall(_frame(4, 0, 0))  # our SETTINGS
                while True:
                    head = self._read(conn, 9)
                    kind, flags = head[3], head[4]
                    stream = int.from_bytes(head[5:], "big") & 0x7FFFFFFF
                    self._read(conn, int.from_bytes(head[:3], "big"))
                    if kind == 4 and not flags & 1:
                        conn.sendall(_frame(4, 1, 0))  # SETTINGS ack
                    elif kind == 1:
                        self.streams += 1
                        self._answer(conn, stream)
            except OSError:
                return

    @staticmethod
    def _read(conn: socket.socket, size: int) -> bytes:
        data = b""
        while len(data) < size:
            chunk = conn.recv(size - len(data))
            if not chunk:
                raise OSError("closed")
            data += chunk
        return data

    def _answer(self, conn: socket.socket, stream: int) -> None:
        kind, _, arg = self.mode.partition(":")
        if kind == "rst":  # a proxy resets the stream with this HTTP/2 error code
            conn.sendall(_frame(3, 0, stream, struct.pack(">I", int(arg))))
        elif kind == "rst-after-headers":
            conn.sendall(_frame(1, 4, stream, _GRPC_HEADERS))
            conn.sendall(_frame(3, 0, stream, struct.pack(">I", int(arg))))
        elif kind == "http500":  # an intermediary's own error page
            conn.sendall(_frame(1, 5, stream, _STATUS_500))
        elif kind == "no-status":  # HTTP 200 ended without a gRPC status
            conn.sendall(_frame(1, 5, stream, _GRPC_HEADERS))
        elif kind == "hold":  # answers nothing: the stream stays open
            pass
        elif kind == "garbage":  # a reply that is no ServerMessage
            conn.sendall(_frame(1, 4, stream, _GRPC_HEADERS))
            conn.sendall(_frame(0, 0, stream, b"\x00\x00\x00\x00\x05abcde"))


def _status_of(mode: str) -> tuple[grpc.StatusCode, str]:
    """What grpcio reports for a stream ``RawPeer(mode)`` answers."""
    peer = RawPeer(mode)
    try:
        with grpc.insecure_channel(f"127.0.0.1:{peer.port}") as channel:
            stream = channel.stream_stream(
                "/gearwatch.v1.Ingest/Stream",
                request_serializer=ingest_pb2.AgentMessage.SerializeToString,
                response_deserializer=ingest_pb2.ServerMessage.FromString,
            )
            hello = ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb1"]))
            call = stream(iter([hello]), timeout=TIMEOUT)
            with pytest.raises(grpc.RpcError) as info:
                list(call)
        err = info.value
        return err.code(), err.details() or ""  # type: ignore[attr-defined]
    finally:
        peer.close()


# Every HTTP/2 error code (RFC 9113 section 7): what grpcio makes of an RST_STREAM with it.
RESETS = {
    **{n: grpc.StatusCode.INTERNAL for n in (0, 1, 2, 3, 4, 5, 6, 9, 10, 13)},
    7: grpc.StatusCode.UNAVAILABLE,  # REFUSED_STREAM
    8: grpc.StatusCode.CANCELLED,  # CANCEL: HAProxy's reset when the replica dies
    11: grpc.StatusCode.RESOURCE_EXHAUSTED,  # ENHANCE_YOUR_CALM
    12: grpc.StatusCode.PERMISSION_DENIED,  # INADEQUATE_SECURITY
}


@pytest.mark.parametrize("error_code", sorted(RESETS))
def test_every_rst_stream_code_reads_as_grpcio_reports_it(error_code: int) -> None:
    code, details = _status_of(f"rst:{error_code}")
    assert code is RESETS[error_code]
    assert details == (
        f"Stream removed (RST_STREAM (Received RST_STREAM with error code {error_code}))"
    )
    verdict = classify(code, details, cancelled_by_agent=False)
    # Every reset is retried, except the one an intermediary sends for a TLS problem.
    assert verdict.retry is (code is not grpc.StatusCode.PERMISSION_DENIED)


@pytest.mark.parametrize(
    ("mode", "code", "details", "retry"),
    [
        ("http500", grpc.StatusCode.UNKNOWN, "Received http2 header with status: 500", True),
        ("no-status", grpc.StatusCode.UNKNOWN, "No status received", True),
        ("rst-after-headers:2", grpc.StatusCode.INTERNAL, "Received RST_STREAM", True),
        ("garbage", grpc.StatusCode.INTERNAL, "Exception deserializing response!", False),
    ],
)
def test_other_ends_of_a_stream_cut_on_the_way(
    mode: str, code: grpc.StatusCode, details: str, retry: bool
) -> None:
    got, text = _status_of(mode)
    assert got is code and details in text
    assert classify(got, text, cancelled_by_agent=False).retry is retry


SERVER_SAYS = [  # what a gearwatch server itself ends a stream with: never a reset
    "internal server error (incident 0123456789ab)",
    "Exception iterating responses: boom",
    "Exception calling application: boom",
    "",
]


@pytest.mark.parametrize("code", list(grpc.StatusCode))
@pytest.mark.parametrize("by_agent", [False, True])
def test_classification_of_every_code(code: grpc.StatusCode, by_agent: bool) -> None:
    reset = "Stream removed (RST_STREAM (Received RST_STREAM with error code 2))"
    for details in [*SERVER_SAYS, reset]:
        verdict = classify(code, details, cancelled_by_agent=by_agent)
        if code in RETRYABLE:
            expected = True
        elif code is grpc.StatusCode.CANCELLED:
            expected = not by_agent  # the agent's own cancel is its own decision
        elif code in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN):
            expected = details == reset
        else:
            expected = False
        assert verdict.retry is expected, (code, details, by_agent)
        assert code.name in verdict.reason and details in verdict.reason


@pytest.mark.parametrize("details", AGENT_SIDE_CANCELS)
def test_a_cancel_in_the_agent_s_own_process_is_never_taken_for_a_reset(details: str) -> None:
    verdict = classify(grpc.StatusCode.CANCELLED, details, cancelled_by_agent=False)
    assert not verdict.retry and details in verdict.reason


def test_grpcio_s_own_cancel_details_are_those_listed() -> None:
    """A call the agent cancels reports the first of `AGENT_SIDE_CANCELS`, for real."""
    peer = RawPeer("hold")
    try:
        with grpc.insecure_channel(f"127.0.0.1:{peer.port}") as channel:
            stream = channel.stream_stream(
                "/gearwatch.v1.Ingest/Stream",
                request_serializer=ingest_pb2.AgentMessage.SerializeToString,
                response_deserializer=ingest_pb2.ServerMessage.FromString,
            )
            hello = ingest_pb2.AgentMessage(hello=ingest_pb2.Hello(assets=["gb1"]))
            call = stream(iter([hello]), timeout=TIMEOUT)
            threading.Timer(0.1, call.cancel).start()  # type: ignore[attr-defined]
            with pytest.raises(grpc.RpcError) as info:
                list(call)
    finally:
        peer.close()
    assert info.value.code() is grpc.StatusCode.CANCELLED  # type: ignore[attr-defined]
    assert info.value.details() == AGENT_SIDE_CANCELS[0]  # type: ignore[attr-defined]


@pytest.mark.parametrize("signature", RESET_SIGNATURES)
@pytest.mark.parametrize("code", [grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN])
def test_each_reset_signature_is_retried_anywhere_in_the_details(
    signature: str, code: grpc.StatusCode
) -> None:
    rng = random.Random(hash((signature, code.name)) & 0xFFFF)
    for _ in range(20):
        before = "".join(rng.choice("abc ()") for _ in range(rng.randrange(12)))
        after = "".join(rng.choice("xyz ()") for _ in range(rng.randrange(12)))
        assert classify(code, before + signature + after, cancelled_by_agent=False).retry


def blocks(count: int) -> Iterator[RevolutionBlock]:
    for start in range(count):
        yield RevolutionBlock(np.full((1, SPR), float(start)), np.array([1.7e9 + start]), 900.0)


def client(port: int, connect_timeout: float) -> StreamClient:
    return StreamClient(
        f"127.0.0.1:{port}",
        "gb1",
        batch_revolutions=1,
        max_latency_seconds=0.01,
        connect_timeout_seconds=connect_timeout,
        handshake_timeout_seconds=TIMEOUT,
        backoff=Backoff(base=0.02, cap=0.1, rng=random.Random(0)),
    )


@pytest.mark.parametrize(
    "mode", ["rst:8", "rst:2", "rst:0", "rst-after-headers:2", "http500", "no-status"]
)
def test_the_agent_retries_a_reset_stream_until_its_connect_timeout(
    mode: str, caplog: pytest.LogCaptureFixture
) -> None:
    peer = RawPeer(mode)
    c = client(peer.port, connect_timeout=1.0)
    try:
        with (
            caplog.at_level(logging.DEBUG, logger="gearwatch.agent.transport"),
            pytest.raises(ServerUnreachableError, match="reset"),
        ):
            c.run(blocks(3))
    finally:
        peer.close()
    result = c.result()
    assert peer.streams >= 3 and result.failed_attempts == peer.streams
    assert result.reconnects == 0 and result.unacknowledged == 3
    lines = [r for r in caplog.records if "reconnecting in" in r.getMessage()]
    # One outage: one warning with its reason, every later attempt at DEBUG.
    assert [r.levelno for r in lines].count(logging.WARNING) == 1
    assert lines[0].levelno == logging.WARNING and "reset" in lines[0].getMessage()
    assert len(lines) == peer.streams - 1  # the last one ends in ServerUnreachableError


def test_a_reply_that_does_not_parse_is_fatal_at_once() -> None:
    peer = RawPeer("garbage")
    c = client(peer.port, connect_timeout=TIMEOUT)
    try:
        with pytest.raises(TransportError, match="deserializing") as info:
            c.run(blocks(3))
    finally:
        peer.close()
    assert not isinstance(info.value, ServerUnreachableError)
    assert info.value.code is grpc.StatusCode.INTERNAL and peer.streams == 1


def test_the_summary_line_counts_failed_attempts_apart_from_reconnects() -> None:
    counts = ActivityCounts(10, 0, 10, 0, {}, 0, 0, 1, failed_attempts=7)
    line = summary_line("gb1", counts, sent_before=0, seconds=60.0)
    assert line.endswith("1 reconnects, 0 resent, 7 failed connection attempts")
    quiet = ActivityCounts(10, 0, 10, 0, {}, 0, 0, 1)
    assert "failed" not in summary_line("gb1", quiet, sent_before=0, seconds=60.0)

"""#13.5: the first revolution length of a new asset is fixed atomically with its creation.

Two streams open the same new asset at the same moment with different
lengths, over real loopback gRPC against a real server. Exactly one length
wins; every frame of the other is rejected ``wrong_length`` (in an Ack, or,
where the stream was ended first with a retryable status, on the agent's next
stream) and
none of them is ever acknowledged; the length survives a restart.
"""

from __future__ import annotations

import threading
from pathlib import Path

import grpc
import pytest

from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2, ingest_pb2_grpc
from tests.server.h2_serving import batch, frame, hello, server_config, start

TRIALS = 12
FRAMES = 6
LENGTHS = (64, 96)
TIMEOUT = 20.0
_REFUSED = {ingest_pb2.Rejection.WRONG_LENGTH, ingest_pb2.Rejection.SEQUENCE_BACKWARDS}
_RETRIED = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED}


def _stream(target: str, asset: str, length: int, go: threading.Barrier) -> list[object]:
    """Hello, then one batch of ``FRAMES`` frames of ``length``; the replies (or the error)."""
    channel = grpc.insecure_channel(target)
    stub = ingest_pb2_grpc.IngestStub(channel)
    frames = [frame(asset, seq, length) for seq in range(FRAMES)]
    replies: list[object] = []

    grpc.channel_ready_future(channel).result(timeout=TIMEOUT)
    go.wait(TIMEOUT)  # both streams open at the same moment
    try:
        for reply in stub.Stream(iter([hello(asset), batch(*frames)]), timeout=TIMEOUT):
            replies.append(reply)
            if reply.WhichOneof("kind") == "ack":
                break
    except grpc.RpcError as exc:
        replies.append(exc)
    finally:
        channel.close()
    return replies


def _into(
    results: dict[int, list[object]], length: int, target: str, asset: str, go: threading.Barrier
) -> None:
    results[length] = _stream(target, asset, length, go)


def _acked(replies: list[object]) -> tuple[set[int], set[int], grpc.RpcError | None]:
    """Sequence numbers the Ack covers, those it rejects wrong_length, and any error."""
    covered: set[int] = set()
    rejected: set[int] = set()
    error = None
    for reply in replies:
        if isinstance(reply, grpc.RpcError):
            error = reply
            continue
        assert isinstance(reply, ingest_pb2.ServerMessage)
        if reply.WhichOneof("kind") != "ack":
            continue
        for r in reply.ack.rejections:
            # SEQUENCE_BACKWARDS: it opened after the winner's commit, and was told so
            assert r.reason in _REFUSED, r
            rejected.add(r.sequence)
        for position in reply.ack.committed:
            if position.has_committed:
                covered |= {s for s in range(FRAMES) if s <= position.committed_sequence}
    return covered - rejected, rejected, error


def _resend(target: str, asset: str, length: int, first: int) -> ingest_pb2.Ack:
    """The loser's agent on a new stream, sending ``length`` frames numbered from ``first``."""
    channel = grpc.insecure_channel(target)
    try:
        stub = ingest_pb2_grpc.IngestStub(channel)
        frames = [frame(asset, seq, length) for seq in range(first, first + FRAMES)]
        replies = list(stub.Stream(iter([hello(asset), batch(*frames)]), timeout=TIMEOUT))
    finally:
        channel.close()
    return replies[-1].ack


def _all_wrong_length(ack: ingest_pb2.Ack, first: int) -> bool:
    return {r.sequence for r in ack.rejections} == set(range(first, first + FRAMES)) and {
        r.reason for r in ack.rejections
    } == {ingest_pb2.Rejection.WRONG_LENGTH}


@pytest.mark.parametrize("trial_block", range(2))
def test_two_streams_racing_for_a_new_asset_fix_one_length(
    tmp_path: Path, trial_block: int
) -> None:
    config = server_config(tmp_path)
    app = start(config)
    target = f"127.0.0.1:{app.grpc_port}"
    winners: dict[str, int] = {}
    try:
        for trial in range(TRIALS):
            asset = f"race-{trial_block}-{trial}"
            go = threading.Barrier(2)
            results: dict[int, list[object]] = {}
            threads = [
                threading.Thread(target=_into, args=(results, n, target, asset, go))
                for n in LENGTHS
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join(TIMEOUT * 2)
            outcome = {n: _acked(results[n]) for n in LENGTHS}
            won = [n for n in LENGTHS if outcome[n][0] == set(range(FRAMES))]
            assert len(won) == 1, (asset, outcome)
            winner = won[0]
            (loser,) = (n for n in LENGTHS if n != winner)
            covered, rejected, error = outcome[loser]
            assert not covered, f"{asset}: frames of the losing length {loser} were acknowledged"
            if error is not None:  # ended before an Ack: retryable, and rejected on reconnect
                # RESOURCE_EXHAUSTED: refused at its Hello while the winner's stream held the
                # asset (gearwatch.server.stream_admission); UNAVAILABLE: its batch lost the
                # race for the length (gearwatch.server.length_guard).
                assert error.code() in _RETRIED, error
                if error.code() is grpc.StatusCode.UNAVAILABLE:
                    assert "samples_per_rev" in (error.details() or "")
            else:
                assert rejected == set(range(FRAMES))
            assert _all_wrong_length(_resend(target, asset, loser, 100), 100)
            assert app.ingest is not None
            assert app.ingest.samples_per_rev(asset) == winner
            winners[asset] = winner
    finally:
        app.stop()
    with SqliteStateStore(tmp_path / "state.sqlite") as store:  # what a restart reads
        for asset, winner in winners.items():
            record = store.load(asset)
            assert record is not None and record.state is not None
            assert record.state.samples_per_rev == winner
            assert record.last_sequence == FRAMES - 1  # no frame of the loser was committed
    app = start(config)
    try:
        for asset, winner in winners.items():
            (loser,) = (n for n in LENGTHS if n != winner)
            assert _all_wrong_length(_resend(f"127.0.0.1:{app.grpc_port}", asset, loser, 200), 200)
    finally:
        app.stop()

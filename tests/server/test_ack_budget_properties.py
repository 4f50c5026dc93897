"""Property-based tests: every Ack fits the message limit, or its batch is refused first (#13.9).

Properties, for any batch (asset ids of any text, any sequence number up to
2⁶⁴−1), any rejections of its frames (any reason, any message), any assets
the Ack reports positions of, and any message limit:

* `check_batch_fits` either refuses the batch (`ProtocolError`, naming both
  sizes), which the servicer does before anything is applied, or the Ack
  built from `fit_rejections` serialises, inside its ``ServerMessage``, to at
  most the limit;
* every rejection is in the Ack, in order, with its asset, sequence and reason;
  a message is kept whole or left out (never cut), and ``left_out`` counts the
  ones left out;
* when the whole Ack (every message) fits in the limit less the overhead the
  budget keeps, no message is left out.

The same holds for rejections made by the real `StreamValidator` from frames
whose asset ids are arbitrary (not in the Hello, unprintable, longer than 128).
"""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gearwatch.server.ack_budget import ACK_OVERHEAD_BYTES, check_batch_fits, fit_rejections
from gearwatch.server.frames import ProtocolError, Rejection, RejectReason, StreamValidator
from gearwatch.v1 import ingest_pb2

PROPERTIES = settings(
    # GEARWATCH_PROPERTY_EXAMPLES=20000 for a long search (CI keeps the default)
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

asset_ids = st.one_of(
    st.text(max_size=8),
    st.text(min_size=120, max_size=200),  # around the 128 characters a rejection keeps
    st.sampled_from(["gb1", "\x00\x07", "é" * 129, "\U0001f600" * 130, ""]),
)
sequences = st.one_of(
    st.integers(0, 300), st.integers(0, 2**64 - 1), st.sampled_from([0, 2**63 - 1, 2**64 - 1])
)
messages = st.one_of(st.text(max_size=40), st.text(max_size=3000), st.just(""))
limits = st.one_of(st.integers(64, 4096), st.integers(64, 200_000), st.just(16 * 1024 * 1024))


def _printable(text: str) -> str:
    """What `StreamValidator.check` names an asset it rejects by (at most 128 characters)."""
    return "".join(c if c.isprintable() else "?" for c in text[:128])


@st.composite
def batches(
    draw: st.DrawFn,
) -> tuple[list[ingest_pb2.Frame], list[Rejection], list[str], list[str], int]:
    """Frames, rejections of some of them, the stream's assets, the Ack's positions, a limit."""
    frames = [
        ingest_pb2.Frame(asset=a, sequence=s)
        for a, s in draw(st.lists(st.tuples(asset_ids, sequences), max_size=60))
    ]
    rejected = draw(st.lists(st.booleans(), min_size=len(frames), max_size=len(frames)))
    rejections = [
        Rejection(
            _printable(f.asset),
            f.sequence,
            draw(st.sampled_from(list(RejectReason))),
            draw(messages),
        )
        for f, r in zip(frames, rejected, strict=True)
        if r
    ]
    stream = draw(st.lists(asset_ids, max_size=6, unique=True))
    positions = [a for a in stream if draw(st.booleans())]
    return frames, rejections, stream, positions, draw(limits)


def _ack(wire: list[ingest_pb2.Rejection], positions: list[str]) -> ingest_pb2.ServerMessage:
    """The Ack as the servicer builds it, each position at its largest sequence."""
    committed = [
        ingest_pb2.AssetPosition(asset=a, has_committed=True, committed_sequence=2**64 - 1)
        for a in positions
    ]
    return ingest_pb2.ServerMessage(ack=ingest_pb2.Ack(committed=committed, rejections=wire))


def _fits_or_is_refused(
    frames: list[ingest_pb2.Frame],
    rejections: list[Rejection],
    stream: list[str],
    positions: list[str],
    limit: int,
) -> None:
    try:
        check_batch_fits(frames, stream, limit)
    except ProtocolError as exc:
        assert f"{len(frames)} frames" in str(exc) and f"{limit} bytes" in str(exc)
        return
    wire, left_out = fit_rejections(rejections, positions, limit)
    assert _ack(wire, positions).ByteSize() <= limit
    assert len(wire) == len(rejections)
    for sent, rejection in zip(wire, rejections, strict=True):
        assert (sent.asset, sent.sequence) == (rejection.asset, rejection.sequence)
        assert sent.reason == getattr(ingest_pb2.Rejection, rejection.reason.name)
        assert sent.message in ("", rejection.message)
    assert left_out == sum(
        1 for s, r in zip(wire, rejections, strict=True) if r.message and not s.message
    )
    whole = _ack([r.to_proto() for r in rejections], positions).ByteSize()
    if whole + ACK_OVERHEAD_BYTES + 2 * len(rejections) <= limit - 11 * len(positions):
        assert left_out == 0, (whole, limit)


@PROPERTIES
@given(batch=batches())
@example(
    batch=(
        [ingest_pb2.Frame(asset="\U0001f600" * 130, sequence=2**64 - 1)] * 3,
        [Rejection("\U0001f600" * 128, 2**64 - 1, RejectReason.WRONG_LENGTH, "x" * 500)] * 3,
        ["\U0001f600" * 130],
        ["\U0001f600" * 130],
        1500,
    )
)
def test_an_ack_fits_the_limit_or_its_batch_is_refused_before_anything_is_applied(
    batch: tuple[list[ingest_pb2.Frame], list[Rejection], list[str], list[str], int],
) -> None:
    _fits_or_is_refused(*batch)


@PROPERTIES
@given(
    hello=st.lists(st.text(min_size=1, max_size=16), min_size=1, max_size=3, unique=True),
    frames=st.lists(st.tuples(asset_ids, sequences, st.binary(max_size=12)), max_size=40),
    limit=limits,
    data=st.data(),
)
def test_the_validators_own_rejections_fit_the_limit_whole_or_without_messages(
    hello: list[str],
    frames: list[tuple[str, int, bytes]],
    limit: int,
    data: st.DataObject,
) -> None:
    """Frames of any asset id and any bytes, rejected by the real validator, in a fitted Ack."""
    opened = {a: data.draw(st.one_of(st.none(), st.integers(0, 2**64 - 1))) for a in hello}
    validator = StreamValidator(hello, opened, lambda _asset: 8)
    wire_frames = [
        ingest_pb2.Frame(
            asset=a,
            sequence=s,
            samples=b,
            timestamp_unix_nano=1_700_000_000 * 10**9,
            samples_per_rev=8,
        )
        for a, s, b in frames
    ]
    rejections = [r for r in validator.check_batch(wire_frames) if isinstance(r, Rejection)]
    positions = [a for a in hello if data.draw(st.booleans())]
    _fits_or_is_refused(wire_frames, rejections, hello, positions, limit)


@pytest.mark.parametrize("asset", ["a", "a" * 128, "\U0001f600" * 128])
def test_a_batch_of_real_frames_within_the_limit_is_never_refused_for_its_ack(asset: str) -> None:
    """The most real frames (8 samples each) a 16 MiB message holds still get their Ack."""
    limit = 16 * 1024 * 1024
    frame = ingest_pb2.Frame(
        asset=asset,
        sequence=2**64 - 1,
        samples=bytes(32),
        samples_per_rev=8,
        timestamp_unix_nano=1_700_000_000 * 10**9,
    )
    count = limit // (frame.ByteSize() + 4)
    batch = ingest_pb2.FrameBatch(frames=[frame] * count)
    assert batch.ByteSize() <= limit
    check_batch_fits(list(batch.frames), [asset], limit)

"""Property-based tests of the frame decoder, the stream validator and the Hello parser.

Random frames (any sizes, any bytes, NaN anywhere, any sequence, clock and
speed and load) never crash the decoder: each is either a `ValidFrame` holding exactly the
samples sent, or a `Rejection` whose reason is the one the documented order of
checks gives. An independent oracle states that order; the decoder must agree.
"""

from __future__ import annotations

import math
import os

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gearwatch.server.frames import (
    EARLIEST_TIMESTAMP_NS,
    MAX_CLOCK_AHEAD_SECONDS,
    MAX_FIRST_SEQUENCE,
    MAX_HELLO_ASSETS,
    MAX_SAMPLES_PER_REV,
    MAX_SEQUENCE,
    MAX_SEQUENCE_JUMP,
    MAX_SPEED_RPM,
    MIN_SAMPLES_PER_REV,
    PROTOCOL_VERSION,
    HelloInfo,
    ProtocolError,
    Rejection,
    RejectReason,
    StreamValidator,
    ValidFrame,
    check_asset_id,
    decode_frame,
    parse_hello,
)
from gearwatch.v1 import ingest_pb2

NOW = 1_800_000_000.0
PROPERTIES = settings(
    # GEARWATCH_PROPERTY_EXAMPLES=20000 for a long search (CI keeps the default)
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "400")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

UINT64 = st.integers(0, 2**64 - 1)
SEQUENCES = st.one_of(
    st.integers(0, 40),
    st.integers(MAX_SEQUENCE - 2, MAX_SEQUENCE + 2),
    st.integers(MAX_FIRST_SEQUENCE - 2, MAX_FIRST_SEQUENCE + 2),
    st.integers(MAX_SEQUENCE_JUMP - 2, MAX_SEQUENCE_JUMP + 42),
    UINT64,
)
LENGTHS = st.one_of(st.integers(0, 40), st.sampled_from([MAX_SAMPLES_PER_REV, 2**32 - 1]))
STAMPS = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.integers(EARLIEST_TIMESTAMP_NS - 2, EARLIEST_TIMESTAMP_NS + 2),
    st.integers(int(NOW * 1e9) - 10**12, int((NOW + 2 * MAX_CLOCK_AHEAD_SECONDS) * 1e9)),
)
SPEEDS = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True))
ASSETS = st.one_of(st.sampled_from(["gb", "gb2", "gb\n", ""]), st.text(max_size=140))


@st.composite
def sample_bytes(draw: st.DrawFn, spr: int) -> bytes:
    """Either float32 samples (NaN/Inf placed anywhere) for ``spr``, or arbitrary bytes."""
    if spr <= 64 and draw(st.booleans()):
        values = np.array(
            draw(st.lists(st.floats(width=32), min_size=spr, max_size=spr)), dtype="<f4"
        )
        for index in draw(st.lists(st.integers(0, max(spr - 1, 0)), max_size=3)) if spr else []:
            values[index] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        return values.tobytes()
    return draw(st.binary(max_size=4 * 64 + 3))


@st.composite
def frames(draw: st.DrawFn) -> ingest_pb2.Frame:
    spr = draw(LENGTHS)
    frame = ingest_pb2.Frame(
        asset=draw(ASSETS),
        sequence=draw(SEQUENCES),
        samples_per_rev=spr,
        timestamp_unix_nano=draw(STAMPS),
        samples=draw(sample_bytes(spr)),
    )
    speed = draw(SPEEDS)
    if speed is not None:
        frame.speed_rpm = speed
    load = draw(SPEEDS)
    if load is not None:
        frame.load = load
    return frame


def oracle(frame: ingest_pb2.Frame, expected: int | None, last: int | None) -> RejectReason | None:
    """The documented order of the checks, written independently of `decode_frame`."""
    spr, data = frame.samples_per_rev, frame.samples
    speed = frame.speed_rpm if frame.HasField("speed_rpm") else None
    load = frame.load if frame.HasField("load") else None
    stamp = frame.timestamp_unix_nano
    rules = [
        (last is not None and frame.sequence <= last, RejectReason.SEQUENCE_BACKWARDS),
        (not MIN_SAMPLES_PER_REV <= spr <= MAX_SAMPLES_PER_REV, RejectReason.WRONG_LENGTH),
        (len(data) != 4 * spr, RejectReason.BAD_BYTE_COUNT),
        (expected is not None and spr != expected, RejectReason.WRONG_LENGTH),
        (lambda: not np.isfinite(np.frombuffer(data, "<f4")).all(), RejectReason.NON_FINITE),
        (speed is not None and not math.isfinite(speed), RejectReason.NON_FINITE),
        (frame.sequence > MAX_SEQUENCE, RejectReason.SEQUENCE_OUT_OF_RANGE),
        (last is None and frame.sequence > MAX_FIRST_SEQUENCE, RejectReason.SEQUENCE_OUT_OF_RANGE),
        (
            last is not None and frame.sequence - last > MAX_SEQUENCE_JUMP,
            RejectReason.SEQUENCE_OUT_OF_RANGE,
        ),
        (stamp < EARLIEST_TIMESTAMP_NS, RejectReason.BAD_TIMESTAMP),
        (stamp / 1e9 > NOW + MAX_CLOCK_AHEAD_SECONDS, RejectReason.BAD_TIMESTAMP),
        (speed is not None and not 0 < speed <= MAX_SPEED_RPM, RejectReason.BAD_SPEED),
        (load is not None and not math.isfinite(load), RejectReason.NON_FINITE),
    ]
    for failed, reason in rules:
        if failed() if callable(failed) else failed:
            return reason
    return None


@PROPERTIES
@given(
    frame=frames(),
    expected=st.one_of(st.none(), st.integers(MIN_SAMPLES_PER_REV, 40)),
    last=st.one_of(st.none(), SEQUENCES),
)
@example(
    frame=ingest_pb2.Frame(
        asset="gb", samples_per_rev=8, timestamp_unix_nano=EARLIEST_TIMESTAMP_NS, samples=b"\0" * 32
    ),
    expected=None,
    last=None,
)
def test_decoder_accepts_exactly_the_samples_or_names_the_reason(
    frame: ingest_pb2.Frame, expected: int | None, last: int | None
) -> None:
    result = decode_frame(frame, expected_samples_per_rev=expected, last_sequence=last, now=NOW)
    want = oracle(frame, expected, last)
    if isinstance(result, ValidFrame):
        assert want is None
        sent = np.frombuffer(frame.samples, dtype="<f4").astype(np.float64)
        np.testing.assert_array_equal(result.samples, sent)
        assert result.samples.dtype == np.float64 and not result.samples.flags.writeable
        assert (result.asset, result.sequence) == (frame.asset, frame.sequence)
        assert result.timestamp == frame.timestamp_unix_nano / 1e9
        assert result.speed_rpm == (frame.speed_rpm if frame.HasField("speed_rpm") else None)
        assert result.load == (frame.load if frame.HasField("load") else None)
    else:
        assert isinstance(result, Rejection)
        assert result.reason is want
        assert (result.asset, result.sequence) == (frame.asset, frame.sequence)
        assert result.message
        proto = result.to_proto()
        assert ingest_pb2.Rejection.Reason.Name(proto.reason) == want.name


@PROPERTIES
@given(frame=frames())
def test_frames_survive_the_wire_unchanged(frame: ingest_pb2.Frame) -> None:
    again = ingest_pb2.Frame.FromString(frame.SerializeToString())
    assert again == frame or (  # NaN speed is not equal to itself
        frame.HasField("speed_rpm") and math.isnan(frame.speed_rpm)
    )


@st.composite
def streams(draw: st.DrawFn) -> list[ingest_pb2.Frame]:
    """A run of frames for a few assets, sequences mostly rising, lengths mostly right."""
    out = []
    for _ in range(draw(st.integers(0, 30))):
        asset = draw(st.sampled_from(["gb", "gb2", "refused", "stranger"]))
        spr = draw(st.sampled_from([8, 8, 8, 9]))
        values = np.array(
            draw(st.lists(st.floats(-1e3, 1e3, width=32), min_size=spr, max_size=spr))
        )
        out.append(
            ingest_pb2.Frame(
                asset=asset,
                sequence=draw(st.integers(0, 25)),
                samples_per_rev=spr,
                timestamp_unix_nano=1_700_000_000 * 10**9,
                samples=values.astype("<f4").tobytes(),
            )
        )
    return out


@settings(PROPERTIES, max_examples=max(PROPERTIES.max_examples // 3, 1))  # a stream is 30 frames
@given(stream=streams(), committed=st.one_of(st.none(), st.integers(0, 10)))
def test_validator_applies_each_asset_in_rising_order_and_never_moves_on_a_rejection(
    stream: list[ingest_pb2.Frame], committed: int | None
) -> None:
    lengths: dict[str, int | None] = {"gb": None, "gb2": 8}
    validator = StreamValidator(
        ["gb", "gb2", "refused"], {"gb": committed, "gb2": None}, lengths.get
    )
    validator.begin_batch()
    last: dict[str, int | None] = {"gb": committed, "gb2": None}
    length: dict[str, int | None] = dict(lengths)
    for frame in stream:
        result = validator.check(frame)
        if isinstance(result, ValidFrame):
            previous = last[result.asset]
            assert previous is None or result.sequence > previous
            assert length[result.asset] in (None, result.samples.shape[0])
            last[result.asset] = result.sequence
            length[result.asset] = result.samples.shape[0]
        else:
            expected = {
                "stranger": RejectReason.ASSET_NOT_IN_HELLO,
                "refused": RejectReason.UNKNOWN_ASSET,
            }.get(frame.asset)
            assert expected is None or result.reason is expected


@PROPERTIES
@given(
    assets=st.lists(ASSETS, max_size=6),
    many=st.integers(0, 3),
    agent_id=st.text(max_size=300),
    version=st.integers(0, 2**32 - 1),
    metadata=st.one_of(st.none(), ASSETS),
)
def test_hello_is_parsed_or_refused_with_a_protocol_error(
    assets: list[str], many: int, agent_id: str, version: int, metadata: str | None
) -> None:
    if many == 3:  # sometimes far too many assets
        assets = [*assets, *(f"gb{i}" for i in range(MAX_HELLO_ASSETS))]
    message = ingest_pb2.AgentMessage(
        hello=ingest_pb2.Hello(assets=assets, agent_id=agent_id, protocol_version=version)
    )
    try:
        info = parse_hello(message, metadata)
    except ProtocolError as exc:
        assert str(exc)
        return
    assert isinstance(info, HelloInfo)
    assert version == PROTOCOL_VERSION
    assert 1 <= len(info.assets) <= MAX_HELLO_ASSETS
    assert len(set(info.assets)) == len(info.assets)
    assert all(check_asset_id(a) == a for a in info.assets)
    assert metadata is None or metadata == info.assets[0]
    assert len(info.agent_id) <= 128 and (info.agent_id.isprintable() or not info.agent_id)

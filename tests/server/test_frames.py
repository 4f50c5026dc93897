"""Decoding and validating frames: each rejection class, and what a valid frame becomes."""

from __future__ import annotations

import numpy as np
import pytest

from gearwatch.server.frames import (
    ASSET_METADATA_KEY,
    PROTOCOL_VERSION,
    ProtocolError,
    Rejection,
    RejectReason,
    StreamValidator,
    ValidFrame,
    decode_frame,
    parse_hello,
)
from gearwatch.v1 import ingest_pb2

SPR = 16


def frame(
    sequence: int = 0,
    *,
    asset: str = "gb1",
    samples: np.ndarray | None = None,
    spr: int | None = None,
    raw: bytes | None = None,
    speed: float | None = None,
    load: float | None = None,
) -> ingest_pb2.Frame:
    values = np.arange(SPR, dtype=np.float64) if samples is None else samples
    data = raw if raw is not None else np.asarray(values, dtype="<f4").tobytes()
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=len(values) if spr is None else spr,
        timestamp_unix_nano=1_700_000_000_500_000_000,
        speed_rpm=speed,
        samples=data,
        load=load,
    )


def decode(f: ingest_pb2.Frame, spr: int | None = None, last: int | None = None):
    return decode_frame(f, expected_samples_per_rev=spr, last_sequence=last)


def test_valid_frame_is_decoded_to_float64_seconds_and_read_only() -> None:
    result = decode(frame(3, speed=1000.0), spr=SPR, last=2)
    assert isinstance(result, ValidFrame)
    assert (result.asset, result.sequence, result.speed_rpm) == ("gb1", 3, 1000.0)
    assert result.timestamp == pytest.approx(1_700_000_000.5)
    assert result.samples.dtype == np.float64
    np.testing.assert_array_equal(result.samples, np.arange(SPR))
    assert not result.samples.flags.writeable


def test_speed_absent_is_none() -> None:
    result = decode(frame())
    assert isinstance(result, ValidFrame)
    assert result.speed_rpm is None
    assert result.load is None


@pytest.mark.parametrize("load", [0.0, -12.5, 75.0, 1e300])
def test_a_finite_load_is_decoded_whatever_its_sign_or_size(load: float) -> None:
    result = decode(frame(load=load))
    assert isinstance(result, ValidFrame)
    assert result.load == load


def test_a_non_finite_load_loses_to_an_older_reason() -> None:
    """The load is checked last, so a frame an older server rejected keeps its reason."""
    f = frame(load=float("nan"))
    f.timestamp_unix_nano = 0
    result = decode(f)
    assert isinstance(result, Rejection) and result.reason is RejectReason.BAD_TIMESTAMP


@pytest.mark.parametrize(
    ("f", "spr", "last", "reason"),
    [
        (frame(spr=SPR + 1, raw=b"\0" * 4 * (SPR + 1)), SPR, None, RejectReason.WRONG_LENGTH),
        (frame(spr=0, raw=b""), None, None, RejectReason.WRONG_LENGTH),
        (frame(raw=b"\0" * (4 * SPR - 1)), None, None, RejectReason.BAD_BYTE_COUNT),
        (frame(raw=b"\0" * (4 * SPR - 4)), None, None, RejectReason.BAD_BYTE_COUNT),
        (frame(samples=np.r_[np.zeros(SPR - 1), np.nan]), None, None, RejectReason.NON_FINITE),
        (frame(samples=np.r_[np.inf, np.zeros(SPR - 1)]), None, None, RejectReason.NON_FINITE),
        (frame(speed=float("nan")), None, None, RejectReason.NON_FINITE),
        (frame(load=float("nan")), None, None, RejectReason.NON_FINITE),
        (frame(load=float("-inf")), None, None, RejectReason.NON_FINITE),
        (frame(5), None, 5, RejectReason.SEQUENCE_BACKWARDS),
        (frame(4), None, 5, RejectReason.SEQUENCE_BACKWARDS),
    ],
    ids=[
        "length-differs",
        "zero-length",
        "bytes-not-multiple-of-4",
        "bytes-not-4-spr",
        "nan",
        "inf",
        "nan-speed",
        "nan-load",
        "inf-load",
        "sequence-repeated",
        "sequence-backwards",
    ],
)
def test_bad_frames_are_rejected_with_their_reason(
    f: ingest_pb2.Frame, spr: int | None, last: int | None, reason: RejectReason
) -> None:
    result = decode(f, spr, last)
    assert isinstance(result, Rejection)
    assert result.reason is reason
    assert (result.asset, result.sequence) == (f.asset, f.sequence)
    assert result.message


def test_reasons_match_the_wire_enum_and_label_values() -> None:
    wire = set(ingest_pb2.Rejection.Reason.keys()) - {"REASON_UNSPECIFIED"}
    assert {r.name for r in RejectReason} == wire
    for reason in RejectReason:
        assert reason.value == reason.name.lower()
        proto = Rejection("a", 1, reason, "m").to_proto()
        assert ingest_pb2.Rejection.Reason.Name(proto.reason) == reason.name


def hello(*assets: str, version: int = PROTOCOL_VERSION) -> ingest_pb2.AgentMessage:
    return ingest_pb2.AgentMessage(
        hello=ingest_pb2.Hello(assets=assets, agent_id="test", protocol_version=version)
    )


def test_parse_hello_accepts_a_good_hello() -> None:
    info = parse_hello(hello("gb1", "gb-2.x:y"), "gb1")
    assert info.assets == ("gb1", "gb-2.x:y")
    assert info.agent_id == "test"


@pytest.mark.parametrize(
    ("message", "metadata", "match"),
    [
        (ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch()), None, "Hello"),
        (hello("gb1", version=0), None, "protocol version"),
        (hello("gb1", version=2), None, "protocol version"),
        (hello(), None, "no asset"),
        (hello("gb1", "gb1"), None, "twice"),
        (hello("bad asset"), None, "asset id"),
        (hello("gb1"), "gb2", ASSET_METADATA_KEY),
    ],
)
def test_parse_hello_refuses_malformed_hellos(
    message: ingest_pb2.AgentMessage, metadata: str | None, match: str
) -> None:
    with pytest.raises(ProtocolError, match=match):
        parse_hello(message, metadata)


def test_stream_validator_tracks_assets_lengths_and_sequences() -> None:
    lengths: dict[str, int | None] = {"gb1": None, "gb2": 8}
    validator = StreamValidator(["gb1", "gb2", "gb3"], {"gb1": None, "gb2": 9}, lengths.get)
    validator.begin_batch()
    assert isinstance(validator.check(frame(0)), ValidFrame)  # establishes SPR for gb1
    wrong = validator.check(frame(1, samples=np.zeros(SPR * 2)))
    assert isinstance(wrong, Rejection) and wrong.reason is RejectReason.WRONG_LENGTH
    assert isinstance(validator.check(frame(1)), ValidFrame)  # a rejection did not advance
    back = validator.check(frame(1))
    assert isinstance(back, Rejection) and back.reason is RejectReason.SEQUENCE_BACKWARDS
    gb2 = validator.check(frame(9, asset="gb2", samples=np.zeros(8)))
    assert isinstance(gb2, Rejection) and gb2.reason is RejectReason.SEQUENCE_BACKWARDS
    assert isinstance(validator.check(frame(10, asset="gb2", samples=np.zeros(8))), ValidFrame)
    refused = validator.check(frame(0, asset="gb3"))
    assert isinstance(refused, Rejection) and refused.reason is RejectReason.UNKNOWN_ASSET
    stranger = validator.check(frame(0, asset="gb9"))
    assert isinstance(stranger, Rejection) and stranger.reason is RejectReason.ASSET_NOT_IN_HELLO
    validator.advance("gb1", 100)
    later = validator.check(frame(50))
    assert isinstance(later, Rejection) and later.reason is RejectReason.SEQUENCE_BACKWARDS

"""Every field of Frame and Hello checked: each bad-frame class rejected, counted, no state change.

The unit tests pin each new range rule of `decode_frame` and `parse_hello`; the
end-to-end test sends one frame of every `RejectReason` to a real server (gRPC,
ingest, SQLite) and checks the rejection's reason, its counter, and that the
asset's committed state and position did not move.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.framing import MIN_SAMPLES_PER_REV as AGENT_MIN_SAMPLES_PER_REV
from gearwatch.server.app import ServerApp
from gearwatch.server.config import load_server_config
from gearwatch.server.frames import (
    EARLIEST_TIMESTAMP_NS,
    MAX_CLOCK_AHEAD_SECONDS,
    MAX_FIRST_SEQUENCE,
    MAX_HELLO_ASSETS,
    MAX_SEQUENCE,
    MAX_SEQUENCE_JUMP,
    MIN_SAMPLES_PER_REV,
    PROTOCOL_VERSION,
    ProtocolError,
    Rejection,
    RejectReason,
    StreamValidator,
    ValidFrame,
    check_asset_id,
    decode_frame,
    parse_hello,
)
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2
from tests.server.test_grpc_service import RawStream

SPR = 64
NOW = 1_800_000_000.0
NS = 10**9


def frame(
    sequence: int,
    asset: str = "gb",
    *,
    samples: np.ndarray | None = None,
    stamp: int = 1_700_000_000 * NS,
    speed: float | None = 1000.0,
) -> ingest_pb2.Frame:
    values = np.random.default_rng(sequence).standard_normal(SPR) if samples is None else samples
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=len(values),
        timestamp_unix_nano=stamp,
        speed_rpm=speed,
        samples=np.asarray(values, dtype="<f4").tobytes(),
    )


def decode(f: ingest_pb2.Frame) -> ValidFrame | Rejection:
    return decode_frame(f, expected_samples_per_rev=None, last_sequence=None, now=NOW)


def reason(f: ingest_pb2.Frame) -> RejectReason | None:
    result = decode(f)
    return result.reason if isinstance(result, Rejection) else None


# -- decode_frame: the range rules ------------------------------------------------------


def test_timestamps_from_2000_to_five_minutes_ahead_are_accepted() -> None:
    assert reason(frame(0, stamp=EARLIEST_TIMESTAMP_NS)) is None
    assert reason(frame(0, stamp=int((NOW + MAX_CLOCK_AHEAD_SECONDS) * NS))) is None
    assert reason(frame(0, stamp=EARLIEST_TIMESTAMP_NS - 1)) is RejectReason.BAD_TIMESTAMP
    assert reason(frame(0, stamp=0)) is RejectReason.BAD_TIMESTAMP  # left unset
    assert reason(frame(0, stamp=-(NS))) is RejectReason.BAD_TIMESTAMP
    ahead = int((NOW + MAX_CLOCK_AHEAD_SECONDS + 1) * NS)
    assert reason(frame(0, stamp=ahead)) is RejectReason.BAD_TIMESTAMP
    assert reason(frame(0, stamp=2**63 - 1)) is RejectReason.BAD_TIMESTAMP


def test_the_clock_is_read_when_none_is_given() -> None:
    late = frame(0, stamp=int(NOW * NS) * 2)  # the year 2084
    result = decode_frame(late, expected_samples_per_rev=None, last_sequence=None)
    assert isinstance(result, Rejection) and "ahead of the server's clock" in result.message


@pytest.mark.parametrize(
    ("speed", "expected"),
    [
        (None, None),
        (0.5, None),
        (1e6, None),
        (0.0, RejectReason.BAD_SPEED),
        (-1000.0, RejectReason.BAD_SPEED),
        (1e6 * (1 + 1e-9), RejectReason.BAD_SPEED),
        (math.nan, RejectReason.NON_FINITE),
        (-math.inf, RejectReason.NON_FINITE),
    ],
)
def test_speed_is_finite_and_positive_when_present(
    speed: float | None, expected: RejectReason | None
) -> None:
    assert reason(frame(0, speed=speed)) is expected


def after(last: int, f: ingest_pb2.Frame) -> RejectReason | None:
    result = decode_frame(f, expected_samples_per_rev=None, last_sequence=last, now=NOW)
    return result.reason if isinstance(result, Rejection) else None


def test_sequences_fit_the_state_store() -> None:
    assert after(MAX_SEQUENCE - 1, frame(MAX_SEQUENCE)) is None
    assert after(MAX_SEQUENCE - 1, frame(MAX_SEQUENCE + 1)) is RejectReason.SEQUENCE_OUT_OF_RANGE
    assert reason(frame(2**64 - 1)) is RejectReason.SEQUENCE_OUT_OF_RANGE


def test_a_sequence_jumps_at_most_the_stated_maximum() -> None:
    assert after(7, frame(7 + MAX_SEQUENCE_JUMP)) is None
    assert after(7, frame(8 + MAX_SEQUENCE_JUMP)) is RejectReason.SEQUENCE_OUT_OF_RANGE
    assert reason(frame(MAX_FIRST_SEQUENCE)) is None
    assert reason(frame(MAX_FIRST_SEQUENCE + 1)) is RejectReason.SEQUENCE_OUT_OF_RANGE


def test_revolution_length_has_the_agents_minimum() -> None:
    assert MIN_SAMPLES_PER_REV == AGENT_MIN_SAMPLES_PER_REV
    assert reason(frame(0, samples=np.arange(8.0))) is None
    assert reason(frame(0, samples=np.arange(7.0))) is RejectReason.WRONG_LENGTH


def test_older_reasons_keep_their_precedence() -> None:
    # a frame wrong in an old way and a new one is still counted under the old reason
    both = frame(0, samples=np.r_[np.zeros(SPR - 1), np.nan], stamp=0, speed=-1.0)
    assert reason(both) is RejectReason.NON_FINITE


# -- parse_hello and asset ids ------------------------------------------------------------


def hello(*assets: str, agent_id: str = "unit-7") -> ingest_pb2.AgentMessage:
    return ingest_pb2.AgentMessage(
        hello=ingest_pb2.Hello(assets=assets, agent_id=agent_id, protocol_version=PROTOCOL_VERSION)
    )


@pytest.mark.parametrize("asset", ["gb1\n", "gb1\r\n", " gb1", "gb 1", "é", "a" * 129, ""])
def test_asset_ids_must_match_whole(asset: str) -> None:
    with pytest.raises(ValueError, match="asset id"):
        check_asset_id(asset)
    with pytest.raises(ProtocolError, match="asset id"):
        parse_hello(hello(asset), None)


def test_a_huge_asset_id_is_quoted_short() -> None:
    with pytest.raises(ProtocolError) as raised:
        parse_hello(hello("x" * 100_000 + "!"), None)
    assert len(str(raised.value)) < 300 and "100001 characters" in str(raised.value)


def test_hello_asset_count_is_bounded() -> None:
    names = [f"gb{i}" for i in range(MAX_HELLO_ASSETS + 1)]
    assert len(parse_hello(hello(*names[:-1]), None).assets) == MAX_HELLO_ASSETS
    with pytest.raises(ProtocolError, match="more than 1024"):
        parse_hello(hello(*names), None)
    with pytest.raises(ProtocolError, match="twice"):
        parse_hello(hello("gb1", "gb2", "gb1"), None)


def test_agent_id_is_cut_and_made_printable_for_the_log() -> None:
    info = parse_hello(hello("gb1", agent_id="unit\n7\x1b[31m" + "x" * 500), None)
    assert info.agent_id.startswith("unit?7?[31m") and len(info.agent_id) == 128
    assert info.agent_id.isprintable()


def test_a_stranger_asset_is_echoed_bounded_and_printable() -> None:
    validator = StreamValidator(["gb"], {"gb": None}, lambda _: None)
    result = validator.check(frame(0, "evil\n" + "y" * 10_000))
    assert isinstance(result, Rejection) and result.reason is RejectReason.ASSET_NOT_IN_HELLO
    assert result.asset == "evil?" + "y" * 123
    assert len(result.message) < 300


# -- every class against the real server --------------------------------------------------


@dataclass(frozen=True)
class Case:
    reason: RejectReason
    label_asset: str
    build: Callable[[int], ingest_pb2.Frame]
    """Builds the bad frame given the next free sequence number."""
    spends_number: bool = False
    """The sink refuses it whole after the validator passed it (its number is then used up)."""


def _odd_bytes(seq: int) -> ingest_pb2.Frame:
    f = frame(seq)
    f.samples = f.samples[:-1]
    return f


CASES = {
    "wrong_length": Case(RejectReason.WRONG_LENGTH, "gb", lambda s: frame(s, samples=np.ones(65))),
    "too_short": Case(RejectReason.WRONG_LENGTH, "gb", lambda s: frame(s, samples=np.ones(4))),
    "nan": Case(RejectReason.NON_FINITE, "gb", lambda s: frame(s, samples=np.full(SPR, np.nan))),
    "inf_speed": Case(RejectReason.NON_FINITE, "gb", lambda s: frame(s, speed=math.inf)),
    "odd_bytes": Case(RejectReason.BAD_BYTE_COUNT, "gb", _odd_bytes),
    "backwards": Case(RejectReason.SEQUENCE_BACKWARDS, "gb", lambda s: frame(s - 1)),
    "refused": Case(RejectReason.UNKNOWN_ASSET, "_unknown", lambda s: frame(s, "other")),
    # Counted under the stream's own asset, never a claimed one (issue #13, item 9).
    "stranger": Case(RejectReason.ASSET_NOT_IN_HELLO, "gb", lambda s: frame(s, "x\ny")),
    "unset_clock": Case(RejectReason.BAD_TIMESTAMP, "gb", lambda s: frame(s, stamp=0)),
    "future": Case(RejectReason.BAD_TIMESTAMP, "gb", lambda s: frame(s, stamp=2**62)),
    "zero_speed": Case(RejectReason.BAD_SPEED, "gb", lambda s: frame(s, speed=0.0)),
    "huge_sequence": Case(RejectReason.SEQUENCE_OUT_OF_RANGE, "gb", lambda s: frame(2**63)),
    "bad_channel": Case(RejectReason.BAD_CHANNEL, "gb", lambda s: _on_channel(s, "-x")),
    "long_channel": Case(RejectReason.BAD_CHANNEL, "gb", lambda s: _on_channel(s, "c" * 33)),
    # The server below allows one channel (asset_budget.max_channels: 1): the default one.
    "extra_channel": Case(
        RejectReason.TOO_MANY_CHANNELS, "gb", lambda s: _on_channel(s, "b"), spends_number=True
    ),
}


def _on_channel(seq: int, channel: str) -> ingest_pb2.Frame:
    f = frame(seq)
    f.channel = channel
    return f


def test_the_cases_cover_every_reason() -> None:
    assert {c.reason for c in CASES.values()} == set(RejectReason)


@dataclass
class Served:
    app: ServerApp
    registry: CollectorRegistry
    state: Path
    next_sequence: int

    def rejected(self, asset: str, reason: RejectReason) -> float:
        value = self.registry.get_sample_value(
            "gearwatch_frames_rejected_total", {"asset": asset, "reason": reason.value}
        )
        return value or 0.0


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    root = tmp_path_factory.mktemp("validation")
    config_file = root / "server.yaml"
    config_file.write_text(
        "unknown_assets: refuse\nassets: {gb: {learn_revolutions: 4}}\n"
        "asset_budget: {max_channels: 1}\n"
        "grpc: {listen: '127.0.0.1:0'}\nmetrics: {listen: '127.0.0.1:0'}\n"
        f"state: {{path: '{root / 'state.sqlite'}'}}\n"
    )
    registry = CollectorRegistry()
    app = ServerApp(load_server_config(config_file), registry=registry, host=PluginHost())
    with app:
        stream = RawStream(f"127.0.0.1:{app.grpc_port}")
        try:
            stream.hello("gb", "other")
            assert not stream.batch(*(frame(i) for i in range(6))).rejections  # learned, monitoring
        finally:
            stream.close()
        yield Served(app, registry, root / "state.sqlite", 6)


@pytest.mark.parametrize("case", sorted(CASES))
def test_each_bad_frame_is_rejected_counted_and_changes_nothing(served: Served, case: str) -> None:
    spec = CASES[case]
    bad = spec.build(served.next_sequence)
    with SqliteStateStore(served.state) as store:
        before = store.load("gb")
    counted = served.rejected(spec.label_asset, spec.reason)
    stream = RawStream(f"127.0.0.1:{served.app.grpc_port}")
    try:
        stream.hello("gb", "other")
        ack = stream.batch(bad)
        assert [ingest_pb2.Rejection.Reason.Name(r.reason) for r in ack.rejections] == [
            spec.reason.name
        ]
        assert ack.rejections[0].message
        with SqliteStateStore(served.state) as store:
            after = store.load("gb")
        assert before is not None and after is not None
        assert (after.last_sequence, after.revolutions) == (
            before.last_sequence,
            before.revolutions,
        )
        assert after.pipeline_state == before.pipeline_state
        assert served.rejected(spec.label_asset, spec.reason) == counted + 1
        served.next_sequence += int(spec.spends_number)
        good = stream.batch(frame(served.next_sequence))  # the stream goes on
        assert not good.rejections
        assert [(p.asset, p.committed_sequence) for p in good.committed] == [
            ("gb", served.next_sequence)
        ]
        served.next_sequence += 1
    finally:
        stream.close()

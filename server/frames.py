"""Decoding and validating the frames an agent streams, and the sink that applies them.

Every frame is checked before it can touch detector state: its byte count, its
revolution length against the asset's established one, every sample finite,
its sequence number above the last one seen or committed (storable, and at
most `MAX_SEQUENCE_JUMP` above it), its
timestamp neither before 2000 nor ahead of the server's clock by more than the
agent-silent alert's window, its speed, if given, positive, and its load, if
given, finite (a NaN load is ``NON_FINITE``, like a NaN speed). A frame that
fails is turned into a `Rejection` with a `RejectReason` (the ``reason`` label
of ``gearwatch_frames_rejected_total``); the stream goes on. What passes
becomes a `ValidFrame` for the `FrameSink`, which runs the detectors and
commits. The gRPC servicer (`gearwatch.server.grpc_service`) only wires the two.

Examples
--------
>>> import numpy as np
>>> from gearwatch.v1 import ingest_pb2
>>> raw = np.zeros(8, dtype="<f4").tobytes()
>>> frame = ingest_pb2.Frame(
...     asset="gb1", sequence=0, samples_per_rev=8, timestamp_unix_nano=17 * 10**17, samples=raw
... )
>>> decode_frame(frame, expected_samples_per_rev=None, last_sequence=None).samples.shape
(8,)
>>> decode_frame(frame, expected_samples_per_rev=16, last_sequence=None).reason
<RejectReason.WRONG_LENGTH: 'wrong_length'>
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from gearwatch.common.ids import check_asset_id
from gearwatch.common.wire import (
    ASSET_METADATA_KEY,
    MAX_HELLO_ASSETS,
    MAX_SAMPLES_PER_REV,
    MAX_SEQUENCE,
    MIN_SAMPLES_PER_REV,
)
from gearwatch.v1 import ingest_pb2

__all__ = [
    "ASSET_METADATA_KEY",
    "CHANNEL_SEPARATOR",
    "DEFAULT_MAX_CHANNELS",
    "EARLIEST_TIMESTAMP_NS",
    "MAX_CLOCK_AHEAD_SECONDS",
    "MAX_FIRST_SEQUENCE",
    "MAX_HELLO_ASSETS",
    "MAX_SAMPLES_PER_REV",
    "MAX_SEQUENCE",
    "MAX_SEQUENCE_JUMP",
    "MAX_SPEED_RPM",
    "MIN_SAMPLES_PER_REV",
    "PROTOCOL_VERSION",
    "DecodedSamples",
    "FrameSink",
    "HelloInfo",
    "ProtocolError",
    "RejectReason",
    "Rejection",
    "StreamValidator",
    "ValidFrame",
    "channel_key",
    "check_asset_id",
    "check_channel_id",
    "decode_frame",
    "decode_samples",
    "parse_hello",
    "sequence_problem",
    "split_channel_key",
]

PROTOCOL_VERSION = int(ingest_pb2.PROTOCOL_VERSION_1)
"""The protocol version this server speaks (a ``gearwatch.v1.ProtocolVersion``)."""

EARLIEST_TIMESTAMP_NS = 946_684_800 * 10**9
"""2000-01-01T00:00:00Z: an earlier revolution end is an unset clock or a wrong unit."""

MAX_CLOCK_AHEAD_SECONDS = 300.0
"""How far ahead of the server's clock a revolution may end: the agent-silent alert's window.

A timestamp further ahead would hold ``gearwatch_last_revolution_timestamp_seconds``
in the future and hide the asset's silence from that alert for as long.
"""

MAX_SEQUENCE_JUMP = 2**32
"""How far above an asset's last position (seen or committed) a frame or gap may land.

Without a bound one frame or gap at 2**63 - 1 would leave the asset no number
to go on with (every later frame ``sequence_out_of_range``). 2**32 is 1,360
years of revolutions at 100 a second: no buffer outage loses that many.
"""

MAX_FIRST_SEQUENCE = 2**62
"""The highest first position of an asset the server has no position for.

Not 0 plus `MAX_SEQUENCE_JUMP`: an agent that outlived the server's state file
goes on with its own numbers. Half the range is left above it, which takes
2**30 frames of maximum jumps to use up.
"""

DEFAULT_MAX_CHANNELS = 16
"""Vibration channels an asset may have by default (``asset_budget.max_channels``).

Each channel is a pipeline of its own, within the per-asset budget
(`gearwatch.server.budget`), and a set of series of its own: the scrape
budget of docs/security.md (2,000 assets of 34 series rendered in 0.27 s)
multiplied by 16 is 4.3 s, under half of Prometheus' 10 s scrape timeout (32
would take 8.6 s); a test rig's four or eight accelerometers fit.
"""

MAX_SPEED_RPM = 1e6
"""The fastest shaft accepted: above it the value is a wrong unit or garbage."""


class RejectReason(enum.StrEnum):
    """Why a frame was rejected; the value is the ``reason`` metric label.

    Each member has a ``gearwatch.v1.Rejection.Reason`` of the same upper-case
    name, so the wire and the metrics say the same thing.
    """

    WRONG_LENGTH = "wrong_length"
    NON_FINITE = "non_finite"
    BAD_BYTE_COUNT = "bad_byte_count"
    SEQUENCE_BACKWARDS = "sequence_backwards"
    UNKNOWN_ASSET = "unknown_asset"
    ASSET_NOT_IN_HELLO = "asset_not_in_hello"
    BAD_TIMESTAMP = "bad_timestamp"
    BAD_SPEED = "bad_speed"
    SEQUENCE_OUT_OF_RANGE = "sequence_out_of_range"
    BAD_CHANNEL = "bad_channel"
    TOO_MANY_CHANNELS = "too_many_channels"


CHANNEL_SEPARATOR = "#"
"""Joins an asset id and a channel id into the key of the channel's pipeline and store row.

``#`` cannot appear in an asset id (`check_asset_id`) nor in a channel id, so
``ASSET#CHANNEL`` never collides with an asset; the default channel's key is
the asset id itself, so state written before channels existed loads unchanged.
"""

_MAX_CHANNEL_ID = 32
_CHANNEL_FIRST = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")
_CHANNEL_CHARS = _CHANNEL_FIRST | frozenset("._-")


def check_channel_id(channel: str) -> str | None:
    """Why ``channel`` is no valid channel id, or None if it is one ("" is the default channel).

    A channel id is 1 to 32 ASCII letters, digits and ``._-``, starting with a
    letter or digit: it becomes the ``channel`` metric label and part of a
    store key (`channel_key`).

    Examples
    --------
    >>> check_channel_id("drive_end") is None, check_channel_id("") is None
    (True, True)
    >>> check_channel_id("-x")
    "channel '-x' must start with a letter or digit"
    """
    if not channel:
        return None
    if len(channel) > _MAX_CHANNEL_ID:
        return f"channel {_excerpt(channel)} is longer than {_MAX_CHANNEL_ID} characters"
    if channel[0] not in _CHANNEL_FIRST:
        return f"channel {channel!r} must start with a letter or digit"
    if not set(channel) <= _CHANNEL_CHARS:
        return f"channel {channel!r} may hold only letters, digits and '._-'"
    return None


def channel_key(asset: str, channel: str) -> str:
    """The key of an asset's channel: the asset id for the default channel, else ``ASSET#CHANNEL``.

    >>> channel_key("gb1", ""), channel_key("gb1", "drive_end")
    ('gb1', 'gb1#drive_end')
    """
    return f"{asset}{CHANNEL_SEPARATOR}{channel}" if channel else asset


def split_channel_key(key: str) -> tuple[str, str]:
    """``(asset, channel)`` of a `channel_key` ("" for the default channel).

    >>> split_channel_key("gb1#drive_end"), split_channel_key("gb1")
    (('gb1', 'drive_end'), ('gb1', ''))
    """
    asset, _, channel = key.partition(CHANNEL_SEPARATOR)
    return asset, channel


@dataclass(frozen=True)
class ValidFrame:
    """One decoded revolution that passed every check.

    Attributes
    ----------
    asset : str
        The asset id.
    sequence : int
        The per-asset sequence number.
    timestamp : float
        When the revolution ended, in Unix seconds.
    speed_rpm : float or None
        Shaft speed in rpm, ``None`` if the agent does not know it.
    samples : ndarray of float64, shape (samples_per_rev,)
        The revolution, read-only (detectors must not modify their input).
    load : float or None
        The operating load in the plant's unit for the asset, ``None`` if unknown.
    channel : str
        The asset's vibration channel ("" for its default one).
    """

    asset: str
    sequence: int
    timestamp: float
    speed_rpm: float | None
    samples: NDArray[np.float64]
    load: float | None = None
    channel: str = ""


@dataclass(frozen=True)
class Rejection:
    """A frame that was not applied, with the reason and a message for the agent's log."""

    asset: str
    sequence: int
    reason: RejectReason
    message: str
    channel: str = ""

    def to_proto(self) -> ingest_pb2.Rejection:
        """The rejection as it travels in an ``Ack``."""
        return ingest_pb2.Rejection(
            asset=self.asset,
            sequence=self.sequence,
            reason=self.reason.name,
            message=self.message,
            channel=self.channel,
        )


class ProtocolError(ValueError):
    """The exchange itself is malformed (not one frame): the stream ends INVALID_ARGUMENT."""


@dataclass(frozen=True)
class HelloInfo:
    """A validated ``Hello``: the stream's assets (first one routes), agent id and version."""

    assets: tuple[str, ...]
    agent_id: str
    protocol_version: int


class FrameSink(Protocol):
    """What the ingest servicer hands frames to (implemented by ``gearwatch.server.ingest``).

    The servicer calls it from one thread per stream, so implementations must
    be safe for concurrent calls on different assets. One asset has at most one
    live stream (`gearwatch.server.stream_admission`), released only after its
    last batch returned, so calls for one asset never overlap.
    """

    def open_assets(self, assets: Sequence[str]) -> dict[str, int | None]:
        """Prepare ``assets`` for a new stream; return the last committed sequence of each.

        ``None`` means nothing is committed yet. Assets the server refuses are
        absent from the result; their frames are rejected ``UNKNOWN_ASSET``.
        """
        ...

    def samples_per_rev(self, asset: str) -> int | None:
        """The revolution length established for a channel, ``None`` if not known yet.

        ``asset`` is the channel's key (`channel_key`: the asset id for its
        default channel). Once `apply` has returned for a channel this must
        return the length applied.
        """
        ...

    def channels(self, asset: str) -> Collection[str]:
        """The channels ``asset`` already has on this server ("" once its default one has a frame).

        The stream's `StreamValidator` counts the channels a stream adds
        against these, so a frame of one channel too many is rejected frame by
        frame (``TOO_MANY_CHANNELS``) and the rest of the batch goes on.
        """
        ...

    def apply(self, asset: str, frames: Sequence[ValidFrame]) -> int:
        """Run the detectors on ``frames`` and commit state and last sequence in one transaction.

        Called only with valid frames of one asset, in strictly increasing
        sequence order, each of its channel's established length; the frames of
        every channel are committed in that one transaction. Returns the highest
        committed sequence of the asset; the servicer acks it only after this
        returns, so an exception here means nothing was acknowledged.
        """
        ...

    def reject(self, rejection: Rejection) -> None:
        """Count ``rejection`` (``gearwatch_frames_rejected_total{asset,reason}``)."""
        ...

    def report_gap(self, asset: str, first: int, last: int, reason: str) -> int:
        """Count the numbers ``first..last`` an agent lost, commit ``last``, return the position.

        Only numbers above the committed position count
        (``gearwatch_frames_dropped_total{asset,reason}``), so a resent gap
        counts nothing (`gearwatch.server.gaps`).
        """
        ...

    def agent_connected(self, delta: int) -> None:
        """Add ``delta`` (+1 on stream open, -1 on close) to the connected-agents gauge."""
        ...


def parse_hello(message: ingest_pb2.AgentMessage, metadata_asset: str | None) -> HelloInfo:
    """Validate the first message of a stream; raise `ProtocolError` if it is no good Hello.

    ``metadata_asset`` is the ``gearwatch-asset`` call metadata (``None`` if the
    client sent none): when present it must name the Hello's first asset, or a
    proxy routing on it would send the stream where its frames do not belong.
    """
    if message.WhichOneof("kind") != "hello":
        raise ProtocolError("the first message of a stream must be a Hello")
    hello = message.hello
    if hello.protocol_version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {hello.protocol_version} is not supported "
            f"(this server speaks {PROTOCOL_VERSION})"
        )
    assets = tuple(hello.assets)
    if not assets:
        raise ProtocolError("the Hello names no asset")
    if len(assets) > MAX_HELLO_ASSETS:
        raise ProtocolError(f"the Hello names {len(assets)} assets, more than {MAX_HELLO_ASSETS}")
    if len(set(assets)) != len(assets):
        raise ProtocolError("the Hello names an asset twice")
    for asset in assets:
        try:
            check_asset_id(asset)
        except ValueError as exc:
            raise ProtocolError(str(exc)) from None
    if metadata_asset is not None and metadata_asset != assets[0]:
        raise ProtocolError(
            f"call metadata {ASSET_METADATA_KEY}={metadata_asset!r} is not the Hello's "
            f"first asset {assets[0]!r}"
        )
    return HelloInfo(assets, _printable(hello.agent_id[:128]), hello.protocol_version)


def _printable(text: str) -> str:
    """``text`` with control and other unprintable characters as ``?`` (it goes to logs)."""
    return "".join(c if c.isprintable() else "?" for c in text)


def _excerpt(text: str) -> str:
    """The start of untrusted ``text`` for a message, so a huge value cannot flood logs or acks."""
    return repr(text) if len(text) <= 64 else f"{text[:64]!r}... ({len(text)} characters)"


def sequence_problem(sequence: int, last: int | None) -> str | None:
    """Why ``sequence`` may not follow an asset's last position ``last``, or None if it may.

    Only the range: the number must be storable and no further above ``last``
    than `MAX_SEQUENCE_JUMP` (`MAX_FIRST_SEQUENCE` when there is no ``last``),
    so no agent can push an asset to the top of the range. Frames and gaps
    share it (`gearwatch.server.gaps`).
    """
    if sequence > MAX_SEQUENCE:
        return f"sequence {sequence} is above {MAX_SEQUENCE}"
    if last is None:
        if sequence > MAX_FIRST_SEQUENCE:
            return (
                f"sequence {sequence} is above {MAX_FIRST_SEQUENCE}, the highest first "
                "position of an asset"
            )
    elif sequence - last > MAX_SEQUENCE_JUMP:
        return (
            f"sequence {sequence} is more than {MAX_SEQUENCE_JUMP} above the asset's "
            f"position {last}"
        )
    return None


def _header_problem(
    frame: ingest_pb2.Frame, now: float, last_sequence: int | None
) -> tuple[RejectReason, str] | None:
    """The range checks of sequence, timestamp and speed, or None if they pass."""
    out_of_range = sequence_problem(frame.sequence, last_sequence)
    if out_of_range is not None:
        return RejectReason.SEQUENCE_OUT_OF_RANGE, out_of_range
    stamp = frame.timestamp_unix_nano
    if stamp < EARLIEST_TIMESTAMP_NS:
        return (
            RejectReason.BAD_TIMESTAMP,
            f"timestamp_unix_nano {stamp} is before 2000-01-01: is the agent's clock set?",
        )
    if stamp / 1e9 > now + MAX_CLOCK_AHEAD_SECONDS:
        return (
            RejectReason.BAD_TIMESTAMP,
            f"timestamp_unix_nano {stamp} is {stamp / 1e9 - now:.0f} s ahead of the server's "
            f"clock (at most {MAX_CLOCK_AHEAD_SECONDS:.0f} s): is the agent's clock right?",
        )
    if frame.HasField("speed_rpm") and not 0 < frame.speed_rpm <= MAX_SPEED_RPM:
        return (
            RejectReason.BAD_SPEED,
            f"speed_rpm {frame.speed_rpm} is not above 0 and at most {MAX_SPEED_RPM:.0f}",
        )
    return None


def decode_frame(
    frame: ingest_pb2.Frame,
    *,
    expected_samples_per_rev: int | None,
    last_sequence: int | None,
    now: float | None = None,
    decoded: DecodedSamples | None = None,
) -> ValidFrame | Rejection:
    """Decode one frame, or say why it cannot be applied.

    Parameters
    ----------
    frame : gearwatch.v1.Frame
        The frame as received.
    expected_samples_per_rev : int or None
        The asset's established revolution length; ``None`` accepts any length
        (the first frame of a new asset establishes it).
    last_sequence : int or None
        The highest sequence seen or committed for the asset; the frame must be
        above it. ``None`` if there is none.
    now : float or None
        The server's clock in Unix seconds, for the timestamp check; None reads it.
    decoded : DecodedSamples or None
        The frame's samples already decoded with its batch (`decode_samples`);
        None decodes them here.

    Returns
    -------
    ValidFrame or Rejection
        Checks run from the cheapest to the dearest, and the first failure wins;
        the range checks of sequence, timestamp and speed come after them, and
        the load's finiteness (the newest field) last, so a frame that an older
        server rejected keeps the reason it had.
    """

    def reject(reason: RejectReason, message: str) -> Rejection:
        return Rejection(
            frame.asset, frame.sequence, reason, message, _printable(frame.channel[:32])
        )

    spr = frame.samples_per_rev
    if last_sequence is not None and frame.sequence <= last_sequence:
        return reject(
            RejectReason.SEQUENCE_BACKWARDS,
            f"sequence {frame.sequence} is not above {last_sequence}",
        )
    if not MIN_SAMPLES_PER_REV <= spr <= MAX_SAMPLES_PER_REV:
        return reject(
            RejectReason.WRONG_LENGTH,
            f"samples_per_rev {spr} is not in {MIN_SAMPLES_PER_REV}..{MAX_SAMPLES_PER_REV}",
        )
    data = frame.samples
    nbytes = len(data)
    if nbytes % 4 or nbytes != 4 * spr:
        return reject(
            RejectReason.BAD_BYTE_COUNT,
            f"samples holds {nbytes} bytes, expected 4 * samples_per_rev = {4 * spr}",
        )
    if expected_samples_per_rev is not None and spr != expected_samples_per_rev:
        return reject(
            RejectReason.WRONG_LENGTH,
            f"samples_per_rev {spr} differs from the asset's {expected_samples_per_rev}",
        )
    if decoded is None:
        decoded = _decode_one(data)
    if decoded.non_finite:
        return reject(
            RejectReason.NON_FINITE,
            f"{decoded.non_finite} of {spr} samples are NaN or infinite",
        )
    speed: float | None = None
    if frame.HasField("speed_rpm"):
        speed = frame.speed_rpm
        if not math.isfinite(speed):
            return reject(RejectReason.NON_FINITE, f"speed_rpm is {speed}")
    problem = _header_problem(frame, time.time() if now is None else now, last_sequence)
    if problem is not None:
        return reject(*problem)
    load: float | None = None
    if frame.HasField("load"):  # checked last: it came last, so older reasons stand
        load = frame.load
        if not math.isfinite(load):
            return reject(RejectReason.NON_FINITE, f"load is {load}")
    channel_problem = check_channel_id(frame.channel)  # the newest field: checked last
    if channel_problem is not None:
        return reject(RejectReason.BAD_CHANNEL, channel_problem)
    return ValidFrame(
        asset=frame.asset,
        sequence=frame.sequence,
        timestamp=frame.timestamp_unix_nano / 1e9,
        speed_rpm=speed,
        samples=decoded.samples,
        load=load,
        channel=frame.channel,
    )


@dataclass(frozen=True)
class DecodedSamples:
    """A frame's samples as float64 (read-only) and how many of them are not finite."""

    samples: NDArray[np.float64]
    non_finite: int


def _decode_one(data: bytes) -> DecodedSamples:
    samples = np.frombuffer(data, dtype="<f4").astype(np.float64)
    samples.flags.writeable = False
    finite = np.isfinite(samples)
    return DecodedSamples(samples, int(finite.size - np.count_nonzero(finite)))


def decode_samples(frames: Sequence[ingest_pb2.Frame]) -> list[DecodedSamples | None]:
    """Every frame's samples decoded together: one join, ``frombuffer`` and ``isfinite``.

    Per revolution, numpy's call overhead costs more than its arithmetic; a
    batch of one revolution length is decoded as one matrix, each frame's
    samples a read-only row of it. None for a frame whose byte count does not
    fit its ``samples_per_rev`` (`decode_frame` rejects it before it needs
    its samples).

    Examples
    --------
    >>> import numpy as np
    >>> from gearwatch.v1 import ingest_pb2
    >>> rows = np.arange(16, dtype="<f4").reshape(2, 8)
    >>> frames = [ingest_pb2.Frame(samples_per_rev=8, samples=r.tobytes()) for r in rows]
    >>> [float(d.samples[1]) for d in decode_samples(frames) if d is not None]
    [1.0, 9.0]
    """
    out: list[DecodedSamples | None] = [None] * len(frames)
    by_length: dict[int, list[int]] = {}
    for i, frame in enumerate(frames):
        spr = frame.samples_per_rev
        if MIN_SAMPLES_PER_REV <= spr <= MAX_SAMPLES_PER_REV and len(frame.samples) == 4 * spr:
            by_length.setdefault(spr, []).append(i)
    for spr, indices in by_length.items():
        joined = b"".join([frames[i].samples for i in indices])
        matrix = np.frombuffer(joined, dtype="<f4").reshape(len(indices), spr).astype(np.float64)
        matrix.flags.writeable = False
        non_finite = spr - np.count_nonzero(np.isfinite(matrix), axis=1)
        for row, (i, bad) in enumerate(zip(indices, non_finite.tolist(), strict=True)):
            out[i] = DecodedSamples(matrix[row], bad)
    return out


class StreamValidator:
    """Validates the frames of one stream against its Hello and each asset's position.

    Parameters
    ----------
    hello_assets : sequence of str
        The assets the Hello named; frames for others are ``ASSET_NOT_IN_HELLO``.
    opened : mapping of str to int or None
        `FrameSink.open_assets` for those assets: the accepted ones with their
        last committed sequence; the others are ``UNKNOWN_ASSET``.
    samples_per_rev : callable
        `FrameSink.samples_per_rev`, asked once per channel and batch with the
        channel's key (`channel_key`: the asset id for its default channel):
        the sink stays the authority on a channel's length (a re-learn may
        change it).
    channels : callable or None
        The channels the sink already holds for an asset (`FrameSink.channels`),
        asked once per asset and stream; None: none beyond those this stream
        sends.
    max_channels : int
        Channels an asset may have (``asset_budget.max_channels``): a frame of
        one more is ``TOO_MANY_CHANNELS``. One stream per asset
        (`gearwatch.server.stream_admission`) makes the count exact.
    """

    def __init__(
        self,
        hello_assets: Sequence[str],
        opened: Mapping[str, int | None],
        samples_per_rev: Callable[[str], int | None],
        *,
        channels: Callable[[str], Collection[str]] | None = None,
        max_channels: int = DEFAULT_MAX_CHANNELS,
    ) -> None:
        self._hello = frozenset(hello_assets)
        self._last: dict[str, int | None] = dict(opened)
        self._samples_per_rev = samples_per_rev
        self._lengths: dict[str, int | None] = {}
        self._known = channels
        self._max_channels = max_channels
        self._channels: dict[str, set[str]] = {}

    def advance(self, asset: str, committed: int) -> None:
        """Raise the asset's last sequence to ``committed`` (what `FrameSink.apply` returned)."""
        last = self._last.get(asset)
        if asset in self._last and (last is None or committed > last):
            self._last[asset] = committed

    def begin_batch(self) -> None:
        """Forget cached lengths, so each batch asks the sink afresh."""
        self._lengths.clear()

    def check_batch(self, frames: Sequence[ingest_pb2.Frame]) -> list[ValidFrame | Rejection]:
        """`check` every frame of a batch in order, their samples decoded together.

        A batch an agent sends (one asset and channel, one length, numbered in
        order, every value in range) is checked as a whole (`_whole_batch`):
        per revolution, the frame-by-frame checks cost more than decoding. A
        batch with anything to reject is checked frame by frame, so each
        frame gets the reason `check` gives it.
        """
        whole = self._whole_batch(frames)
        if whole is not None:
            return whole
        decoded = decode_samples(frames)
        return [self.check(f, d) for f, d in zip(frames, decoded, strict=True)]

    def _whole_batch(
        self, frames: Sequence[ingest_pb2.Frame]
    ) -> list[ValidFrame | Rejection] | None:
        """Every frame valid, checked column by column; None if any check might fail.

        Exactly the checks of `check` and `decode_frame` for a batch whose
        every frame passes them, on columns of the batch: one asset of the
        Hello, known, and one valid channel with room for it; one length,
        the channel's, and 4 bytes per sample; sequence numbers rising from
        the asset's position, each within `MAX_SEQUENCE_JUMP` of the one
        before (the position a valid frame leaves); every sample, speed and
        load finite; timestamps and speeds in range (the server's clock read
        once for the batch). Samples are one ``frombuffer`` of the joined
        bytes, each frame a read-only row of one float64 matrix.
        """
        if not frames:
            return None
        head = frames[0]
        asset, channel, spr = head.asset, head.channel, head.samples_per_rev
        if asset not in self._hello or asset not in self._last:
            return None
        if check_channel_id(channel) is not None:
            return None
        if not MIN_SAMPLES_PER_REV <= spr <= MAX_SAMPLES_PER_REV:
            return None
        if any(
            f.asset != asset or f.channel != channel or f.samples_per_rev != spr for f in frames
        ):
            return None
        key = channel_key(asset, channel)
        if key not in self._lengths:
            self._lengths[key] = self._samples_per_rev(key)
        expected = self._lengths[key]
        if expected is not None and expected != spr:
            return None
        data = [f.samples for f in frames]
        nbytes = 4 * spr
        if any(len(d) != nbytes for d in data):
            return None
        sequences = [f.sequence for f in frames]
        if not self._sequences_fit(sequences, self._last[asset]):
            return None
        stamps = [f.timestamp_unix_nano for f in frames]
        if min(stamps) < EARLIEST_TIMESTAMP_NS or max(stamps) / 1e9 > (
            time.time() + MAX_CLOCK_AHEAD_SECONDS
        ):
            return None
        speeds = [f.speed_rpm if f.HasField("speed_rpm") else None for f in frames]
        loads = [f.load if f.HasField("load") else None for f in frames]
        if any(v is not None and not 0 < v <= MAX_SPEED_RPM for v in speeds):
            return None  # NaN fails the range too
        if any(v is not None and not math.isfinite(v) for v in loads):
            return None
        raw = np.frombuffer(b"".join(data), dtype="<f4").reshape(len(frames), spr)
        if not np.isfinite(raw).all():
            return None
        if self._channel_problem(asset, channel) is not None:
            return None
        matrix = raw.astype(np.float64)
        matrix.flags.writeable = False
        self._last[asset] = sequences[-1]
        self._lengths[key] = spr
        return [
            ValidFrame(asset, sequence, stamp / 1e9, speed, row, load, channel)
            for sequence, stamp, speed, row, load in zip(
                sequences, stamps, speeds, matrix, loads, strict=True
            )
        ]

    @staticmethod
    def _sequences_fit(sequences: list[int], last: int | None) -> bool:
        """True if every number is above the one before and in range of it (`sequence_problem`)."""
        previous = last
        for sequence in sequences:
            if previous is not None and sequence <= previous:
                return False
            if sequence_problem(sequence, previous) is not None:
                return False
            previous = sequence
        return True

    def check(
        self, frame: ingest_pb2.Frame, decoded: DecodedSamples | None = None
    ) -> ValidFrame | Rejection:
        """Validate ``frame``; a valid one advances its asset's last sequence.

        ``decoded`` is its samples as `decode_samples` gave them, if done for
        the batch.
        """
        asset = frame.asset
        if asset not in self._hello:
            return Rejection(
                _printable(asset[:128]),  # no valid id is longer: bounded for the ack and logs
                frame.sequence,
                RejectReason.ASSET_NOT_IN_HELLO,
                f"asset {_excerpt(asset)} is not one of this stream's Hello assets",
            )
        if asset not in self._last:
            return Rejection(
                asset,
                frame.sequence,
                RejectReason.UNKNOWN_ASSET,
                f"the server refuses asset {asset!r}",
            )
        channel = frame.channel
        key = channel_key(asset, channel) if check_channel_id(channel) is None else None
        if key is not None and key not in self._lengths:
            self._lengths[key] = self._samples_per_rev(key)
        result = decode_frame(
            frame,
            expected_samples_per_rev=None if key is None else self._lengths[key],
            last_sequence=self._last[asset],
            decoded=decoded,
        )
        if isinstance(result, ValidFrame):
            crowded = self._channel_problem(asset, channel)
            if crowded is not None:
                return Rejection(
                    asset, frame.sequence, RejectReason.TOO_MANY_CHANNELS, crowded, channel
                )
            self._last[asset] = result.sequence
            self._lengths[channel_key(asset, channel)] = result.samples.shape[0]
        return result

    def _channel_problem(self, asset: str, channel: str) -> str | None:
        """Why ``channel`` may not join ``asset`` (one too many), or None; counts it if it may."""
        known = self._channels.get(asset)
        if known is None:
            known = set(self._known(asset)) if self._known is not None else set()
            self._channels[asset] = known
        if channel in known:
            return None
        if len(known) >= self._max_channels:
            return (
                f"channel {channel!r} would be asset {asset!r}'s channel number "
                f"{len(known) + 1}, above the {self._max_channels} the server allows "
                "(asset_budget.max_channels)"
            )
        known.add(channel)
        return None

"""An Ack that always fits the message limit: its worst case is checked before the batch is applied.

An Ack lists every rejected frame of its batch (the agent drops those from
its buffer by asset and sequence) and each one's message for the agent's log.
A message can be longer than the frame it rejects (a 14.6 MiB batch of tiny
frames once needed a 23 MB Ack, after a frame of it had been applied, and the
Ack could not be sent). So:

* before anything is applied, `check_batch_fits` bounds the Ack of the worst
  case, every frame rejected without its message, and refuses a batch over
  the limit (``INVALID_ARGUMENT``, naming both sizes): only a hand-made batch
  of near-empty frames gets there, since a real frame is larger than its bare
  rejection;
* after the batch is applied, `fit_rejections` keeps each message while the
  Ack's budget allows and leaves out the rest (the reason and the sequence
  stay), so the Ack always fits.
"""

from __future__ import annotations

from collections.abc import Sequence

from gearwatch.server.frames import ProtocolError, Rejection
from gearwatch.v1 import ingest_pb2

__all__ = ["ACK_OVERHEAD_BYTES", "bare_rejection_bytes", "check_batch_fits", "fit_rejections"]

ACK_OVERHEAD_BYTES = 64
"""Room kept for the ServerMessage and Ack framing around the lists."""

_MAX_ASSET_CHARS = 128
"""A rejection names at most this many characters of an asset id (`StreamValidator.check`)."""


def _varint_bytes(value: int) -> int:
    """Bytes of ``value`` as a protobuf varint (a negative int64 takes 10)."""
    if value < 0:
        return 10
    return max(1, (value.bit_length() + 6) // 7)


def _field_bytes(length: int) -> int:
    """A length-delimited field of ``length`` bytes: tag, length, payload (0 if empty)."""
    return 0 if length == 0 else 1 + _varint_bytes(length) + length


def _entry_bytes(inner: int) -> int:
    """One element of a repeated message field: tag, length, the element."""
    return 1 + _varint_bytes(inner) + inner


def bare_rejection_bytes(asset: str, sequence: int) -> int:
    """An upper bound on the bytes of a rejection of ``asset``/``sequence``, without its message.

    The asset id as a rejection names it (at most 128 characters, each
    replaced by no more bytes than it had), the sequence, and the reason (one
    byte: every ``Rejection.Reason`` is below 128).
    """
    name = len(asset[:_MAX_ASSET_CHARS].encode("utf-8", "replace"))
    sequence_bytes = 0 if sequence == 0 else 1 + _varint_bytes(sequence)
    return _entry_bytes(_field_bytes(name) + sequence_bytes + 2)


def _message_bytes(message: str) -> int:
    """What a message adds to its rejection: its field, and up to 2 bytes of entry length."""
    return _field_bytes(len(message.encode())) + 2


def _positions_bytes(assets: Sequence[str]) -> int:
    """An upper bound on the Ack's positions of ``assets`` (flag and a 10-byte sequence each)."""
    return sum(_entry_bytes(_field_bytes(len(a.encode())) + 2 + 11) for a in assets)


def check_batch_fits(frames: Sequence[ingest_pb2.Frame], assets: Sequence[str], limit: int) -> None:
    """Refuse a batch whose Ack could exceed ``limit`` bytes even with every message left out.

    ``assets`` are those the Ack may report positions of (the stream's).
    Raises `ProtocolError` (``INVALID_ARGUMENT``) naming the sizes; called
    before anything of the batch is applied.
    """
    worst = (
        ACK_OVERHEAD_BYTES
        + _positions_bytes(assets)
        + sum(bare_rejection_bytes(f.asset, f.sequence) for f in frames)
    )
    if worst > limit:
        raise ProtocolError(
            f"a batch of {len(frames)} frames could need an Ack of {worst} bytes, over the "
            f"message limit of {limit} bytes: send fewer frames per batch"
        )


def fit_rejections(
    rejections: Sequence[Rejection], positions: Sequence[str], limit: int
) -> tuple[list[ingest_pb2.Rejection], int]:
    """The rejections as they go in the Ack, messages kept while they fit, and how many were cut.

    Messages are kept in order, each one only if it fits whole in what the
    bare rejections and ``positions`` leave of ``limit``.
    """
    budget = (
        limit
        - ACK_OVERHEAD_BYTES
        - _positions_bytes(positions)
        - sum(bare_rejection_bytes(r.asset, r.sequence) for r in rejections)
    )
    out: list[ingest_pb2.Rejection] = []
    left_out = 0
    for rejection in rejections:
        wire = rejection.to_proto()
        cost = _message_bytes(wire.message)
        if cost <= budget:
            budget -= cost
        else:
            wire.message = ""
            left_out += 1
        out.append(wire)
    return out, left_out

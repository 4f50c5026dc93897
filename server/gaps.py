"""The gaps an agent reports: sequence numbers it lost before they could reach the server.

An agent whose disk buffer filled up during a long outage drops its oldest
revolutions, and one that finds records damaged in its buffer skips them.
Either way it sends a ``gearwatch.v1.Gap`` in the batch stream, in number
order with its frames. The servicer hands each gap to `apply_gaps` before the
batch's frames: the sink counts the numbers above its committed position in
``gearwatch_frames_dropped_total{asset,reason}``, logs the range, and commits
the gap's last number as the asset's position. That makes a resent gap (after
a reconnect) count nothing, and lets the frames after it through.

A malformed gap (an asset the stream does not serve, ``first`` above
``last``, an unknown reason, a ``last`` above ``2**63 - 1`` or further above
the asset's position than ``MAX_SEQUENCE_JUMP``) ends the stream ``INVALID_ARGUMENT``: unlike a
bad frame it cannot be skipped, since it would move the committed position.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, MutableMapping

from gearwatch.server.frames import FrameSink, ProtocolError, StreamValidator, sequence_problem
from gearwatch.v1 import ingest_pb2

__all__ = ["GAP_REASONS", "apply_gaps", "check_gap_range", "gap_reason"]

GAP_REASONS = {
    value.number: value.name.lower()
    for value in ingest_pb2.Gap.DESCRIPTOR.enum_types_by_name["Reason"].values
    if value.number != 0
}
"""The ``reason`` label of each ``gearwatch.v1.Gap.Reason``: ``buffer_full``, ``buffer_damaged``."""


def gap_reason(gap: ingest_pb2.Gap, served: Iterable[str]) -> str:
    """The reason label of ``gap`` after checking it; `ProtocolError` if it is malformed."""
    if gap.asset not in served:
        raise ProtocolError(f"a gap for asset {gap.asset!r}, which this stream does not serve")
    if gap.first_sequence > gap.last_sequence:
        raise ProtocolError(
            f"asset {gap.asset}: gap from {gap.first_sequence} to {gap.last_sequence} "
            "runs backwards"
        )
    reason = GAP_REASONS.get(gap.reason)
    if reason is None:
        raise ProtocolError(f"asset {gap.asset}: gap reason {gap.reason} is not known")
    return reason


def check_gap_range(gap: ingest_pb2.Gap, position: int | None) -> None:
    """Refuse a gap whose end the asset cannot be moved to from ``position``.

    The store keeps positions in a signed 64-bit integer and a frame must fit
    above the new one, so the end obeys the frames' range
    (`gearwatch.server.frames.sequence_problem`); a gap that ends at or below
    ``position`` moves nothing and passes.
    """
    if position is not None and gap.last_sequence <= position:
        return
    problem = sequence_problem(gap.last_sequence, position)
    if problem is not None:
        raise ProtocolError(f"asset {gap.asset}: the gap's last {problem}")


def apply_gaps(
    gaps: Iterable[ingest_pb2.Gap],
    committed: MutableMapping[str, int | None],
    sink: FrameSink,
    validator: StreamValidator,
) -> Iterator[str]:
    """Report each gap to ``sink`` and advance its asset; yields the assets touched.

    Parameters
    ----------
    gaps : iterable of gearwatch.v1.Gap
        The batch's gaps, in the order sent.
    committed : mutable mapping of str to int or None
        The stream's served assets and their committed positions, updated.
    sink : FrameSink
        Counts and commits.
    validator : StreamValidator
        Told the new positions, so the batch's frames must lie above them.
    """
    for gap in gaps:
        reason = gap_reason(gap, committed)
        check_gap_range(gap, committed[gap.asset])
        position = sink.report_gap(gap.asset, gap.first_sequence, gap.last_sequence, reason)
        if position >= 0:
            committed[gap.asset] = position
            validator.advance(gap.asset, position)
        yield gap.asset

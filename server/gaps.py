"""The gaps an agent reports: sequence numbers it lost before they could reach the server.

An agent whose disk buffer filled up during a long outage drops its oldest
revolutions, and one that finds records damaged in its buffer skips them.
Either way it sends a ``gearwatch.v1.Gap`` in the batch stream, in number
order with its frames. The servicer checks each gap with `plan_gaps` and,
once the whole batch passed, commits it with `commit_gaps` before the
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

__all__ = ["GAP_REASONS", "check_gap_range", "commit_gaps", "gap_reason", "plan_gaps"]

GAP_REASONS = {
    value.number: value.name.lower()
    for value in ingest_pb2.Gap.DESCRIPTOR.enum_types_by_name["Reason"].values
    if value.number != 0
}
"""The ``reason`` label of each ``gearwatch.v1.Gap.Reason`` (``buffer_full``, ``buffer_damaged``,
``acquisition_overrun``); each exists at 0 in ``gearwatch_frames_dropped_total`` from the start."""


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


def plan_gaps(
    gaps: Iterable[ingest_pb2.Gap],
    positions: MutableMapping[str, int | None],
    validator: StreamValidator,
) -> list[tuple[ingest_pb2.Gap, str]]:
    """Check every gap of a batch and move ``positions`` to where they will leave each asset.

    Nothing is committed: the servicer checks the whole batch (gaps, frames,
    the size of its Ack) before anything of it touches the store, so a batch
    it refuses leaves no trace. ``validator`` is told the new positions, so
    the batch's frames must lie above them, as they will once `commit_gaps`
    has run.

    Parameters
    ----------
    gaps : iterable of gearwatch.v1.Gap
        The batch's gaps, in the order sent.
    positions : mutable mapping of str to int or None
        A copy of the stream's committed positions, advanced gap by gap.
    validator : StreamValidator
        Told the new positions.

    Returns
    -------
    list of (gearwatch.v1.Gap, str)
        Each gap with its reason label, for `commit_gaps`.
    """
    planned = []
    for gap in gaps:
        reason = gap_reason(gap, positions)
        position = positions[gap.asset]
        check_gap_range(gap, position)
        end = gap.last_sequence if position is None else max(position, gap.last_sequence)
        positions[gap.asset] = end
        validator.advance(gap.asset, end)
        planned.append((gap, reason))
    return planned


def commit_gaps(
    planned: Iterable[tuple[ingest_pb2.Gap, str]],
    committed: MutableMapping[str, int | None],
    sink: FrameSink,
) -> Iterator[str]:
    """Report each planned gap to ``sink`` and advance its asset; yields the assets touched."""
    for gap, reason in planned:
        position = sink.report_gap(gap.asset, gap.first_sequence, gap.last_sequence, reason)
        if position >= 0:
            committed[gap.asset] = position
        yield gap.asset

"""The streaming client's buffer: unacknowledged revolutions, their numbers, and what was lost.

`SendBuffer` sits between the source thread (`put`) and the gRPC request
generator (`take`), and applies what the server says (`welcome`, `ack`). The
revolutions themselves live in a `RecordStore`: `MemoryStore` (bounded in
revolutions; when full the source waits) or `gearwatch.agent.disk_buffer.
DiskBuffer` (bounded in bytes, survives a crash; when full the oldest go).

Numbering. A store numbers its records 0, 1, 2, ... as they are appended,
and a disk store keeps the numbers, so a revolution keeps its sequence number
across an agent restart and a resend is recognised by the server. The wire
sequence is the record's number plus the store's ``offset``, fixed at the
first Welcome the store ever sees: the first revolution is numbered right
after what the server has committed (0 on a fresh server). The offset then
changes only if a Welcome shows the server ahead of every number this agent
ever handed out (the agent's disk was replaced, or a power cut with
``fsync: never`` lost records the server had): numbering moves up past the
server's position instead of sending revolutions the server would take for
ones it already has.

Gaps. Numbers whose records a disk store lost (dropped when full, or found
damaged) travel as ``Gap`` messages in the batch stream, in number order
with the frames: a gap leaves only once every record below it has been sent
on the stream, since the server moves its committed position past the gap.

Acquisition overruns. Revolutions a live source lost before they were ever
cut (`gearwatch.agent.acquisition`) are numbered like any other: each is an
`OVERRUN_MARKER` record in the store, and a run of them leaves as one
``Gap`` of reason ``ACQUISITION_OVERRUN`` (`OVERRUN_GAP_REASON`): the
acquisition ring, or the device's buffer, was full, and the server counts them
in ``gearwatch_frames_dropped_total{reason="acquisition_overrun"}``, apart from
what a full disk buffer lost (``buffer_full``). The agent counts them too
(``TransportResult.overruns``, the periodic summary line). Every gap is logged
once, when first sent.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass

from gearwatch.agent.activity import DEFAULT_SUMMARY_INTERVAL, RejectionLog
from gearwatch.agent.disk_buffer import BUFFER_DAMAGED, BUFFER_FULL, Gap
from gearwatch.agent.record_stores import RecordStore
from gearwatch.v1 import ingest_pb2

__all__ = ["OVERRUN_GAP_REASON", "OVERRUN_MARKER", "BufferCounts", "SendBuffer"]

log = logging.getLogger(__name__)

_REASONS = {
    value.number: value.name.lower()
    for value in ingest_pb2.Rejection.DESCRIPTOR.enum_types_by_name["Reason"].values
}
_GAP_REASONS = {
    BUFFER_FULL: ingest_pb2.Gap.BUFFER_FULL,
    BUFFER_DAMAGED: ingest_pb2.Gap.BUFFER_DAMAGED,
}
OVERRUN_MARKER = b"\x00gearwatch-acquisition-overrun"
"""A record standing for one revolution lost in acquisition.

Its first byte is a protobuf tag of field number 0, which no serialised
``Frame`` can start with, so a marker is never mistaken for a revolution.
"""

OVERRUN_GAP_REASON = ingest_pb2.Gap.ACQUISITION_OVERRUN
"""The wire reason of an acquisition overrun's Gap (``acquisition_overrun`` on the server)."""

_GAP_BYTES = 192  # an upper bound for one Gap message (asset id of at most 128 bytes)


@dataclass(frozen=True)
class BufferCounts:
    """What `SendBuffer` counted (the client turns it into a ``TransportResult``)."""

    sent: int
    resent: int
    acknowledged: int
    rejected: dict[str, int]
    examples: dict[str, str]
    unacknowledged: int
    next_sequence: int | None
    dropped: int
    damaged: int
    overruns: int = 0


@dataclass
class _InFlight:
    """One batch sent and not yet acknowledged: its last record and last gap number."""

    last_record: int | None
    last_gap: int | None


class SendBuffer:
    """Unacknowledged revolutions of one asset, shared by the source thread and the stream.

    Parameters
    ----------
    asset : str
        The asset id frames are sent for.
    store : RecordStore
        Where the revolutions are kept.
    batch_revolutions : int
        The largest batch; the time each of the newest that many records was
        appended is kept, for the latency bound.
    rejections : RejectionLog or None
        Where rejected frames are logged, paced (one line per reason per
        interval); None: a `RejectionLog` at the default interval.
    """

    def __init__(
        self,
        asset: str,
        store: RecordStore,
        batch_revolutions: int,
        rejections: RejectionLog | None = None,
    ) -> None:
        self.asset = asset
        self.store = store
        self.rejections = rejections or RejectionLog(asset, DEFAULT_SUMMARY_INTERVAL)
        self.cond = threading.Condition()
        self._appended: deque[tuple[int, float]] = deque(maxlen=max(1, batch_revolutions))
        self._cursor = store.first_sequence
        self._gap_cursor = 0
        # Records recovered from a disk store may have been sent before the crash.
        self._sent_through = store.next_sequence - 1
        self._generation = 0
        self._welcomed = False
        self._source_done = False
        self._sealed = False
        self._in_flight: deque[_InFlight] = deque()
        self.counts: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.examples: dict[str, str] = {}
        self._markers: list[int] = []  # numbers of the overrun markers held, ascending
        self._logged_through = -1  # gaps up to this number have been logged

    # -- the source side ---------------------------------------------------------------

    def put(self, payload: bytes, stopping: threading.Event) -> bool:
        """Append one record, waiting while the store is full; False if stopped meanwhile."""
        with self.cond:
            if self.store.full and not stopping.is_set():
                log.warning(
                    "asset %s: %d revolutions unacknowledged (buffer full): source paused",
                    self.asset,
                    self.store.held,
                )
                while self.store.full and not stopping.is_set():
                    self.cond.wait(0.5)
                log.info("asset %s: buffer has room again: source resumed", self.asset)
            if stopping.is_set() or self._sealed:
                return False
            sequence = self.store.append(payload)
            self._appended.append((sequence, time.monotonic()))
            self.cond.notify_all()
            return True

    def put_lost(self, count: int, stopping: threading.Event) -> bool:
        """Number ``count`` revolutions lost in acquisition (sent as a Gap); False if stopped."""
        for _ in range(count):
            if not self.put(OVERRUN_MARKER, stopping):
                return False
            with self.cond:
                self._markers.append(self.store.next_sequence - 1)
        return True

    def _markers_in(self, lo: int, hi: int) -> int:
        """Overrun markers held numbered ``lo`` to ``hi``."""
        return bisect.bisect_right(self._markers, hi) - bisect.bisect_left(self._markers, lo)

    def _forget_markers(self, upto: int) -> None:
        del self._markers[: bisect.bisect_right(self._markers, upto)]

    def seal(self) -> None:
        """Refuse further records; once this returns no append is under way (close the store)."""
        with self.cond:
            self._sealed = True
            self.cond.notify_all()

    def finish_source(self) -> None:
        """The source has ended: once everything is acknowledged, the stream ends."""
        with self.cond:
            self._source_done = True
            self.cond.notify_all()

    @property
    def finished(self) -> bool:
        """The source has ended and nothing is left to acknowledge or report."""
        with self.cond:
            return self._source_done and self._drained()

    def _drained(self) -> bool:
        return self.store.held == 0 and not self.store.gaps

    # -- the stream side ---------------------------------------------------------------

    def open(self) -> int:
        """Start a new stream: the old one's request generator stops."""
        with self.cond:
            self._generation += 1
            self._welcomed = False
            self.cond.notify_all()
            return self._generation

    def close(self, generation: int) -> None:
        """The stream ``generation`` has ended."""
        with self.cond:
            if generation == self._generation:
                self._generation += 1
                self._welcomed = False
                self.cond.notify_all()

    def welcome(self, position: ingest_pb2.AssetPosition | None) -> int:
        """Forget what the server committed, fix or move the numbering, resend the rest.

        Returns how many revolutions sent before are to be sent again.
        """
        with self.cond:
            committed = position.committed_sequence if position and position.has_committed else None
            offset = self.store.offset
            if offset is None:
                starts = [self.store.first_sequence, *(g.first for g in self.store.gaps)]
                self.store.offset = (0 if committed is None else committed + 1) - min(starts)
            elif committed is not None:
                self._catch_up(committed, offset)
            self._cursor = self.store.first_sequence
            self._gap_cursor = 0
            self._in_flight.clear()
            self._welcomed = True
            self.cond.notify_all()
            return self.store.count(self.store.first_sequence, self._sent_through)

    def _catch_up(self, committed: int, offset: int) -> None:
        """Apply a Welcome's committed position to a store numbered before."""
        upto = min(committed - offset, self._sent_through)
        if upto >= self.store.first_sequence:
            first = self.store.first_sequence
            markers = self._markers_in(first, upto)
            self.counts["acknowledged"] += self.store.count(first, upto) - markers
            self.counts["overruns"] += markers
            self._forget_markers(upto)
            self.store.release(upto)
        self.store.settle_gaps(committed - offset)
        if committed - offset > self._sent_through:
            moved = committed + 1 - self.store.first_sequence
            if moved > offset:
                log.warning(
                    "asset %s: the server has committed up to %d, beyond every number this "
                    "agent gave; numbering moves up by %d",
                    self.asset,
                    committed,
                    moved - offset,
                )
                self.store.offset = moved

    def ack(self, ack: ingest_pb2.Ack) -> None:
        """Forget every record and gap the Ack commits or rejects."""
        committed: int | None = None
        for position in ack.committed:
            if position.asset == self.asset and position.has_committed:
                committed = position.committed_sequence
        rejected = {r.sequence: r for r in ack.rejections if r.asset == self.asset}
        with self.cond:
            batch = self._in_flight.popleft() if self._in_flight else _InFlight(None, None)
            offset = self.store.offset or 0
            if batch.last_gap is not None:  # received: the server counted what it lacked
                self.store.settle_gaps(batch.last_gap)
            if batch.last_record is not None:
                self._account(batch.last_record, committed, rejected, offset)
                self._forget_markers(batch.last_record)
            self.cond.notify_all()

    def _account(
        self,
        last: int,
        committed: int | None,
        rejected: dict[int, ingest_pb2.Rejection],
        offset: int,
    ) -> None:
        first = self.store.first_sequence
        if last < first:
            return
        held = self.store.count(first, last)
        refused = {s - offset: r for s, r in rejected.items() if first <= s - offset <= last}
        for sequence, r in sorted(refused.items()):
            self._reject(_REASONS.get(r.reason, f"reason_{r.reason}"), sequence + offset, r.message)
        top = first - 1 if committed is None else min(last, committed - offset)
        markers = self._markers_in(first, last)  # sent as a Gap: counted, never refused
        good = self.store.count(first, top) - sum(1 for s in refused if s <= top)
        good -= self._markers_in(first, top)
        self.counts["acknowledged"] += good
        self.counts["overruns"] += markers
        missing = held - markers - good - len(refused)
        if missing > 0:  # the server broke the contract: never wait for it
            self.rejected["unaccounted"] += missing
            self.examples.setdefault("unaccounted", "neither committed nor rejected in its ack")
            log.warning(
                "asset %s: %d frames up to %d neither committed nor rejected in their ack",
                self.asset,
                missing,
                last + offset,
            )
        self.store.release(last)

    def _reject(self, reason: str, sequence: int, message: str) -> None:
        self.rejected[reason] += 1
        self.rejections.note(reason, sequence, message)
        self.examples.setdefault(reason, message)

    def take(
        self, generation: int, most: int, latency: float, max_bytes: int
    ) -> ingest_pb2.FrameBatch | None:
        """The next batch for stream ``generation``, waiting for it; None ends the stream.

        A batch leaves at once if a gap is due, full (``most`` revolutions,
        fewer if they would not fit in ``max_bytes``), or partial once its
        oldest revolution waited ``latency`` seconds, or partial when the
        source has ended.
        """
        with self.cond:
            while generation == self._generation:
                if not self._welcomed:
                    self.cond.wait(1.0)
                    continue
                position = max(self._cursor, self.store.first_sequence)
                unsent = self.store.next_sequence - position
                due = self._due_gaps(position)
                if not unsent and not due:
                    if self._source_done and self._drained():
                        return None
                    self.cond.wait(1.0)
                    continue
                age = self._age(position)
                if due or unsent >= most or self._source_done or age >= latency:
                    batch = self._assemble(position, due, most, max_bytes)
                    if batch is not None:
                        return batch
                    continue
                self.cond.wait(latency - age)
            return None

    def _due_gaps(self, position: int) -> list[Gap]:
        """Gaps not yet sent on this stream that no unsent record precedes."""
        due: list[Gap] = []
        for gap in self.store.gaps:
            if gap.last < self._gap_cursor:
                continue
            if gap.first > position:
                break
            due.append(gap)
            position = max(position, gap.last + 1)
        return due

    def _age(self, sequence: int) -> float:
        """Seconds since record ``sequence`` was appended (infinite if not remembered)."""
        for number, when in self._appended:
            if number == sequence:
                return time.monotonic() - when
            if number > sequence:
                break
        return float("inf")

    def _assemble(
        self, position: int, due: Sequence[Gap], most: int, max_bytes: int
    ) -> ingest_pb2.FrameBatch | None:
        """Gaps first, then records up to the next gap; None if nothing could be taken."""
        offset = self.store.offset or 0
        if due:
            position = max(position, max(g.last for g in due) + 1)
        budget = max_bytes - _GAP_BYTES * len(due)
        records = self.store.read(position, most, budget) if most > 0 else []
        later = [
            g.first for g in self.store.gaps if g.first > position and g.last >= self._gap_cursor
        ]
        if later:
            records = [r for r in records if r[0] < min(later)]
        records, lost = self._split_markers(records)
        if not records and not due and lost is None:
            # Only holes are left before the next record or gap: step over them.
            self._cursor = min([*later, self.store.next_sequence])
            return None
        frames = [self._frame(sequence, payload, offset) for sequence, payload in records]
        gaps = [self._gap(g.first, g.last, _GAP_REASONS.get(g.reason), offset) for g in due]
        if lost is not None:
            gaps.append(self._gap(lost[0], lost[1], OVERRUN_GAP_REASON, offset))
        last_record = records[-1][0] if records else (lost[1] if lost else None)
        self._cursor = position if last_record is None else last_record + 1
        if due:
            self._gap_cursor = max(g.last for g in due) + 1
        self._in_flight.append(_InFlight(last_record, max(g.last for g in due) if due else None))
        self.store.sync()  # whatever the server may see is on the disk first
        return ingest_pb2.FrameBatch(frames=frames, gaps=gaps)

    def _split_markers(
        self, records: list[tuple[int, bytes]]
    ) -> tuple[list[tuple[int, bytes]], tuple[int, int] | None]:
        """Revolutions up to the first overrun marker; or, if the first is one, their run.

        A run of markers travels alone in its batch (a Gap after the batch's
        own gaps), so gaps and frames stay in number order.
        """
        run = 0
        while run < len(records) and records[run][1] == OVERRUN_MARKER:
            run += 1
        if run:
            first, last = records[0][0], records[run - 1][0]
            for sequence, _ in records[:run]:  # markers recovered from a disk buffer
                if not self._markers_in(sequence, sequence):
                    bisect.insort(self._markers, sequence)
            return [], (first, last)
        cut = next((i for i, r in enumerate(records) if r[1] == OVERRUN_MARKER), len(records))
        return records[:cut], None

    def _gap(
        self, first: int, last: int, reason: ingest_pb2.Gap.Reason | None, offset: int
    ) -> ingest_pb2.Gap:
        """One Gap message, logged the first time these numbers are sent."""
        gap = ingest_pb2.Gap(
            asset=self.asset,
            first_sequence=max(0, first + offset),
            last_sequence=max(0, last + offset),
            reason=ingest_pb2.Gap.REASON_UNSPECIFIED if reason is None else reason,
        )
        if last > self._logged_through:
            self._logged_through = last
            cause = (
                "acquisition overrun" if self._markers_in(first, last) else "lost from the buffer"
            )
            log.warning(
                "asset %s: gap %d..%d (%d revolutions, %s) reported to the server as %s",
                self.asset,
                gap.first_sequence,
                gap.last_sequence,
                last - first + 1,
                cause,
                ingest_pb2.Gap.Reason.Name(gap.reason),
            )
        return gap

    def _frame(self, sequence: int, payload: bytes, offset: int) -> ingest_pb2.Frame:
        frame = ingest_pb2.Frame.FromString(payload)
        frame.asset = self.asset
        frame.sequence = sequence + offset
        if sequence > self._sent_through:
            self._sent_through = sequence
            self.counts["sent"] += 1
        else:
            self.counts["resent"] += 1
        return frame

    def result(self) -> BufferCounts:
        """The counts so far."""
        with self.cond:
            offset = self.store.offset
            return BufferCounts(
                sent=self.counts["sent"],
                resent=self.counts["resent"],
                acknowledged=self.counts["acknowledged"],
                rejected=dict(self.rejected),
                examples=dict(self.examples),
                unacknowledged=self.store.held,
                next_sequence=None if offset is None else self.store.next_sequence + offset,
                dropped=self.store.dropped,
                damaged=self.store.damaged,
                overruns=self.counts["overruns"],
            )

"""Group commit: the writes of every waiting caller go in one transaction, one fsync.

Each stream commits its asset's batch before it acknowledges it, and an fsync
costs the same for one row as for a hundred. `GroupCommitter` lets the first
caller that finds the writer free write everything queued at that moment (a
leader), while callers that arrive during its transaction queue up; the next
leader takes them all. Nobody waits for a timer: an idle server commits each
batch at once, as before, and a busy one commits as many assets per fsync as
finished their batch during the previous fsync. Every caller returns only once
its own item is durable (or raises its own error), so commit-before-ack stays
exactly as strict as with one transaction per caller.

*Bounded groups.* Items have a weight (the bytes a row writes). A leader
writes its own item, then the waiting ones lightest first while the group
stays within ``max_weight``; the rest wait for the next leader. So a large
asset's commit makes another asset's wait at most the transaction under way
and its own, however many large ones queue: they each lead their own group.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = ["GroupCommitter", "GroupStats"]

T = TypeVar("T")

WriteGroup = Callable[[Sequence[T]], Sequence[BaseException | None]]
"""Writes the items in one transaction; returns each item's error (None if stored).

Raising fails every item of the group with that exception.
"""


@dataclass
class _Ticket(Generic[T]):
    item: T
    done: bool = False
    error: BaseException | None = None


@dataclass(frozen=True)
class GroupStats:
    """Counts since start: transactions written and items they held."""

    transactions: int
    items: int


class GroupCommitter(Generic[T]):
    """Batches concurrent `submit` calls into calls of ``write``, one at a time.

    Parameters
    ----------
    write : callable
        Writes a group in one transaction (see `WriteGroup`).
    weight : callable or None
        An item's weight (default 0 for all).
    max_weight : int or None
        The most weight a group carries besides its leader's item (None:
        no bound, every waiting item joins).

    Examples
    --------
    >>> groups = []
    >>> committer = GroupCommitter(lambda items: groups.append(list(items)) or [None] * len(items))
    >>> committer.submit("a"); committer.submit("b")
    >>> groups
    [['a'], ['b']]
    """

    def __init__(
        self,
        write: WriteGroup[T],
        *,
        weight: Callable[[T], int] | None = None,
        max_weight: int | None = None,
    ) -> None:
        self._write = write
        self._weight = weight or (lambda _item: 0)
        self._max_weight = max_weight
        self._queue_lock = threading.Lock()
        self._writer = threading.Lock()
        self._queue: list[_Ticket[T]] = []
        self._transactions = 0
        self._items = 0

    def submit(self, item: T) -> None:
        """Write ``item`` (grouped with whatever else waits); return once it is written.

        Raises the item's own error, or the group's if the whole write failed.
        """
        ticket = _Ticket(item)
        with self._queue_lock:
            self._queue.append(ticket)
        with self._writer:
            if not ticket.done:  # no earlier leader took it: lead a group
                with self._queue_lock:
                    group = self._take(ticket)
                self._run(group)
        if ticket.error is not None:
            raise ticket.error

    def _take(self, leader: _Ticket[T]) -> list[_Ticket[T]]:
        """The leader's ticket and the lightest waiting ones within ``max_weight`` (under lock)."""
        if self._max_weight is None:
            group, self._queue = self._queue, []
            return group
        others = sorted(
            ((self._weight(t.item), i, t) for i, t in enumerate(self._queue) if t is not leader),
            key=lambda entry: entry[:2],
        )
        group, left, total = [leader], [], 0
        for weight, _, t in others:
            if total + weight <= self._max_weight:
                group.append(t)
                total += weight
            else:
                left.append(t)
        self._queue = left
        return group

    def _run(self, group: list[_Ticket[T]]) -> None:
        errors: list[BaseException | None]
        try:
            errors = list(self._write([t.item for t in group]))
        except BaseException as exc:  # the transaction failed: so did every item in it
            errors = [exc] * len(group)
        if len(errors) != len(group):  # never report an item stored that may not be
            errors = [RuntimeError("a group write returned the wrong number of results")] * len(
                group
            )
        for ticket, error in zip(group, errors, strict=True):
            ticket.error, ticket.done = error, True
        self._transactions += 1
        self._items += len(group)

    def stats(self) -> GroupStats:
        """Transactions written and items they held, so far."""
        with self._writer:
            return GroupStats(self._transactions, self._items)

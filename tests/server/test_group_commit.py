"""Group commit: concurrent callers share transactions, each returns only once its item is in."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import pytest

from gearwatch.server.group_commit import GroupCommitter


class _Slow:
    """A write that takes a while (like an fsync) and records each group."""

    def __init__(self) -> None:
        self.groups: list[list[int]] = []
        self.durable: set[int] = set()

    def __call__(self, items: Sequence[int]) -> list[BaseException | None]:
        time.sleep(0.02)
        self.groups.append(list(items))
        self.durable.update(i for i in items if i >= 0)
        return [ValueError(f"bad {i}") if i < 0 else None for i in items]


def _run(committer: GroupCommitter[int], write: _Slow, items: list[int]) -> dict[int, str]:
    outcome: dict[int, str] = {}
    start = threading.Barrier(len(items))

    def submit(item: int) -> None:
        start.wait()
        try:
            committer.submit(item)
        except ValueError as exc:
            outcome[item] = str(exc)
        else:
            assert item in write.durable  # never returns before its item is written
            outcome[item] = "ok"

    threads = [threading.Thread(target=submit, args=(i,)) for i in items]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return outcome


def test_concurrent_items_share_transactions_and_each_gets_its_own_result() -> None:
    write = _Slow()
    committer = GroupCommitter(write)
    items = [*range(15), -1]
    outcome = _run(committer, write, items)
    assert outcome == {**{i: "ok" for i in range(15)}, -1: "bad -1"}
    assert sorted(i for group in write.groups for i in group) == sorted(items)  # each once
    stats = committer.stats()
    assert stats.items == len(items) and stats.transactions < len(items)


def test_a_failed_transaction_fails_every_item_in_it() -> None:
    def broken(items: Sequence[int]) -> list[BaseException | None]:
        raise OSError("disk full")

    committer: GroupCommitter[int] = GroupCommitter(broken)
    with pytest.raises(OSError, match="disk full"):
        committer.submit(1)


def test_a_write_returning_the_wrong_count_reports_no_item_stored() -> None:
    committer: GroupCommitter[int] = GroupCommitter(lambda items: [])
    with pytest.raises(RuntimeError, match="wrong number"):
        committer.submit(1)

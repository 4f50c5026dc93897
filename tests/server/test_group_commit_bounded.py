"""#13.2: a group commit is bounded in bytes, lightest rows first.

So a large asset's commit cannot hold a small one's for more than the
transaction under way.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import pytest

from gearwatch.server.group_commit import GroupCommitter


@pytest.mark.parametrize("heavy", [2, 4, 8])
def test_a_light_item_waits_for_at_most_the_group_under_way(heavy: int) -> None:
    groups: list[list[tuple[str, int]]] = []
    release = threading.Event()
    started = threading.Event()

    def write(items: Sequence[tuple[str, int]]) -> list[BaseException | None]:
        groups.append(list(items))
        if len(groups) == 1:
            started.set()
            assert release.wait(10)
        return [None] * len(items)

    committer: GroupCommitter[tuple[str, int]] = GroupCommitter(
        write, weight=lambda item: item[1], max_weight=100
    )
    first = threading.Thread(target=committer.submit, args=(("first", 500),))
    first.start()
    assert started.wait(10)
    threads = [
        threading.Thread(target=committer.submit, args=((f"heavy-{i}", 500),)) for i in range(heavy)
    ]
    for t in threads:
        t.start()
    light = threading.Thread(target=committer.submit, args=(("light", 10),))
    deadline = time.monotonic() + 10
    while len(committer._queue) < heavy and time.monotonic() < deadline:  # all queued
        time.sleep(0.001)
    light.start()
    while len(committer._queue) < heavy + 1 and time.monotonic() < deadline:
        time.sleep(0.001)
    release.set()
    for t in [first, light, *threads]:
        t.join(10)
    assert sum(len(g) for g in groups) == heavy + 2  # every item written once
    second = groups[1]
    assert ("light", 10) in second  # right after the group under way, not behind the heavy ones
    for group in groups:
        assert sum(w for _, w in group[1:]) <= 100  # besides its leader, within the bound
    assert committer.stats().transactions == len(groups)


def test_without_a_bound_every_waiting_item_joins_the_next_group() -> None:
    groups: list[list[int]] = []
    committer: GroupCommitter[int] = GroupCommitter(
        lambda xs: groups.append(list(xs)) or [None] * len(xs)
    )
    for i in range(3):
        committer.submit(i)
    assert groups == [[0], [1], [2]]

"""Property-based tests: asset caps and one stream per asset hold in any interleaving (#13.3, .6).

For any interleaving of Hellos (admits), first commits (creates), refused
assets (drops), batches being applied (``working``) and stream ends
(releases), over several identities and assets, against a
`StreamAdmission` checked after every step against a plain model of its rules:

* an admit succeeds exactly when the model says it may, and a refusal raises
  the error of the rule it breaks and counts that reason once;
* existing plus reserved assets never exceed ``max_assets`` (or the
  configured assets, if more were configured than the cap);
* an identity's created plus reserved assets never exceed
  ``max_assets_per_identity``;
* no asset is held by two live leases, and a lease whose stream ended while
  a batch was applying keeps its assets until the batch is over;
* once every lease is released, nothing is reserved and every asset can be
  admitted again.

A second property runs admits and releases from several threads at once and
checks the caps against what the admission itself reports.
"""

from __future__ import annotations

import os
import threading
from collections import Counter
from dataclasses import dataclass, field

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gearwatch.server.grpc_errors import AssetStreamingError, TooManyAssetsError
from gearwatch.server.stream_admission import Lease, StreamAdmission, StreamRefusal

PROPERTIES = settings(
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "300")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

ASSETS = tuple(f"gb{i}" for i in range(7))
IDENTITIES = (None, "line-1", "line-2")


class Signals:
    """Counts what admission reports, and checks connect/disconnect pair up."""

    def __init__(self) -> None:
        self.refused: Counter[StreamRefusal] = Counter()
        self.connected: set[str] = set()
        self.reserved: set[str] = set()

    def stream_refused(self, reason: StreamRefusal, count: int = 1) -> None:
        self.refused[reason] += count

    def asset_connected(self, asset: str, connected: bool) -> None:
        assert (asset in self.connected) != connected, asset
        (self.connected.add if connected else self.connected.discard)(asset)

    def asset_reserved(self, asset: str) -> None:
        assert asset not in self.reserved, asset
        self.reserved.add(asset)

    def asset_released(self, asset: str) -> None:
        self.reserved.remove(asset)


@dataclass
class Held:
    """A lease as the model sees it."""

    lease: Lease
    assets: set[str]
    new: set[str]
    identity: str | None
    busy: int = 0
    ended: bool = False


@dataclass
class Model:
    """The rules of `gearwatch.server.stream_admission`, written out plainly."""

    max_assets: int
    per_identity: int
    configured: frozenset[str]
    existing: set[str] = field(default_factory=set)
    created: Counter[str | None] = field(default_factory=Counter)
    held: list[Held] = field(default_factory=list)

    def live(self) -> list[Held]:
        return [h for h in self.held if not h.ended or h.busy]

    def reserved(self) -> set[str]:
        return {a for h in self.live() for a in h.new}

    def owned(self, identity: str | None) -> int:
        reserved = sum(len(h.new) for h in self.live() if h.identity == identity)
        return self.created[identity] + reserved

    def expect(self, assets: list[str], identity: str | None) -> StreamRefusal | None:
        """Why an admit of ``assets`` must be refused, or None if it must succeed."""
        if any(a in h.assets for h in self.live() for a in assets):
            return StreamRefusal.ASSET_STREAMING
        new = [a for a in assets if a not in self.existing and a not in self.reserved()]
        if new and len(self.existing) + len(self.reserved()) + len(new) > self.max_assets:
            return StreamRefusal.TOO_MANY_ASSETS
        if identity is not None and new and self.owned(identity) + len(new) > self.per_identity:
            return StreamRefusal.IDENTITY_ASSET_LIMIT
        return None


hello_assets = st.lists(st.sampled_from(ASSETS), min_size=1, max_size=3, unique=True)
steps = st.lists(
    st.one_of(
        st.tuples(st.just("admit"), st.sampled_from(IDENTITIES), hello_assets),
        st.tuples(st.just("create"), st.integers(0, 20), st.sampled_from(ASSETS)),
        st.tuples(st.just("drop"), st.integers(0, 20), hello_assets),
        st.tuples(st.just("begin"), st.integers(0, 20)),
        st.tuples(st.just("finish"), st.integers(0, 20)),
        st.tuples(st.just("release"), st.integers(0, 20)),
    ),
    max_size=60,
)


def _step(admission: StreamAdmission, model: Model, signals: Signals, step: tuple) -> None:  # type: ignore[type-arg]
    kind = step[0]
    if kind == "admit":
        _, identity, assets = step
        expected = model.expect(assets, identity)
        before = signals.refused.copy()
        try:
            lease = admission.admit(assets, identity)
        except AssetStreamingError:
            assert expected is StreamRefusal.ASSET_STREAMING
        except TooManyAssetsError as exc:
            assert expected in (StreamRefusal.TOO_MANY_ASSETS, StreamRefusal.IDENTITY_ASSET_LIMIT)
            cap = (
                "max_assets_per_identity" if expected.name.startswith("IDENTITY") else "max_assets"
            )
            assert f"admission.{cap})" in str(exc), exc
        else:
            assert expected is None, expected
            new = {a for a in assets if a not in model.existing and a not in model.reserved()}
            assert lease.new == new
            model.held.append(Held(lease, set(assets), set(new), identity))
            assert signals.refused == before
            return
        assert signals.refused - before == Counter({expected: 1})
        return
    if not model.held:
        return
    held = model.held[step[1] % len(model.held)]
    if kind == "create" and not (held.ended and not held.busy):
        asset = step[2]
        held.lease.created(asset)
        if asset in held.new:
            held.new.discard(asset)
            model.existing.add(asset)
            model.created[held.identity] += 1
    elif kind == "drop" and not (held.ended and not held.busy):
        dropped = held.assets & set(step[2])
        held.lease.drop(step[2])
        held.assets -= dropped
        held.new -= dropped
    elif kind == "begin" and not held.ended:
        held.lease._enter()  # what `Lease.working().__enter__` does
        held.busy += 1
    elif kind == "finish" and held.busy:
        held.lease._exit()
        held.busy -= 1
    elif kind == "release":
        held.lease.release()
        held.ended = True


def _check(admission: StreamAdmission, model: Model, signals: Signals) -> None:
    existing, reserved = admission.counts()
    assert (existing, reserved) == (len(model.existing), len(model.reserved()))
    assert existing + reserved <= max(model.max_assets, len(model.configured))
    for identity in IDENTITIES[1:]:
        assert model.owned(identity) <= model.per_identity
    live = [a for h in model.live() for a in h.assets]
    assert len(live) == len(set(live)), live  # no asset has two live leases
    assert signals.connected == set(live)
    assert signals.reserved - model.existing == model.reserved()  # a created one stays shown


@PROPERTIES
@given(
    max_assets=st.integers(1, 6),
    per_identity=st.integers(1, 4),
    configured=st.sets(st.sampled_from(ASSETS), max_size=4),
    plan=steps,
)
def test_caps_and_one_stream_per_asset_hold_under_any_interleaving(
    max_assets: int,
    per_identity: int,
    configured: set[str],
    plan: list[tuple],  # type: ignore[type-arg]
) -> None:
    signals = Signals()
    admission = StreamAdmission(
        max_assets=max_assets,
        max_assets_per_identity=per_identity,
        existing=configured,
        signals=signals,
    )
    model = Model(max_assets, per_identity, frozenset(configured), existing=set(configured))
    for step in plan:
        _step(admission, model, signals, step)
        _check(admission, model, signals)
    for held in model.held:  # every stream ends, its last batch too
        held.lease.release()
        for _ in range(held.busy):
            held.lease._exit()
        held.busy, held.ended = 0, True
    _check(admission, model, signals)
    assert admission.counts() == (len(model.existing), 0)
    assert not signals.connected and signals.reserved <= model.existing
    for asset in sorted(model.existing):  # every existing asset can stream again
        admission.admit([asset], identity=None).release()


@PROPERTIES
@given(
    max_assets=st.integers(1, 8),
    per_identity=st.integers(1, 4),
    plans=st.lists(
        st.lists(st.tuples(hello_assets, st.booleans()), min_size=1, max_size=12),
        min_size=2,
        max_size=4,
    ),
)
def test_caps_hold_with_admits_and_releases_from_several_threads(
    max_assets: int, per_identity: int, plans: list[list[tuple[list[str], bool]]]
) -> None:
    """Each thread is one identity: it admits, maybe creates what it reserved, and releases."""
    admission = StreamAdmission(max_assets=max_assets, max_assets_per_identity=per_identity)
    created: Counter[str] = Counter()
    streaming: Counter[str] = Counter()
    lock = threading.Lock()
    go = threading.Barrier(len(plans))
    problems: list[str] = []

    def run(identity: str, plan: list[tuple[list[str], bool]]) -> None:
        go.wait(10)
        for assets, create in plan:
            try:
                lease = admission.admit(assets, identity)
            except (AssetStreamingError, TooManyAssetsError):
                continue
            with lock:
                streaming.update(assets)
                if any(n > 1 for n in streaming.values()):
                    problems.append(f"two live streams: {dict(streaming)}")
            existing, reserved = admission.counts()
            if existing + reserved > max_assets:
                problems.append(f"{existing} existing + {reserved} reserved > {max_assets}")
            if create:
                for asset in sorted(lease.new):
                    lease.created(asset)
                    with lock:
                        created[identity] += 1
            with lock:
                streaming.subtract(assets)
            lease.release()

    threads = [threading.Thread(target=run, args=(f"id{i}", plan)) for i, plan in enumerate(plans)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert not problems, problems[:3]
    existing, reserved = admission.counts()
    assert reserved == 0
    assert existing == sum(created.values()) <= max_assets
    assert all(n <= per_identity for n in created.values()), created


@pytest.mark.parametrize("configured", [3, 9])
def test_more_configured_assets_than_the_cap_admit_them_all_and_no_new_one(configured: int) -> None:
    """Configured assets are never refused for the cap; a new one is once the cap is reached."""
    names = [f"cfg{i}" for i in range(configured)]
    admission = StreamAdmission(max_assets=5, max_assets_per_identity=5, existing=names)
    leases = [admission.admit([name], identity="line-1") for name in names]
    if configured >= 5:
        with pytest.raises(TooManyAssetsError, match=r"admission\.max_assets\)"):
            admission.admit(["new"], identity=None)
    for lease in leases:
        lease.release()
    assert admission.counts() == (configured, 0)

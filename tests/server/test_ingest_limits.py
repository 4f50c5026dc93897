"""#13.2, .4, .5 at the Ingest level: first length, budget, numbering reset.

The first length is fixed under the asset's lock, the longest revolution
derives from the budget, and an operator can reset an asset's numbering.

Real store (SQLite on disk), real pipeline and detectors, real threads; no mocks.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.server.budget import AssetBudget
from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import RejectReason, ValidFrame
from gearwatch.server.grpc_errors import LengthConflictError, OverBudgetError, status_for
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore

HOST = PluginHost(autoload=False)
PIPELINE = PipelineConfig(detectors=(DetectorSpec("kurtosis", "kurtosis"),), learn_revolutions=20)
CONFIG = ServerConfig(default_pipeline=PIPELINE)


def frames(asset: str, first: int, count: int, length: int, seed: int = 0) -> list[ValidFrame]:
    rng = np.random.default_rng([seed, first, length])
    rows = rng.standard_normal((count, length)).astype(np.float32).astype(np.float64)
    return [
        ValidFrame(asset, first + i, 1.7e9 + first + i, None, row) for i, row in enumerate(rows)
    ]


def make(store: SqliteStateStore, config: ServerConfig = CONFIG) -> Ingest:
    return Ingest(config, store, ServerMetrics(CollectorRegistry(), version="test"), HOST)


# -- #13.5: one first length, fixed with the asset's first commit --------------------------


@pytest.mark.parametrize("seed", range(4))
def test_concurrent_first_batches_of_two_lengths_fix_exactly_one(tmp_path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        ingest = make(store)
        for trial in range(10):
            asset = f"new-{trial}"
            ingest.open_assets([asset])
            lengths = [64, 128] if rng.random() < 0.5 else [128, 64]
            go = threading.Barrier(2)
            outcome: dict[int, object] = {}

            def send(
                length: int,
                asset: str = asset,
                go: threading.Barrier = go,
                outcome: dict[int, object] = outcome,
            ) -> None:
                batch = frames(asset, 0, int(rng.integers(1, 6)), length)
                go.wait(5)
                try:
                    outcome[length] = ingest.apply(asset, batch)
                except LengthConflictError as exc:
                    outcome[length] = exc

            threads = [threading.Thread(target=send, args=(n,)) for n in lengths]
            for t in threads:
                t.start()
            for t in threads:
                t.join(30)
            won = [n for n, o in outcome.items() if isinstance(o, int)]
            assert len(won) == 1, outcome
            (lost,) = (n for n in lengths if n not in won)
            refused = outcome[lost]
            assert isinstance(refused, LengthConflictError)
            assert refused.rejections and {r.reason for r in refused.rejections} == {
                RejectReason.WRONG_LENGTH
            }
            assert status_for(refused)[0].name == "UNAVAILABLE"
            assert ingest.samples_per_rev(asset) == won[0]
            record = store.load(asset)
            assert record is not None and record.state is not None
            assert record.state.samples_per_rev == won[0]
            assert record.revolutions == outcome_frames(outcome[won[0]])


def outcome_frames(last: object) -> int:
    assert isinstance(last, int)
    return last + 1  # the winner's frames 0..last, and nothing of the loser's


def test_the_first_length_survives_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path, exclusive=True) as store:
        make(store).apply("gb", frames("gb", 0, 3, 96))
    with SqliteStateStore(path, exclusive=True) as store:
        ingest = make(store)
        assert ingest.samples_per_rev("gb") == 96
        with pytest.raises(LengthConflictError):
            ingest.apply("gb", frames("gb", 3, 2, 64))
        assert store.load("gb").last_sequence == 2  # type: ignore[union-attr]


# -- #13.2: the longest revolution follows from the budget ----------------------------------


def test_a_first_length_above_the_budget_is_refused_before_it_is_learned(
    tmp_path: Path,
) -> None:
    budget = AssetBudget(memory_bytes=1 << 20, state_bytes=1 << 20)
    config = replace(CONFIG, asset_budget=budget)
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        ingest = make(store, config)
        cap = ingest._lengths.max_samples_per_rev(PIPELINE)
        assert 1_000 < cap < 1 << 20  # derived: neither the wire's limit nor a floor
        with pytest.raises(OverBudgetError) as refused:
            ingest.apply("gb", frames("gb", 0, 2, cap + 1))
        assert {r.reason for r in refused.value.rejections} == {RejectReason.WRONG_LENGTH}
        assert str(cap) in str(refused.value)
        assert status_for(refused.value)[0].name == "INVALID_ARGUMENT"
        assert store.load("gb") is None and ingest.samples_per_rev("gb") is None
        assert ingest.apply("gb", frames("gb", 0, 2, cap)) == 1  # the cap itself is allowed


def test_an_explicit_cap_replaces_the_derived_one(tmp_path: Path) -> None:
    config = replace(CONFIG, asset_budget=AssetBudget(max_samples_per_rev=100))
    with SqliteStateStore(tmp_path / "state.sqlite", exclusive=True) as store:
        ingest = make(store, config)
        with pytest.raises(OverBudgetError):
            ingest.apply("gb", frames("gb", 0, 1, 101))
        assert ingest.apply("gb", frames("gb", 0, 1, 100)) == 0


# -- #13.4: an operator resets an asset's numbering ----------------------------------------


def test_reset_numbering_forgets_the_position_and_keeps_the_model(tmp_path: Path) -> None:
    path = tmp_path / "state.sqlite"
    top = 2**62
    with SqliteStateStore(path, exclusive=True) as store:
        ingest = make(store)
        assert ingest.reset_numbering("never-seen") is False
        assert store.load("never-seen") is None  # a typo creates nothing
        ingest.apply("gb", frames("gb", top - 30, 30, 64))  # learned, near a wedged top
        before = store.load("gb")
        assert before is not None and before.state is not None
        assert ingest.apply("gb", frames("gb", 0, 2, 64)) == top - 1  # skipped: below it
        assert ingest.reset_numbering("gb") is True
        assert ingest.open_assets(["gb"]) == {"gb": None}
        after = store.load("gb")  # checksum verified on load
        assert after is not None and after.last_sequence is None
        assert after.state == before.state and after.revolutions == before.revolutions
        assert ingest.apply("gb", frames("gb", 0, 2, 64)) == 1  # accepted from its next frame
        assert store.load("gb").revolutions == before.revolutions + 2  # type: ignore[union-attr]
        status = {s.asset: s for s in ingest.status()}["gb"]
        assert status.committed_sequence == 1
        assert status.detectors[0].phase == "monitoring"  # the learned model is kept
    with SqliteStateStore(path, exclusive=True) as store:  # and a restart sees the new numbering
        assert make(store).open_assets(["gb"]) == {"gb": 1}


def test_reset_numbering_refuses_to_resign_a_damaged_record(tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "state.sqlite"
    with SqliteStateStore(path, exclusive=True) as store:
        make(store).apply("gb", frames("gb", 0, 3, 64))
    conn = sqlite3.connect(path)
    conn.execute("UPDATE asset_state SET revolutions = revolutions + 1")
    conn.commit()
    conn.close()
    with SqliteStateStore(path, exclusive=True) as store:
        from gearwatch.server.store import StoreError

        with pytest.raises(StoreError, match="checksum"):
            store.forget_sequence("gb")

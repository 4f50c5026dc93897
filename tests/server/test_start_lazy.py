"""A start that restores detectors on first use: what users see is what a whole restore shows.

`ServedAssets.open_stored` serves stored assets from their rows' summaries
(`gearwatch.server.state_summary.StateSummary`) and restores an asset's detectors on
its first use. Compared here against the whole restore of today's start
(`ServedAssets.get` of every asset) on the same real SQLite store: the same
``/metrics`` lines for every asset from the first scrape, the same status
(phase, progress, S_d, C_dd, position), the same detector state once an
asset is used, and the same refusal when a baseline was learned under other
parameters.

The rows' summaries are read from the store file the way the store's
``load_summaries`` is to read them (its row text, parts left unread); until
the store offers that method the test reads the rows itself.
"""

from __future__ import annotations

import dataclasses
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry, generate_latest

from gearwatch.agent.simulator import GearboxModel, GearboxSimulator
from gearwatch.plugins.detector import Phase
from gearwatch.server.config import ServerConfig, load_server_config
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.served_assets import ServedAssets
from gearwatch.server.state import StateMismatchError, StateRecordError
from gearwatch.server.state_summary import RecordSummary, StateSummary
from gearwatch.server.store import SqliteStateStore

LEARN = 20
PIPELINE = PipelineConfig(
    (
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("kurtosis", "kurtosis"),
    ),
    learn_revolutions=LEARN,
)


def _config(state: Path, pipeline: PipelineConfig = PIPELINE) -> ServerConfig:
    config = load_server_config(
        None, {"grpc_listen": "127.0.0.1:0", "metrics_listen": "127.0.0.1:0", "state": state}
    )
    return dataclasses.replace(config, default_pipeline=pipeline)


def _teach(state: Path, asset: str, revolutions: int, seed: int) -> None:
    rows = GearboxSimulator(GearboxModel(spall_onset_day=None), seed=seed).revolutions(
        revolutions, 1.0
    )
    now = time.time()
    frames = [
        ValidFrame(asset=asset, sequence=i, timestamp=now + i, speed_rpm=1000.0, samples=row)
        for i, row in enumerate(rows)
    ]
    with SqliteStateStore(state) as store:
        ingest = Ingest(
            _config(state), store, ServerMetrics(CollectorRegistry()), PluginHost(autoload=False)
        )
        try:
            ingest.apply(asset, frames)
        finally:
            ingest.close()


def _fleet(tmp_path: Path, seed: int) -> tuple[Path, dict[str, str]]:
    """A store of assets in every shape a start meets; their kinds by name."""
    rng = np.random.default_rng(seed)
    state = tmp_path / "state.sqlite"
    kinds: dict[str, str] = {}
    for i in range(int(rng.integers(3, 6))):
        kind = str(rng.choice(["monitoring", "learning", "forgotten"]))
        name = f"gb-{i}"
        kinds[name] = kind
        count = int(rng.integers(LEARN + 2, LEARN + 30)) if kind != "learning" else LEARN // 2
        _teach(state, name, count, seed=int(rng.integers(1 << 30)))
        if kind == "forgotten":
            with SqliteStateStore(state) as store:
                store.forget_state(name)
    return state, kinds


def _summaries(state: Path) -> dict[str, RecordSummary]:
    """Every row's summary from its text alone (what ``load_summaries`` gives)."""
    with sqlite3.connect(state) as conn:
        rows = conn.execute(
            "SELECT asset, last_sequence, state, revolutions FROM asset_state"
        ).fetchall()
    return {
        key: RecordSummary(
            key, last, revolutions, None if text is None else StateSummary.from_row_text(key, text)
        )
        for key, last, text, revolutions in rows
    }


def _served(state: Path, config: ServerConfig) -> tuple[ServedAssets, CollectorRegistry, Any]:
    registry = CollectorRegistry()
    store = SqliteStateStore(state)
    return (
        ServedAssets(config, store, ServerMetrics(registry), PluginHost(autoload=False)),
        registry,
        store,
    )


def _asset_lines(registry: CollectorRegistry) -> list[str]:
    text = generate_latest(registry).decode()
    return sorted(line for line in text.splitlines() if 'asset="' in line)


def _status(served: ServedAssets) -> dict[str, tuple[Any, ...]]:
    """Per asset: position, life count and each detector's phase, progress, S_d and C_dd."""
    out: dict[str, tuple[Any, ...]] = {}
    for asset in served.all():
        detectors = tuple(
            (
                slot.name,
                slot.detector.phase,
                slot.learning_progress,
                None if asset.latest.get(slot.name) is None else asset.latest[slot.name],
            )
            for slot in asset.pipeline.slots
        )
        out[asset.name] = (asset.last_sequence, asset.pipeline.revolutions, detectors)
    for waiting in served.waiting():
        out[waiting.name] = (waiting.last_sequence, waiting.revolutions, tuple(waiting.detectors()))
    return out


@pytest.mark.parametrize("seed", range(3))
def test_a_lazy_start_shows_what_a_whole_restore_shows(tmp_path: Path, seed: int) -> None:
    state, kinds = _fleet(tmp_path, seed)
    config = dataclasses.replace(
        _config(state), assets={**_config(state).assets, "configured-only": PIPELINE}
    )
    eager, eager_registry, eager_store = _served(state, config)
    lazy, lazy_registry, lazy_store = _served(state, config)
    try:
        for name in [*kinds, "configured-only"]:
            eager.get(name)
        lazy.open_stored(_summaries(state), configured=config.assets)
        restored_now = {a.name for a in lazy.all()}
        # only a forgotten state (nothing to summarise) is restored at start
        assert restored_now == {n for n, k in kinds.items() if k == "forgotten"}
        assert {w.name for w in lazy.waiting()} == set(kinds) - restored_now | {"configured-only"}
        assert _asset_lines(lazy_registry) == _asset_lines(eager_registry)
        assert _status(lazy) == _status(eager)
        for name in [*kinds, "configured-only"]:  # first use: the whole restore
            used, reference = lazy.get(name), eager.get(name)
            assert used is not None and reference is not None and not lazy.is_waiting(name)
            assert used.pipeline.save_state() == reference.pipeline.save_state()
            assert (used.last_sequence, used.latest) == (reference.last_sequence, reference.latest)
        assert lazy.waiting() == [] and _asset_lines(lazy_registry) == _asset_lines(eager_registry)
    finally:
        eager_store.close()
        lazy_store.close()


def test_a_waiting_asset_reports_its_learning_progress(tmp_path: Path) -> None:
    state = tmp_path / "state.sqlite"
    _teach(state, "gb", LEARN // 4, seed=3)
    served, _, store = _served(state, _config(state))
    try:
        served.open_stored(_summaries(state), configured=())
        (waiting,) = served.waiting()
        assert waiting.detectors() == [
            ("optimal_filter", Phase.LEARNING, 0.25, None),
            ("kurtosis", Phase.LEARNING, 0.25, None),
        ]
        assert (waiting.last_sequence, waiting.revolutions) == (LEARN // 4 - 1, LEARN // 4)
        assert waiting.samples_per_rev == 1200 and served.waiting_asset("gb") is waiting
        assert served.waiting_asset("other") is None and not served.is_waiting("other")
    finally:
        store.close()


def test_a_baseline_of_other_parameters_refuses_a_lazy_start_as_a_whole_restore_does(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state.sqlite"
    for name in ("gb-1", "gb-2"):
        _teach(state, name, LEARN + 5, seed=9)
    changed = PipelineConfig(
        (
            DetectorSpec("optimal_filter", "optimal_filter", {"order": 3}),
            DetectorSpec("kurtosis", "kurtosis"),
        ),
        learn_revolutions=LEARN,
    )
    eager, _, eager_store = _served(state, _config(state, changed))
    lazy, _, lazy_store = _served(state, _config(state, changed))
    try:
        whole = []
        for name in ("gb-1", "gb-2"):
            with pytest.raises(StateMismatchError) as refused:
                eager.get(name)
            whole += [str(p) for p in refused.value.problems]
        with pytest.raises(StateMismatchError) as summarised:
            lazy.open_stored(_summaries(state), configured=())
        assert [str(p) for p in summarised.value.problems] == whole
        assert "params.order 2 → 3" in str(summarised.value)
        assert "gearwatch relearn gb-2" in str(summarised.value)
    finally:
        eager_store.close()
        lazy_store.close()


def test_a_row_summary_is_the_whole_records_and_refuses_what_it_cannot_read(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state.sqlite"
    _teach(state, "gb", LEARN + 7, seed=5)
    with SqliteStateStore(state) as store:
        record = store.load("gb")
    assert record is not None and record.state is not None
    summary = _summaries(state)["gb"]
    assert summary.state == StateSummary.of(record.state)
    assert (summary.last_sequence, summary.revolutions) == (record.last_sequence, 27)
    with sqlite3.connect(state) as conn:
        (text,) = conn.execute("SELECT state FROM asset_state WHERE asset = 'gb'").fetchone()
    with pytest.raises(StateRecordError, match="of asset 'gb'"):
        StateSummary.from_row_text("other", text)
    with pytest.raises(StateRecordError, match="version"):
        StateSummary.from_row_text("gb", text.replace('"version":2', '"version":9', 1))
    with pytest.raises(StateRecordError, match="fingerprint"):
        StateSummary.from_row_text("gb", text.replace('"fingerprint":"', '"fingerprint":"x', 1))
    with pytest.raises(StateRecordError, match="not JSON"):
        StateSummary.from_row_text("gb", text[:-3])

"""Per-bin baselines: one threshold per operating bin, learned from that bin's revolutions only.

Bin A runs at 500 rpm with amplitude 1, bin B at 1500 rpm with amplitude 3.
Each bin's ``rms`` threshold is learned on its own revolutions, so a B
revolution is not flagged by A's threshold and an A revolution at B's level is;
a bin still learning reports learning (C_dd 0, no score, its own progress),
whatever the other bin knows; revolutions without a speed are ``unknown``,
never scored, counted. Per-bin states survive a save and restore (and the
state file's strict reader), other edges are refused, and a pipeline without
bins is untouched by speeds and loads.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from gearwatch.agent.framing import Framing
from gearwatch.offline.replay import ReplaySummary, replay
from gearwatch.plugins.detector import Phase, StateError
from gearwatch.server.app import ServerApp
from gearwatch.server.config import ServerConfig, load_server_config
from gearwatch.server.frames import ValidFrame
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.operating_bins import (
    MAX_OPERATING_BINS,
    UNKNOWN_BIN,
    OperatingBins,
)
from gearwatch.server.pipeline import AssetPipeline, BinnedSlot, Scored
from gearwatch.server.pipeline_config import (
    ConfigError,
    DetectorSpec,
    PipelineConfig,
    parse_pipeline,
)
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.state import AssetState, capture, identify_pipeline
from gearwatch.server.store import SqliteStateStore
from gearwatch.v1 import ingest_pb2
from tests.server.running import scrape
from tests.server.test_grpc_service import RawStream

HOST = PluginHost(autoload=False)
LEARN = 20
SPR = 64
SLOW, FAST = 500.0, 1500.0
A, B = "speed_rpm=(-inf,1000)", "speed_rpm=[1000,inf)"
BINS = OperatingBins(speed_rpm=(1000.0,))
CONFIG = PipelineConfig(
    detectors=(DetectorSpec("rms", "rms"),),
    learn_revolutions=LEARN,
    sensor_faults=None,
    operating_bins=BINS,
)


def noise(count: int, amplitude: float, seed: int) -> np.ndarray:
    return amplitude * np.random.default_rng(seed).standard_normal((count, SPR))


def speeds(count: int, rpm: float) -> np.ndarray:
    return np.full(count, rpm)


def by_bin(scored: list[Scored]) -> dict[str | None, list[Scored]]:
    out: dict[str | None, list[Scored]] = {}
    for s in scored:
        out.setdefault(s.bin, []).append(s)
    return out


def learned_pipeline() -> AssetPipeline:
    """Both bins learned, interleaved: A at amplitude 1, B at amplitude 3."""
    pipeline = AssetPipeline("gb", CONFIG, HOST)
    block = np.empty((2 * LEARN, SPR))
    block[0::2], block[1::2] = noise(LEARN, 1.0, 1), noise(LEARN, 3.0, 2)
    rpm = np.empty(2 * LEARN)
    rpm[0::2], rpm[1::2] = SLOW, FAST
    pipeline.process(block, speed_rpm=rpm)
    return pipeline


# -- configuration -------------------------------------------------------------------------


def test_pipeline_bins_apply_to_every_detector_unless_it_overrides_or_opts_out() -> None:
    config = parse_pipeline(
        {
            "operating_bins": {"speed_rpm": [600, 1200], "load": [50]},
            "detectors": [
                "rms",
                {"plugin": "kurtosis", "operating_bins": False},
                {"name": "rms_load", "plugin": "rms", "operating_bins": {"load": [25, 75]}},
            ],
        },
        "f.yaml: pipeline",
    )
    rms, kurtosis, rms_load = config.detectors
    assert config.bins_for(kurtosis) is None
    assert config.bins_for(rms_load) == OperatingBins(load=(25.0, 75.0))
    bins = config.bins_for(rms)
    assert bins is not None and bins.count == 6
    assert bins.labels[:3] == (
        "speed_rpm=(-inf,600) load=(-inf,50)",
        "speed_rpm=(-inf,600) load=[50,inf)",
        "speed_rpm=[600,1200) load=(-inf,50)",
    )
    assert bins.labels[-1] == "speed_rpm=[1200,inf) load=[50,inf)"
    assert parse_pipeline({"operating_bins": False}, "w", config).operating_bins is None
    assert parse_pipeline({}, "w", config).operating_bins == bins  # inherited from the default


@pytest.mark.parametrize(
    ("section", "match"),
    [
        ({"operating_bins": {"speed": [600]}}, r"pipeline\.operating_bins: unknown keys"),
        ({"operating_bins": {"speed_rpm": [1200, 600]}}, "strictly increase"),
        ({"operating_bins": {"speed_rpm": [0, 600]}}, "above 0"),
        ({"operating_bins": {"load": [float("nan")]}}, "finite"),
        ({"operating_bins": {"load": []}}, "non-empty list"),
        ({"operating_bins": {"load": [True]}}, "numbers"),
        ({"operating_bins": {}}, "speed_rpm, of load"),
        ({"operating_bins": None}, "expected false or a mapping"),
        ({"operating_bins": {"speed_rpm": [1, 2, 3], "load": [1, 2, 3, 4]}}, "more than 16"),
        (
            {"detectors": [{"plugin": "rms", "operating_bins": [600]}]},
            r"detectors\[0\]\.operating_bins: expected false",
        ),
    ],
)
def test_bad_operating_bins_name_the_key(section: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_pipeline(section, "f.yaml: pipeline")


def test_the_bin_budget_is_sixteen() -> None:
    assert OperatingBins(speed_rpm=(1.0, 2.0, 3.0), load=(1.0, 2.0, 3.0)).count == 16
    assert MAX_OPERATING_BINS == 16


def test_routing_is_closed_below_open_above_and_nan_is_unknown() -> None:
    bins = OperatingBins(speed_rpm=(600.0, 1200.0), load=(50.0,))
    rpm = np.array([599.0, 600.0, 1200.0, 700.0, np.nan, 700.0])
    load = np.array([10.0, 50.0, 99.0, np.nan, 10.0, 49.999])
    codes = bins.route(6, speed_rpm=rpm, load=load)
    assert [bins.label(int(c)) for c in codes] == [
        "speed_rpm=(-inf,600) load=(-inf,50)",
        "speed_rpm=[600,1200) load=[50,inf)",
        "speed_rpm=[1200,inf) load=[50,inf)",
        UNKNOWN_BIN,
        UNKNOWN_BIN,
        "speed_rpm=[600,1200) load=(-inf,50)",
    ]
    assert (bins.route(2, speed_rpm=rpm[:2]) == -1).all()  # the load is needed and missing


# -- per-bin baselines ----------------------------------------------------------------------


def test_each_bin_has_its_own_threshold_learned_from_its_own_revolutions() -> None:
    pipeline = learned_pipeline()
    slot = pipeline.slots[0]
    assert isinstance(slot, BinnedSlot)
    thresholds = {
        slot.bins.labels[code]: bin_slot.detector.save_state()["threshold"]
        for code, bin_slot in slot.baselines.slots.items()
    }
    assert set(thresholds) == {A, B}
    # B's revolutions at A's level, A's at B's level: each judged by its own bin only
    out = pipeline.process(
        np.r_[noise(5, 3.0, 3), noise(5, 3.0, 4)], speed_rpm=np.r_[speeds(5, FAST), speeds(5, SLOW)]
    )
    scored = by_bin(out)
    assert set(scored) == {A, B}
    b_rows, a_rows = scored[B][0].results, scored[A][0].results
    assert a_rows.threshold < 2.0 < 3.0 < b_rows.threshold  # ≈ 1.3 and ≈ 4: learned apart
    assert b_rows.cdd.tolist() == [0] * 5  # amplitude 3 is healthy at 1500 rpm
    assert a_rows.cdd.tolist() == [1] * 5  # and a fault at 500 rpm
    assert out[-1].bin == A  # the last revolution's bin comes last
    assert (scored[B][0].first, scored[A][0].first) == (40, 45)
    interleaved = pipeline.process(noise(4, 1.0, 5), speed_rpm=np.r_[SLOW, FAST, SLOW, FAST])
    assert [(s.bin, s.index.tolist()) for s in interleaved if s.index is not None] == [
        (A, [50, 52]),
        (B, [51, 53]),
    ]


def test_one_baseline_for_both_speeds_would_miss_the_fault_at_low_speed() -> None:
    """Why bins: learned over both operating states, A's level-3 revolutions pass."""
    single = AssetPipeline("gb", replace(CONFIG, operating_bins=None), HOST)
    single.process(np.r_[noise(LEARN // 2, 1.0, 1), noise(LEARN // 2, 3.0, 2)])
    (scored,) = single.process(noise(5, 3.0, 4), speed_rpm=speeds(5, SLOW))
    assert scored.bin is None and scored.results.cdd.sum() < 5


def test_a_bin_not_learned_reports_learning_not_another_bins_score() -> None:
    pipeline = AssetPipeline("gb", CONFIG, HOST)
    pipeline.process(noise(LEARN, 1.0, 1), speed_rpm=speeds(LEARN, SLOW))  # A learns, fits
    slot = pipeline.slots[0]
    assert slot.detector.phase is Phase.MONITORING and pipeline.stale_latest() == frozenset()
    huge = pipeline.process(noise(LEARN // 4, 30.0, 2), speed_rpm=speeds(LEARN // 4, FAST))
    assert huge == []  # B learns on them: nothing scored, A's threshold never applied
    assert slot.detector.phase is Phase.LEARNING
    assert slot.learning_progress == 0.25 and slot.learned == LEARN // 4
    assert pipeline.stale_latest() == frozenset({"rms"})
    assert isinstance(slot, BinnedSlot)
    assert slot.baselines.progress() == {A: 1.0, B: 0.25}
    back = pipeline.process(noise(2, 1.0, 3), speed_rpm=speeds(2, SLOW))
    assert [s.bin for s in back] == [A] and back[0].results.phase is Phase.MONITORING
    assert slot.detector.phase is Phase.MONITORING and slot.learning_progress == 1.0


def test_revolutions_without_a_speed_are_unknown_never_learned_nor_scored() -> None:
    pipeline = learned_pipeline()
    slot = pipeline.slots[0]
    assert isinstance(slot, BinnedSlot)
    before = slot.baselines.save_state()
    rpm = np.r_[speeds(2, SLOW), np.nan, np.nan]
    out = pipeline.process(noise(4, 50.0, 5), speed_rpm=rpm)
    assert [(s.bin, len(s.results)) for s in out] == [(A, 2)]
    assert slot.baselines.last_routed == {UNKNOWN_BIN: 2, A: 2}
    assert slot.baselines.active_bin == UNKNOWN_BIN and slot.detector.phase is Phase.LEARNING
    assert slot.learning_progress == 0.0 and pipeline.stale_latest() == frozenset({"rms"})
    assert pipeline.process(noise(3, 50.0, 6)) == []  # no speed at all: every row unknown
    assert slot.baselines.save_state()["bins"][B] == before["bins"][B]  # B saw none of them


def test_sensor_faulty_revolutions_keep_their_speeds_aligned() -> None:
    """The screen takes rows out; the remaining rows keep their own speed, not a neighbour's."""
    config = replace(CONFIG, sensor_faults=parse_pipeline({}, "w").sensor_faults)
    pipeline = AssetPipeline("gb", config, HOST)
    rng = np.random.default_rng(7)
    block = rng.standard_normal((2 * LEARN + 1, SPR))
    block[0] = 0.0  # a flat line: screened out
    rpm = np.r_[SLOW, speeds(LEARN, SLOW), speeds(LEARN, FAST)]
    pipeline.process(block, speed_rpm=rpm)
    slot = pipeline.slots[0]
    assert isinstance(slot, BinnedSlot)
    assert slot.baselines.last_routed == {A: LEARN, B: LEARN}


# -- persistence ----------------------------------------------------------------------------


def test_per_bin_states_round_trip_through_the_state_record() -> None:
    pipeline = learned_pipeline()
    pipeline.process(noise(LEARN // 2, 2.0, 8), speed_rpm=speeds(LEARN // 2, 1e4))  # B, part
    identities = identify_pipeline(pipeline, HOST.registrations())
    assert identities[0].params["operating_bins"] == {"speed_rpm": [1000.0]}
    record = capture(pipeline, identities, latest={}, samples_per_rev=SPR, last_timestamp=None)
    stored = AssetState.from_json("gb", record.to_json())
    restored = AssetPipeline("gb", CONFIG, HOST)
    restored.restore_state(stored.pipeline_state())
    block, rpm = noise(6, 2.0, 9), np.r_[speeds(3, SLOW), speeds(3, FAST)]
    want, got = pipeline.process(block, speed_rpm=rpm), restored.process(block, speed_rpm=rpm)
    assert [(s.bin, s.results.score.tolist(), s.results.cdd.tolist()) for s in got] == [
        (s.bin, s.results.score.tolist(), s.results.cdd.tolist()) for s in want
    ]
    assert restored.slots[0].detector.save_state() == pipeline.slots[0].detector.save_state()


def test_other_edges_or_no_bins_are_refused_not_reinterpreted() -> None:
    binned = learned_pipeline().save_state()
    other = AssetPipeline("gb", replace(CONFIG, operating_bins=OperatingBins((900.0,))), HOST)
    with pytest.raises(StateError, match="learned for operating bins"):
        other.restore_state(binned)
    plain = AssetPipeline("gb", replace(CONFIG, operating_bins=None), HOST)
    with pytest.raises(StateError, match="operating_bins"):
        plain.restore_state(binned)
    with pytest.raises(StateError, match="without operating bins"):
        AssetPipeline("gb", CONFIG, HOST).restore_state(plain.save_state())
    fingerprints = {
        identify_pipeline(p, HOST.registrations())[0].fingerprint for p in (other, plain)
    } | {identify_pipeline(learned_pipeline(), HOST.registrations())[0].fingerprint}
    assert len(fingerprints) == 3  # the edges are part of what a baseline is bound to


def test_without_bins_speeds_and_loads_change_nothing() -> None:
    config = replace(CONFIG, operating_bins=None)
    assert parse_pipeline({"detectors": ["rms"]}, "w").operating_bins is None
    plain, fed = AssetPipeline("gb", config, HOST), AssetPipeline("gb", config, HOST)
    assert not plain.binned and plain.bin_labels() == {}
    block = noise(LEARN + 5, 1.0, 10)
    rpm, load = np.linspace(100, 3000, LEARN + 5), np.full(LEARN + 5, np.nan)
    want, got = plain.process(block), fed.process(block, speed_rpm=rpm, load=load)
    assert [(s.bin, s.index, s.results.score.tolist()) for s in got] == [
        (s.bin, s.index, s.results.score.tolist()) for s in want
    ]
    assert fed.save_state() == plain.save_state()
    assert "operating_bins" not in json.dumps(plain.save_state())
    assert "operating_bins" not in identify_pipeline(plain, HOST.registrations())[0].params


def test_replay_bins_by_the_framing_speed_as_an_agent_sends_it(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", noise(2 * LEARN, 1.0, 11).ravel())
    framing = Framing(samples_per_rev=SPR, fs=SPR * SLOW / 60.0, rpm=SLOW)  # one row per 64
    rows = list(
        replay(
            [tmp_path / "a.npy"],
            framing=framing,
            pipeline=CONFIG,
            host=HOST,
            summary=ReplaySummary(),
        )
    )
    assert rows and {r.bin for r in rows} == {A}
    unbinned = replace(CONFIG, operating_bins=None)
    plain = list(
        replay(
            [tmp_path / "a.npy"],
            framing=framing,
            pipeline=unbinned,
            host=HOST,
            summary=ReplaySummary(),
        )
    )
    assert {r.bin for r in plain} == {None}


# -- the server: ingest, metrics, restart ---------------------------------------------------


def frames(rows: np.ndarray, first: int, rpm: float | None) -> list[ValidFrame]:
    return [
        ValidFrame("gb", first + i, 1.7e9 + first + i, rpm, row)
        for i, row in enumerate(rows.astype(np.float32).astype(np.float64))
    ]


def sample(metrics: ServerMetrics, name: str, **labels: str) -> float | None:
    return metrics.registry.get_sample_value(name, {"asset": "gb", "detector": "rms", **labels})


def test_ingest_shows_the_bin_of_the_last_revolution_and_restores_every_bin(
    tmp_path: Path,
) -> None:
    config = ServerConfig(default_pipeline=CONFIG)
    metrics = ServerMetrics(CollectorRegistry(), version="test")
    with SqliteStateStore(tmp_path / "state.sqlite") as store:
        ingest = Ingest(config, store, metrics, HOST)
        ingest.open_assets(["gb"])
        for label in (A, B, UNKNOWN_BIN):  # every bin's series from the start
            assert sample(metrics, "gearwatch_operating_bin_revolutions_total", bin=label) == 0
        ingest.apply("gb", frames(noise(LEARN, 1.0, 1), 0, SLOW))
        ingest.apply("gb", frames(noise(3, 5.0, 2), LEARN, SLOW))  # A flags them
        assert sample(metrics, "gearwatch_cdd") == 1
        assert sample(metrics, "gearwatch_operating_bin_active", bin=A) == 1
        ingest.apply("gb", frames(noise(5, 3.0, 3), LEARN + 3, FAST))  # B learns
        assert sample(metrics, "gearwatch_operating_bin_active", bin=A) == 0
        assert sample(metrics, "gearwatch_operating_bin_active", bin=B) == 1
        assert sample(metrics, "gearwatch_cdd") == 0  # learning: not A's decision
        assert sample(metrics, "gearwatch_threshold") is None
        assert sample(metrics, "gearwatch_learning_progress_ratio") == 5 / LEARN
        assert sample(metrics, "gearwatch_operating_bin_learning_progress_ratio", bin=A) == 1
        assert sample(metrics, "gearwatch_revolutions_flagged_total") == 3
        (status,) = ingest.status()
        assert status.detectors[0].phase == "learning" and status.detectors[0].cdd == 0
        assert np.isnan(status.detectors[0].threshold)
        ingest.apply("gb", frames(noise(2, 1.0, 4), LEARN + 8, None))  # no speed: unknown
        assert sample(metrics, "gearwatch_operating_bin_revolutions_total", bin=UNKNOWN_BIN) == 2
        assert sample(metrics, "gearwatch_operating_bin_revolutions_total", bin=A) == LEARN + 3
        ingest.apply("gb", frames(noise(1, 1.0, 5), LEARN + 10, SLOW))  # back in A
        threshold = sample(metrics, "gearwatch_threshold")
        assert threshold is not None and sample(metrics, "gearwatch_cdd") == 0
        again = ServerMetrics(CollectorRegistry(), version="test")
        Ingest(config, store, again, HOST).open_assets(["gb"])  # a restart
    assert sample(again, "gearwatch_threshold") == threshold
    assert sample(again, "gearwatch_operating_bin_active", bin=A) == 1
    assert sample(again, "gearwatch_operating_bin_learning_progress_ratio", bin=B) == 5 / LEARN


# -- end to end, over real gRPC --------------------------------------------------------------


def wire_frame(sequence: int, row: np.ndarray, rpm: float) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset="gb",
        sequence=sequence,
        samples_per_rev=row.shape[0],
        timestamp_unix_nano=1_700_000_000_000_000_000 + sequence,
        speed_rpm=rpm,
        samples=np.asarray(row, dtype="<f4").tobytes(),
    )


@pytest.mark.integration
def test_frames_in_two_speed_bins_over_grpc_show_their_bins(tmp_path: Path) -> None:
    path = tmp_path / "server.yaml"
    pipeline = {
        "learn_revolutions": LEARN,
        "detectors": ["rms"],
        "sensor_faults": False,
        "operating_bins": {"speed_rpm": [1000]},
    }
    path.write_text(
        json.dumps(
            {
                "grpc": {"listen": "127.0.0.1:0"},
                "metrics": {"listen": "127.0.0.1:0"},
                "state": {"path": str(tmp_path / "state.sqlite")},
                "assets": {"gb": pipeline},
                "unknown_assets": "refuse",
            }
        )
    )
    config = load_server_config(path, {})
    rows = np.r_[noise(LEARN, 1.0, 1), noise(LEARN, 3.0, 2), noise(4, 3.0, 3), noise(2, 3.0, 4)]
    rpm = [SLOW] * LEARN + [FAST] * LEARN + [SLOW] * 4 + [FAST] * 2
    sent = [wire_frame(i, row, r) for i, (row, r) in enumerate(zip(rows, rpm, strict=True))]
    with ServerApp(config, registry=CollectorRegistry(), host=HOST) as app:
        stream = RawStream(f"127.0.0.1:{app.grpc_port}")
        try:
            stream.hello("gb")
            assert not stream.batch(*sent[: 2 * LEARN + 4]).rejections
            low = scrape(app)
            assert not stream.batch(*sent[2 * LEARN + 4 :]).rejections
        finally:
            stream.close()
        high = scrape(app)

    def get(m: dict[tuple[str, tuple[tuple[str, str], ...]], float], name: str, **kw: str) -> float:
        return m[(name, tuple(sorted({"asset": "gb", "detector": "rms", **kw}.items())))]

    assert get(low, "gearwatch_operating_bin_active", bin=A) == 1
    assert get(low, "gearwatch_cdd") == 1  # amplitude 3 at 500 rpm: A's threshold flags it
    assert get(high, "gearwatch_operating_bin_active", bin=B) == 1
    assert get(high, "gearwatch_operating_bin_active", bin=A) == 0
    assert get(high, "gearwatch_cdd") == 0  # the same amplitude at 1500 rpm is B's normal
    assert get(high, "gearwatch_threshold") > 3 > get(low, "gearwatch_threshold")
    assert get(high, "gearwatch_revolutions_flagged_total") == 4
    assert get(high, "gearwatch_operating_bin_revolutions_total", bin=A) == LEARN + 4
    assert get(high, "gearwatch_operating_bin_revolutions_total", bin=B) == LEARN + 2
    assert get(high, "gearwatch_operating_bin_revolutions_total", bin=UNKNOWN_BIN) == 0


def test_a_binned_detector_gives_its_active_bins_evidence_naming_the_bin() -> None:
    config = replace(
        CONFIG,
        detectors=(DetectorSpec("fm4", "fm4", {"window": 4, "hop": 4}),),
    )
    pipeline = AssetPipeline("gb", config, HOST)
    holder = pipeline.slots[0].detector
    assert holder.evidence() is None  # no revolution yet: no bin, no evidence
    pipeline.process(noise(LEARN + 8, 1.0, 3), speed_rpm=speeds(LEARN + 8, FAST))
    evidence = holder.evidence()
    assert evidence is not None and evidence["operating_bin"] == B
    active = holder.active_slot
    assert active is not None
    inner = active.detector.evidence()
    assert inner is not None
    assert np.array_equal(np.asarray(evidence["tsa"]), np.asarray(inner["tsa"]))

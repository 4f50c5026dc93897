"""``optimal_filter_residual``: the optimal filter on the revolution minus its TSA's regular signal.

The synthetic gear (`_revolutions`): 1,200 samples a revolution (the paper's),
a 20-tooth gear's mesh harmonics 1–3 at amplitudes 5, 2.5 and 1, shaft orders
1–2 at 0.8 and 0.3, white noise σ = 0.3. Measured over seeds 0–7 (learning 200
revolutions, default window 16 and hop 16):

* the residual detector's innovation variance σᵥ² is 1.007–1.011 σ² (the
  regular signal's own noise, σ²/16 on the 16 % of orders it keeps); the
  optimal filter's is 4.36–4.39 σ²: three quarters of it is mesh;
* the same noise without the mesh leaves the residual detector's σ_r²
  unchanged (to 3e-15: the mesh is removed exactly) and divides the optimal
  filter's by 2.95–2.98;
* a decaying burst on tooth 8 (peak 4.8, +49 % of a revolution's noise
  energy, so σ_r² ×1.40–1.46) is flagged by the residual detector on 393 of
  400 revolutions (50 of 50 for seven seeds; 43 for seed 6, whose learning
  maximum put S_d at 1.38× the healthy mean) and by the optimal filter on 57
  (0 for six seeds, 40 and 17 for seeds 5 and 7); neither flags a healthy
  monitoring revolution.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from gearwatch.plugins import Detector, StateError, builtin
from gearwatch.plugins.gear import SynchronousAverager, regular_signal
from gearwatch.plugins.gear_detectors import (
    OptimalFilterResidualDetector,
    SynchronousResidualStream,
)
from gearwatch.plugins.optimal_filter import OptimalFilterDetector
from gearwatch.plugins.testing import CHECKS, check_detector, check_kind
from gearwatch.server.plugin_host import PluginHost

P, TEETH, SIGMA = 1200, 20, 0.3
LEARN, MONITOR = 200, 50
SEEDS = range(8)
BURST = 6.0
"""Amplitude of the tooth burst: peak 4.8 after its decay, +49 % of the noise energy."""


def _revolutions(
    count: int, *, seed: int, start: int = 0, mesh: bool = True, burst: float = 0.0
) -> NDArray[np.float64]:
    """Revolutions ``start .. start + count − 1`` of the synthetic gear (module docstring).

    The noise depends only on ``seed``, so ``mesh=False`` gives the same noise
    without the deterministic part. ``burst`` adds a decaying ringing on tooth
    8 (samples 420–449) of every revolution: a localised tooth fault.
    """
    rng = np.random.default_rng(seed)
    theta = np.arange(P) / P
    pattern = np.zeros(P)
    if mesh:
        for m, amplitude in ((1, 5.0), (2, 2.5), (3, 1.0)):
            pattern += amplitude * np.cos(2 * np.pi * m * TEETH * theta + 0.4 * m)
        pattern += 0.8 * np.cos(2 * np.pi * theta + 0.1) + 0.3 * np.cos(4 * np.pi * theta)
    block = pattern + SIGMA * rng.standard_normal((count, P))
    if burst:
        k = np.arange(30)
        block[:, 7 * 60 : 7 * 60 + 30] += burst * np.exp(-k / 6.0) * np.sin(2 * np.pi * k / 5.0)
    return block


def _learned(detector: Detector, learning: NDArray[np.float64]) -> Any:
    detector.learn(learning)
    detector.finish_learning()
    return detector


def _drive(
    detector: Detector,
    data: NDArray[np.float64],
    *,
    learn: int,
    step: int,
    start: int = 0,
    stop: int | None = None,
) -> NDArray[np.float64]:
    """Feed ``data[start:stop]`` in blocks of ``step``, learning the first ``learn`` revolutions.

    Returns every score given back: the learning scores when learning
    finishes, then the monitoring ones.
    """
    end = data.shape[0] if stop is None else stop
    scores = []
    i = start
    while i < end:
        j = min(i + step, end, learn) if i < learn else min(i + step, end)
        if i < learn:
            detector.learn(data[i:j])
            if j == learn:
                scores.append(detector.finish_learning().score)
        else:
            scores.append(detector.score(data[i:j]).score)
        i = j
    return np.concatenate(scores) if scores else np.zeros(0)


# -- (a) the mesh is out of the residual ---------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_mesh_dominates_the_optimal_filter_but_not_the_residual(seed: int) -> None:
    learning, twin = (_revolutions(LEARN, seed=seed, mesh=m) for m in (True, False))
    probe, probe_twin = (
        _revolutions(MONITOR, seed=seed + 100, start=LEARN, mesh=m) for m in (True, False)
    )
    optimal = [_learned(OptimalFilterDetector(), x) for x in (learning, twin)]
    residual = [_learned(OptimalFilterResidualDetector(teeth=TEETH), x) for x in (learning, twin)]
    # learned innovation variance: the noise's within 3 % (measured +0.7..+1.1 %)
    assert residual[0].model_.sigma_v2 == pytest.approx(SIGMA**2, rel=0.03)
    # the optimal filter's is mostly mesh (measured 4.4 σ²), its twin's the noise
    assert optimal[0].model_.sigma_v2 > 3.0 * SIGMA**2
    assert optimal[1].model_.sigma_v2 == pytest.approx(SIGMA**2, rel=0.03)
    # σ_r² with and without the mesh: the residual's is the noise's alone
    probes = (probe, probe_twin)
    of_with, of_without = (d.score(x).score.mean() for d, x in zip(optimal, probes, strict=True))
    res_with, res_without = (d.score(x).score.mean() for d, x in zip(residual, probes, strict=True))
    assert of_with > 2.0 * of_without  # measured 2.95–2.98
    assert res_with == pytest.approx(res_without, rel=1e-9)  # measured equal to 3e-15


def test_without_teeth_the_mesh_stays_in_the_residual() -> None:
    for seed in SEEDS[:3]:
        detector = _learned(OptimalFilterResidualDetector(), _revolutions(LEARN, seed=seed))
        assert detector.model_.sigma_v2 > 3.0 * SIGMA**2  # measured 4.36–4.39 σ², as optimal_filter


# -- (b) a localised tooth fault raises C_dd -----------------------------------------


@pytest.fixture(scope="module")
def flags() -> dict[int, dict[str, tuple[int, int]]]:
    """Per seed and detector: (healthy, faulty) flagged of `MONITOR` revolutions each."""
    out: dict[int, dict[str, tuple[int, int]]] = {}
    for seed in SEEDS:
        learning = _revolutions(LEARN, seed=seed)
        healthy = _revolutions(MONITOR, seed=seed + 100, start=LEARN)
        faulty = _revolutions(MONITOR, seed=seed + 200, start=LEARN + MONITOR, burst=BURST)
        detectors = {
            "optimal_filter": OptimalFilterDetector(),
            "optimal_filter_residual": OptimalFilterResidualDetector(teeth=TEETH),
        }
        out[seed] = {}
        for name, detector in detectors.items():
            _learned(detector, learning)
            counts = (int(detector.score(x).cdd.sum()) for x in (healthy, faulty))
            out[seed][name] = (next(counts), next(counts))
    return out


def test_a_tooth_burst_raises_cdd_for_every_seed(
    flags: dict[int, dict[str, tuple[int, int]]],
) -> None:
    for seed, by_detector in flags.items():
        healthy, faulty = by_detector["optimal_filter_residual"]
        assert healthy <= 1, (seed, by_detector)  # measured 0
        assert faulty >= 38, (seed, by_detector)  # measured 43–50
    total = sum(f["optimal_filter_residual"][1] for f in flags.values())
    assert total >= 370, flags  # measured 393 of 400


def test_the_residual_sees_the_burst_the_mesh_hides_from_the_optimal_filter(
    flags: dict[int, dict[str, tuple[int, int]]],
) -> None:
    optimal = sum(f["optimal_filter"][1] for f in flags.values())
    residual = sum(f["optimal_filter_residual"][1] for f in flags.values())
    assert optimal <= residual // 4, flags  # measured 57 against 393


# -- (c) the conformance kit and the registration --------------------------------------

# The kit's gear meshes at order 16 and learns 40 revolutions of 256 samples.
FACTORIES: dict[str, Callable[[], Detector]] = {
    "teeth": lambda: OptimalFilterResidualDetector(teeth=16, window=4, hop=2),
    "no_teeth": lambda: OptimalFilterResidualDetector(window=4, hop=3),
    "defaults": OptimalFilterResidualDetector,
    "relative_hop1": lambda: OptimalFilterResidualDetector(
        teeth=16, window=5, hop=1, relative=True
    ),
    "ar4_fixed_fm": lambda: OptimalFilterResidualDetector(teeth=16, order=4, fm=1.21, window=8),
}


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_conforms(name: str, check: Callable[..., None]) -> None:
    check(FACTORIES[name])


def test_registered_as_optimal_filter_residual() -> None:
    found: dict[str, Callable[..., Detector]] = {}
    builtin.gearwatch_register_detectors(register=lambda name, f, **_: found.setdefault(name, f))
    assert found["optimal_filter_residual"] is OptimalFilterResidualDetector
    check_kind(found["optimal_filter_residual"], "optimal_filter_residual")
    created = PluginHost(autoload=False).create("optimal_filter_residual", {"teeth": TEETH})
    assert created.kind == "optimal_filter_residual"
    check_detector(lambda: created.__class__(teeth=16, window=4, hop=2))


# -- (d) save / restore ------------------------------------------------------------------


@pytest.mark.parametrize("cut", [3, 8, 31, 40, 47])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_restored_detector_continues_with_identical_scores(cut: int, seed: int) -> None:
    """Cut while pending (3), at the window (8), learning (31), at its end (40), monitoring (47)."""

    def make() -> OptimalFilterResidualDetector:
        return OptimalFilterResidualDetector(teeth=TEETH, window=8, hop=4, relative=seed == 2)

    data = _revolutions(64, seed=seed)
    original = make()
    before = _drive(original, data, learn=40, step=5, stop=cut)
    state = json.loads(json.dumps(original.save_state(), allow_nan=False))
    restored = make()
    restored.restore_state(state)
    after = _drive(original, data, learn=40, step=5, start=cut)
    np.testing.assert_array_equal(_drive(restored, data, learn=40, step=5, start=cut), after)
    uninterrupted = _drive(make(), data, learn=40, step=5)
    np.testing.assert_array_equal(np.concatenate([before, after]), uninterrupted)


@pytest.mark.parametrize(
    ("change", "key"),
    [({"teeth": 24}, "teeth"), ({"window": 16}, "window"), ({"hop": 8}, "hop")],
)
def test_a_state_learned_with_other_parameters_is_refused(change: dict[str, int], key: str) -> None:
    detector = _learned(
        OptimalFilterResidualDetector(teeth=TEETH, window=8, hop=4), _revolutions(20, seed=0)
    )
    state = detector.save_state()
    params: dict[str, Any] = {"teeth": TEETH, "window": 8, "hop": 4, **change}
    with pytest.raises(StateError, match=key):
        OptimalFilterResidualDetector(**params).restore_state(state)


def test_a_tampered_stream_state_is_refused() -> None:
    detector = OptimalFilterResidualDetector(teeth=TEETH, window=8)
    _learned(detector, _revolutions(9, seed=0))
    state = json.loads(json.dumps(detector.save_state()))
    state["model"]["stream"]["regular"] = None
    with pytest.raises(StateError, match="regular signal"):
        OptimalFilterResidualDetector(teeth=TEETH, window=8).restore_state(state)


# -- (e) block splitting ------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_block_splitting_changes_nothing(seed: int) -> None:
    def make() -> OptimalFilterResidualDetector:
        return OptimalFilterResidualDetector(teeth=TEETH, window=6, hop=4, relative=seed % 2 == 1)

    data = _revolutions(60, seed=seed)
    whole = _drive(make(), data, learn=30, step=60)
    # bit-identical here; the tolerance leaves room for an FFT that vectorises
    # across the rows of a batch of refreshes differently from a single row
    for step in (1, 7):
        np.testing.assert_allclose(
            _drive(make(), data, learn=30, step=step), whole, rtol=1e-12, atol=0.0
        )
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(1, 60), size=9, replace=False))
    ragged = make()
    scores = [
        _drive(ragged, data, learn=30, step=60, start=a, stop=b)
        for a, b in zip([0, *cuts], [*cuts, 60], strict=True)
    ]
    np.testing.assert_allclose(np.concatenate(scores), whole, rtol=1e-12, atol=0.0)


# -- the schedule and the pending revolutions ---------------------------------------------


@pytest.mark.parametrize(("window", "hop"), [(1, 1), (4, 1), (4, 3), (5, 5)])
def test_each_revolution_loses_the_regular_signal_of_the_tsa_at_its_last_refresh(
    window: int, hop: int
) -> None:
    data = np.random.default_rng(window * 10 + hop).standard_normal((23, 128))
    stream = SynchronousResidualStream(window=window, hop=hop, teeth=12, shaft_harmonics=3)
    got = [stream.update(data[a:b]) for a, b in ((0, 2), (2, 3), (3, 11), (11, 23))]
    residual = np.concatenate([r for r, _ in got])
    assert sum(start for _, start in got) == window - 1
    tsa = SynchronousAverager(window=window, samples_per_rev=128).update(data)
    expected = []
    for count in range(window, 24):  # 1-based revolution count
        refreshed = count - (count - window) % hop
        regular = regular_signal(tsa[refreshed - 1], teeth=12, shaft_harmonics=3)
        expected.append(data[count - 1] - regular)
    np.testing.assert_allclose(residual, np.array(expected), rtol=0, atol=1e-12)


def test_the_first_window_minus_one_learning_revolutions_are_pending() -> None:
    detector = OptimalFilterResidualDetector(teeth=TEETH, window=8)
    detector.learn(_revolutions(7, seed=0))
    with pytest.raises(ValueError, match="at least window=8"):
        detector.finish_learning()
    detector = OptimalFilterResidualDetector(teeth=TEETH, window=8)
    detector.learn(_revolutions(30, seed=0))
    learned = detector.finish_learning()
    assert np.isnan(learned.score[:7]).all() and np.isfinite(learned.score[7:]).all()
    assert np.isnan(learned.extras["residual_variance"][:7]).all()


def test_relative_score_ignores_a_gain_change_once_the_tsa_has_caught_up() -> None:
    learning = _revolutions(LEARN, seed=4)
    later = _revolutions(48, seed=5, start=LEARN)
    ratios = {}
    for relative in (False, True):
        plain = _learned(OptimalFilterResidualDetector(teeth=TEETH, relative=relative), learning)
        gained = _learned(OptimalFilterResidualDetector(teeth=TEETH, relative=relative), learning)
        # after the gain step the regular signal of the old gain is subtracted
        # until the refresh at count 224 (window 16, hop 16): compare after it
        ratios[relative] = (
            gained.score(1.3 * later).score[-16:].mean() / plain.score(later).score[-16:].mean()
        )
    assert ratios[False] == pytest.approx(1.69, rel=0.02)
    assert ratios[True] == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"order": 0}, "order"),
        ({"measurement_noise": -1.0}, "measurement_noise"),
        ({"relative": "yes"}, "relative"),
        ({"teeth": 1}, "teeth"),
        ({"teeth": 8}, "shaft_harmonics"),
        ({"window": 0}, "window"),
        ({"hop": 0}, "hop"),
        ({"sidebands": -1}, "sidebands"),
    ],
)
def test_bad_parameters_are_refused_naming_the_detector(
    params: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=f"optimal_filter_residual: .*{message}"):
        OptimalFilterResidualDetector(**params)

"""The frame fuzz target in CI: seeds, a bounded mutation run, and atheris when it is installed.

``GEARWATCH_FUZZ_SECONDS`` lengthens the bounded run (10 s by default) and
``GEARWATCH_FUZZ_SEED`` changes its inputs; `tests/fuzz/fuzz_frames.py` says how to
run the coverage-guided fuzzer for hours.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fuzz.fuzz_frames import fuzz_one_input, mutate, run_bounded, seeds

TARGET = Path(__file__).with_name("fuzz_frames.py")


def test_every_seed_goes_through_without_a_crash() -> None:
    for data in seeds():
        fuzz_one_input(data)


def test_mutations_change_inputs_and_keep_them_bytes() -> None:
    import random

    rng, pool = random.Random(1), seeds()
    mutated = {mutate(pool[1], rng, pool) for _ in range(200)}
    assert len(mutated) > 150 and all(isinstance(m, bytes) for m in mutated)


def test_bounded_fuzz_run_finds_no_crash() -> None:
    seconds = float(os.environ.get("GEARWATCH_FUZZ_SECONDS", "10"))
    seed = int(os.environ.get("GEARWATCH_FUZZ_SEED", "0"))
    # at least 5000 inputs whatever the machine's speed, so what is reached does not
    # depend on time; the seconds only add more
    stats = run_bounded(seconds, seed=seed, min_inputs=5000)
    assert stats["inputs"] >= 5000
    # the run reached every layer: garbage, Hellos both ways, frames both ways
    assert stats["decode_error"] and stats["hello"] and stats["hello_refused"]
    assert stats["valid"]
    reasons = {k for k in stats if k.startswith("rejected:")}
    assert len(reasons) >= 5, stats


def test_atheris_runs_the_target_when_installed(tmp_path: Path) -> None:
    pytest.importorskip("atheris")
    corpus = tmp_path / "corpus"
    written = subprocess.run(
        [sys.executable, str(TARGET), "--write-seeds", str(corpus)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert written.returncode == 0, written.stderr
    fuzzed = subprocess.run(
        [sys.executable, str(TARGET), str(corpus), "-runs=3000", "-seed=1"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert fuzzed.returncode == 0, fuzzed.stderr[-3000:]
    assert "Done 3000 runs" in fuzzed.stderr

"""Property-based tests: concurrent first batches of a new asset fix exactly one length (#13.5).

For any set of 2 to 5 first batches of a new asset, of differing (or equal)
revolution lengths and sizes, sent at the same moment from threads into the
real `Ingest` (real SQLite store, real detectors):

* exactly one length wins: every batch applied has it, and it is the length
  the store holds for the asset, after a restart too;
* every batch of another length is refused whole (`LengthConflictError`),
  each of its frames rejected ``wrong_length`` with its own sequence, and none
  of it reaches the pipeline: the asset's revolutions are those of the winning
  length's batches only.
"""

from __future__ import annotations

import os
import tempfile
import threading
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry

from gearwatch.server.config import ServerConfig
from gearwatch.server.frames import RejectReason, ValidFrame
from gearwatch.server.grpc_errors import LengthConflictError
from gearwatch.server.ingest import Ingest
from gearwatch.server.metrics import ServerMetrics
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginHost
from gearwatch.server.store import SqliteStateStore

PROPERTIES = settings(
    max_examples=int(os.environ.get("GEARWATCH_PROPERTY_EXAMPLES", "60")),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

HOST = PluginHost(autoload=False)
PIPELINE = PipelineConfig(detectors=(DetectorSpec("kurtosis", "kurtosis"),), learn_revolutions=50)
CONFIG = ServerConfig(default_pipeline=PIPELINE)


def _frames(first: int, count: int, length: int, seed: int) -> list[ValidFrame]:
    rng = np.random.default_rng([seed, first, length])
    rows = rng.standard_normal((count, length)).astype(np.float32).astype(np.float64)
    return [ValidFrame("gb", first + i, 1.7e9 + first + i, None, r) for i, r in enumerate(rows)]


def _ingest(store: SqliteStateStore) -> Ingest:
    return Ingest(CONFIG, store, ServerMetrics(CollectorRegistry(), version="test"), HOST)


@PROPERTIES
@given(
    batches=st.lists(
        st.tuples(st.sampled_from([8, 64, 96, 257, 1024]), st.integers(1, 6)),
        min_size=2,
        max_size=5,
    ),
    seed=st.integers(0, 2**16),
)
def test_concurrent_first_batches_fix_exactly_one_length(
    batches: list[tuple[int, int]], seed: int
) -> None:
    # Each batch has its own range of sequence numbers: none is a resend of another.
    sent = [_frames(100 * i, count, length, seed) for i, (length, count) in enumerate(batches)]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "state.sqlite"
        results: list[object] = [None] * len(sent)
        with SqliteStateStore(path, exclusive=True) as store:
            ingest = _ingest(store)
            try:
                assert ingest.open_assets(["gb"]) == {"gb": None}
                go = threading.Barrier(len(sent))

                def run(i: int) -> None:
                    go.wait(10)
                    try:
                        results[i] = ingest.apply("gb", sent[i])
                    except LengthConflictError as exc:
                        results[i] = exc

                threads = [threading.Thread(target=run, args=(i,)) for i in range(len(sent))]
                for thread in threads:
                    thread.start()
                for thread in threads:
                    thread.join(60)
                winner = ingest.samples_per_rev("gb")
            finally:
                ingest.close()
        applied = [i for i, r in enumerate(results) if isinstance(r, int)]
        assert applied, results
        assert {batches[i][0] for i in applied} == {winner}
        applied_frames = 0
        for i, result in enumerate(results):
            length = batches[i][0]
            if isinstance(result, LengthConflictError):
                assert length != winner
                assert [(r.sequence, r.reason) for r in result.rejections] == [
                    (f.sequence, RejectReason.WRONG_LENGTH) for f in sent[i]
                ]
            else:
                assert length == winner, (length, winner)
                # a batch applied after a later-numbered one of its length skips what is committed
                applied_frames += len(sent[i])
        with SqliteStateStore(path, exclusive=True) as store:  # a restart keeps the length
            record = store.load("gb")
            assert record is not None and record.state is not None
            assert record.state.samples_per_rev == winner
            assert record.last_sequence == max(sent[i][-1].sequence for i in applied)
            reopened = _ingest(store)
            try:
                assert reopened.samples_per_rev("gb") == winner
                last = max(applied, key=lambda i: sent[i][-1].sequence)
                assert len(sent[last]) <= record.revolutions <= applied_frames
            finally:
                reopened.close()

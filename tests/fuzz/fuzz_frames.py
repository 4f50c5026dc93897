"""Fuzz target: the wire decoder, the Hello parser and the frame validator on arbitrary bytes.

One input is the bytes of one ``gearwatch.v1.AgentMessage`` as it would arrive
on a stream. Protobuf's own ``DecodeError`` is the expected answer to garbage;
past that, a Hello must parse or raise `ProtocolError`, and every frame of a
batch must come out of `StreamValidator` as a `ValidFrame` that holds exactly
its samples or as a `Rejection` with a `RejectReason`. Anything else (another
exception, a wrong invariant) is a crash.

Run it
------
With atheris (coverage-guided, libFuzzer flags pass through)::

    pip install atheris
    python tests/fuzz/fuzz_frames.py --write-seeds /tmp/frames-corpus
    python tests/fuzz/fuzz_frames.py /tmp/frames-corpus -max_total_time=3600

Without atheris, the built-in mutator (the one CI runs for 10 s through
``tests/fuzz/test_fuzz_frames.py``)::

    python tests/fuzz/fuzz_frames.py --seconds 3600 [--seed N]
    GEARWATCH_FUZZ_SECONDS=600 python -m pytest tests/fuzz -q

A crash prints the input as hex; turn it into a test with
``fuzz_one_input(bytes.fromhex("..."))``.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from gearwatch.server.frames import (
    MAX_SEQUENCE,
    ProtocolError,
    Rejection,
    RejectReason,
    StreamValidator,
    ValidFrame,
    parse_hello,
)
from gearwatch.v1 import ingest_pb2

__all__ = ["fuzz_one_input", "mutate", "run_bounded", "seeds"]

HELLO_ASSETS = ("gb", "gb2", "refused")
NOW_NS = 1_700_000_000 * 10**9


def _frame(asset: str, sequence: int, samples: np.ndarray, **fields: object) -> ingest_pb2.Frame:
    return ingest_pb2.Frame(
        asset=asset,
        sequence=sequence,
        samples_per_rev=samples.shape[0],
        timestamp_unix_nano=NOW_NS + sequence % 1000,
        samples=samples.astype("<f4").tobytes(),
        **fields,
    )


def seeds() -> list[bytes]:
    """Serialized messages of every shape a stream carries, good and bad, to mutate from."""
    rng = np.random.default_rng(0)
    good = rng.standard_normal(16)
    hello = ingest_pb2.Hello(assets=list(HELLO_ASSETS), agent_id="fuzz", protocol_version=1)
    batches = [
        [_frame("gb", i, good, speed_rpm=1000.0) for i in range(3)],
        [_frame("gb2", 6, good), _frame("gb", 0, np.r_[good[:-1], np.nan])],
        [_frame("gb", 1, rng.standard_normal(17)), _frame("stranger", 0, good)],
        [_frame("gb", 2**63, good, speed_rpm=-1.0), _frame("refused", 0, good)],
        [_frame("gb", 3, np.zeros(8), speed_rpm=float("inf"))],
    ]
    messages = [ingest_pb2.AgentMessage(hello=hello)]
    messages += [
        ingest_pb2.AgentMessage(batch=ingest_pb2.FrameBatch(frames=frames)) for frames in batches
    ]
    return [m.SerializeToString() for m in messages] + [b"", b"\x12\x00", b"\x0a\x00"]


def _check_frame(frame: ingest_pb2.Frame, result: ValidFrame | Rejection) -> None:
    """The invariants of one validated frame."""
    if isinstance(result, Rejection):
        assert isinstance(result.reason, RejectReason) and result.message
        result.to_proto().SerializeToString()
        return
    assert isinstance(result, ValidFrame)
    sent = np.frombuffer(frame.samples, dtype="<f4")
    assert result.samples.shape == (frame.samples_per_rev,) == sent.shape
    assert np.array_equal(result.samples, sent.astype(np.float64))
    assert np.isfinite(result.samples).all() and not result.samples.flags.writeable
    assert result.asset in HELLO_ASSETS and 0 <= result.sequence <= MAX_SEQUENCE


def fuzz_one_input(data: bytes, stats: Counter[str] | None = None) -> None:
    """Feed ``data`` through decoding and validation; raises only on a real defect."""
    count = stats if stats is not None else Counter()
    try:
        message = ingest_pb2.AgentMessage.FromString(data)
    except DecodeError:
        count["decode_error"] += 1
        return
    kind = message.WhichOneof("kind")
    if kind == "hello":
        try:
            info = parse_hello(message, "gb")
        except ProtocolError:
            count["hello_refused"] += 1
        else:
            assert info.assets[0] == "gb" and len(set(info.assets)) == len(info.assets)
            count["hello"] += 1
        return
    lengths: dict[str, int | None] = {"gb": None, "gb2": 16}
    validator = StreamValidator(HELLO_ASSETS, {"gb": None, "gb2": 5}, lengths.get)
    validator.begin_batch()
    for frame in message.batch.frames:
        result = validator.check(frame)
        _check_frame(frame, result)
        count["valid" if isinstance(result, ValidFrame) else f"rejected:{result.reason}"] += 1


def mutate(data: bytes, rng: random.Random, pool: list[bytes]) -> bytes:
    """One random edit of ``data``: flip, overwrite, insert, delete, repeat, splice or cut."""
    buf = bytearray(data)
    choice = rng.randrange(7) if buf else 2
    at = rng.randrange(len(buf)) if buf else 0
    if choice == 0:
        buf[at] ^= 1 << rng.randrange(8)
    elif choice == 1:
        buf[at] = rng.choice((0, 1, 0x7F, 0x80, 0xFF, rng.randrange(256)))
    elif choice == 2:
        buf[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    elif choice == 3:
        del buf[at : at + rng.randint(1, 8)]
    elif choice == 4:
        chunk = buf[at : at + rng.randint(1, 32)]
        buf[at:at] = chunk * rng.randint(1, 4)
    elif choice == 5:
        other = rng.choice(pool)
        cut = rng.randrange(len(other) + 1)
        buf = buf[:at] + bytearray(other[cut:])
    else:
        del buf[at:]
    return bytes(buf)


def _inputs(rng: random.Random) -> Iterator[bytes]:
    """An endless stream of inputs: seeds, mutated one to eight times, and raw noise."""
    pool = seeds()
    while True:
        if rng.random() < 0.05:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(64)))
            continue
        data = rng.choice(pool)
        for _ in range(rng.randint(1, 8)):
            data = mutate(data, rng, pool)
        yield data


def run_bounded(seconds: float, *, seed: int = 0, min_inputs: int = 0) -> Counter[str]:
    """Run the target for ``seconds`` (and at least ``min_inputs`` inputs); return the tallies.

    A failing input is re-raised with its bytes in hex, so it can become a test.
    """
    rng = random.Random(seed)
    stats: Counter[str] = Counter()
    deadline = time.monotonic() + seconds
    for n, data in enumerate(_inputs(rng)):
        if n >= min_inputs and time.monotonic() >= deadline:
            break
        try:
            fuzz_one_input(data, stats)
        except Exception as exc:
            raise AssertionError(f"fuzz input {data.hex()} failed: {exc!r}") from exc
        stats["inputs"] += 1
    return stats


def _instrument(atheris: Any) -> None:
    """Coverage feedback from the code under test only (all loaded functions take minutes)."""
    from gearwatch.server import frames

    for function in (
        frames.decode_frame,
        frames._header_problem,
        frames.parse_hello,
        frames.check_asset_id,
        frames.StreamValidator.check,
        frames.StreamValidator.__init__,
        fuzz_one_input,
        _check_frame,
    ):
        atheris.instrument_func(function)


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, help="run the built-in mutator this long")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write-seeds", type=Path, metavar="DIR", help="write the seed corpus")
    args, rest = parser.parse_known_args(argv[1:])
    if args.write_seeds is not None:
        args.write_seeds.mkdir(parents=True, exist_ok=True)
        for i, data in enumerate(seeds()):
            (args.write_seeds / f"seed-{i:02d}").write_bytes(data)
        return 0
    if args.seconds is not None:
        stats = run_bounded(args.seconds, seed=args.seed)
        print(dict(sorted(stats.items())))
        return 0
    import atheris  # only here: the module must import without it

    _instrument(atheris)
    atheris.Setup([argv[0], *rest], fuzz_one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv))

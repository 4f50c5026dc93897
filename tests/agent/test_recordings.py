from __future__ import annotations

import gzip
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
from scipy.io import wavfile

from gearwatch.agent.recordings import (
    SUPPORTED_EXTENSIONS,
    Recording,
    RecordingError,
    load_recording,
)

DATA = Path(__file__).resolve().parents[1] / "data"
SHARED = Path(
    os.environ.get("GEARWATCH_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
)


def _shared(relative: str) -> Path:
    """A path in the shared data sets; skip when absent, except in CI where that is a failure."""
    path = SHARED / relative
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"shared data not found: {path} (CI is set, so this fails, not skips)")
        pytest.skip(f"shared data not found: {path}")
    return path


def _problem(path: Path, **options: Any) -> str:
    with pytest.raises(RecordingError) as caught:
        load_recording(path, **options)
    assert caught.value.path == path
    assert str(caught.value) == f"{path}: {caught.value.problem}"
    return caught.value.problem


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# --- the error and the record -------------------------------------------------------------


def test_recording_error_names_the_file_and_survives_pickling() -> None:
    error = RecordingError("a/b.csv", "row 3, column 1: 'x' is not a number")
    assert str(error) == "a/b.csv: row 3, column 1: 'x' is not a number"
    assert error.path == Path("a/b.csv")
    assert isinstance(error, ValueError)
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.path, copy.problem, str(copy)) == (error.path, error.problem, str(error))


def test_recording_arrays_are_read_only_float64() -> None:
    recording = Recording(Path("x.npy"), np.arange(4.0), 100.0, np.zeros(4))
    assert recording.samples.dtype == np.float64
    with pytest.raises(ValueError, match="read-only"):
        recording.samples[0] = 1.0
    with pytest.raises(ValueError, match="tacho has 3 samples but samples has 4"):
        Recording(Path("x.npy"), np.arange(4.0), None, np.zeros(3))
    with pytest.raises(ValueError, match="fs must be a positive"):
        Recording(Path("x.npy"), np.arange(4.0), 0.0)


# --- file-level errors --------------------------------------------------------------------


def test_missing_file_directory_and_empty_file(tmp_path: Path) -> None:
    assert _problem(tmp_path / "none.csv") == "file not found"
    folder = tmp_path / "dir.npy"
    folder.mkdir()
    assert _problem(folder) == "is a directory, expected a recording file"
    empty = _write(tmp_path / "empty.csv", "")
    assert _problem(empty) == "file is empty (0 bytes), expected samples"


def test_unknown_extension_lists_the_supported_ones(tmp_path: Path) -> None:
    problem = _problem(_write(tmp_path / "x.xlsx", "1"))
    assert problem == "unknown extension '.xlsx'; supported: " + ", ".join(SUPPORTED_EXTENSIONS)
    assert "'.txt.gz'" in _problem(_write(tmp_path / "x.txt.gz", "1"))
    assert "'none'" in _problem(_write(tmp_path / "README", "1"))


def test_option_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.npy"
    np.save(path, np.zeros((10, 2)))
    assert _problem(path, variable="a") == "variable='a' applies only to .mat files"
    assert _problem(path, channel=-1) == "channel must be ≥ 0 (0-based); got -1"
    assert _problem(path, tacho_channel=0) == "tacho_channel 0 is also the vibration channel"
    assert "channel must be an int" in _problem(path, channel=1.0)


# --- .npy ---------------------------------------------------------------------------------


def test_npy_one_and_two_dimensional(tmp_path: Path) -> None:
    path = tmp_path / "x.npy"
    np.save(path, np.arange(5, dtype=np.int16))
    recording = load_recording(path)
    assert recording.samples.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]  # not scaled: not PCM
    assert (recording.fs, recording.tacho, recording.path) == (None, None, path)
    table = np.stack([np.arange(6.0), 10 + np.arange(6.0), 20 + np.arange(6.0)], axis=1)
    np.save(path, table)
    recording = load_recording(path, channel=2, tacho_channel=0)
    np.testing.assert_array_equal(recording.samples, table[:, 2])
    assert recording.tacho is not None
    np.testing.assert_array_equal(recording.tacho, table[:, 0])
    assert _problem(path, channel=3) == "channel 3 is out of range: the file has 3 channels (0–2)"
    assert _problem(path, tacho_channel=5).startswith("tacho_channel 5 is out of range")


def test_npy_cut_short_or_not_npy(tmp_path: Path) -> None:
    path = tmp_path / "x.npy"
    np.save(path, np.arange(1000.0))
    path.write_bytes(path.read_bytes()[:500])
    problem = _problem(path)
    assert problem.startswith("corrupt or cut short .npy file")
    assert "1000 elements" in problem
    path.write_bytes(b"1,2,3\n")
    assert _problem(path) == "not a .npy file: it does not start with the NumPy magic bytes"


@pytest.mark.parametrize(
    ("array", "problem"),
    [
        (np.zeros(0), "no samples: the file holds 0 rows"),
        (np.float64(3.0), "the array holds a single value, expected a signal"),
        (
            np.zeros((4, 3, 2)),
            "the array has shape (4, 3, 2), expected 1-D or 2-D samples × channels",
        ),
        (np.zeros(4, dtype=complex), "the array holds complex values, expected real samples"),
        (np.array(["a", "b"]), "the array holds <U1 data, expected numbers"),
        (np.array([True, False]), "the array holds bool data, expected numbers"),
    ],
)
def test_npy_content_errors(tmp_path: Path, array: np.ndarray, problem: str) -> None:
    path = tmp_path / "x.npy"
    np.save(path, array)
    assert _problem(path) == problem


def test_npy_object_array_is_refused_not_unpickled(tmp_path: Path) -> None:
    path = tmp_path / "x.npy"
    np.save(path, np.array([1.0, "a"], dtype=object), allow_pickle=True)
    assert _problem(path) == (
        "holds Python objects, expected numbers (object arrays are not unpickled)"
    )


def test_nan_and_inf_reject_the_file(tmp_path: Path) -> None:
    path = tmp_path / "x.npy"
    values = np.zeros((100, 2))
    values[[3, 50], 0] = [np.nan, -np.inf]
    values[7, 1] = np.nan
    np.save(path, values)
    problem = _problem(path)
    assert problem == (
        "channel 0 has 2 NaN or Inf sample(s) of 100, the first at index 3; expected finite numbers"
    )
    assert _problem(path, channel=1).startswith("channel 1 has 1 NaN or Inf sample(s)")
    values[:, 0] = 0.0
    np.save(path, values)
    assert _problem(path, tacho_channel=1).startswith("channel 1 has 1 NaN")


# --- text tables --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("comma.csv", "1,10\n2,20\n3,30\n"),
        ("header.csv", "time,acc\n1,10\n2,20\n3,30\n"),
        ("spaces.csv", "t , acc\n 1 , 10\n2, 20\n\n3 ,30\n"),
        ("semicolon.csv", "1;10\n2;20\n3;30\n"),
        ("tab.txt", "t\tacc\n1\t10\n2\t20\n3\t30\n"),
        ("whitespace.txt", "  1   10\n2 20\n3\t  30\n"),
        ("crlf.csv", "\ufefft,acc\r\n1,10\r\n2,20\r\n3,30\r\n"),
        ("latin1.csv", "temps,accélération\n1,10\n2,20\n3,30\n"),
    ],
)
def test_text_tables_with_detected_delimiter_and_optional_header(
    tmp_path: Path, name: str, text: str
) -> None:
    path = tmp_path / name
    path.write_bytes(text.encode("latin-1" if "latin1" in name else "utf-8"))
    recording = load_recording(path, channel=1, tacho_channel=0)
    assert recording.samples.tolist() == [10.0, 20.0, 30.0]
    assert recording.tacho is not None
    assert recording.tacho.tolist() == [1.0, 2.0, 3.0]
    assert recording.fs is None


def test_single_column_and_gzip(tmp_path: Path) -> None:
    path = tmp_path / "x.CSV.GZ"
    path.write_bytes(gzip.compress(b"a1\n0.5\n-0.25\n"))
    assert load_recording(path).samples.tolist() == [0.5, -0.25]
    assert _problem(path, channel=1) == "channel 1 is out of range: the file has 1 channel (0–0)"


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("1,2\n3,4\n5,abc\n", "row 3, column 1: 'abc' is not a number"),
        ("a,b\n1,2\n\n3,\n", "row 4, column 1: empty cell, expected a number"),
        ("1,2,3\n4,5,6\n7,8\n", "row 3 has 2 columns, expected 3 as in row 1"),
        (
            "t;x\n0,5;1,5\n",
            "row 2, column 0: '0,5' is not a number (decimal commas are not supported)",
        ),
        ("1.5,x\n2,3\n", "row 1, column 1: 'x' is not a number"),
        ("time,acc\n", "no samples: the file holds only a header row"),
        ("\n\n  \n", "no samples: the file holds only blank lines"),
    ],
)
def test_text_table_errors_name_the_row(tmp_path: Path, text: str, problem: str) -> None:
    assert _problem(_write(tmp_path / "x.csv", text)) == problem


def test_text_nan_cells_reject_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path / "x.csv", "1\n2\nnan\n4\ninf\n")
    assert _problem(path).startswith(
        "channel 0 has 2 NaN or Inf sample(s) of 5, the first at index 2"
    )


def test_binary_and_broken_gzip(tmp_path: Path) -> None:
    binary = tmp_path / "x.csv"
    binary.write_bytes(b"1,2\n\x00\x01\x02")
    assert _problem(binary) == "holds binary data (NUL bytes), expected a text table"
    cut = tmp_path / "x.csv.gz"
    cut.write_bytes(gzip.compress(b"1,2\n" * 1000)[:40])
    assert _problem(cut).startswith("not a valid gzip file or cut short")
    not_gzip = tmp_path / "y.csv.gz"
    not_gzip.write_bytes(b"1,2\n3,4\n")
    assert _problem(not_gzip).startswith("not a valid gzip file or cut short")


# --- .wav ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (np.array([-32768, 0, 16384, 32767], dtype=np.int16), [-1.0, 0.0, 0.5, 32767 / 32768]),
        (np.array([0, 128, 192, 255], dtype=np.uint8), [-1.0, 0.0, 0.5, 127 / 128]),
        (np.array([-(2**31), 0, 2**30], dtype=np.int32), [-1.0, 0.0, 0.5]),
        (np.array([-1.5, 0.0, 0.25], dtype=np.float32), [-1.5, 0.0, 0.25]),
    ],
    ids=["int16", "uint8", "int32", "float32"],
)
def test_wav_pcm_is_scaled_and_fs_read(
    tmp_path: Path, data: np.ndarray, expected: list[float]
) -> None:
    path = tmp_path / "x.wav"
    wavfile.write(path, 48_000, data)
    recording = load_recording(path)
    assert recording.fs == 48_000.0
    np.testing.assert_allclose(recording.samples, expected)


def test_wav_channels_and_tacho(tmp_path: Path) -> None:
    path = tmp_path / "x.wav"
    stereo = np.stack([np.arange(100, dtype=np.int16), -np.arange(100, dtype=np.int16)], axis=1)
    wavfile.write(path, 12_800, stereo)
    recording = load_recording(path, channel=1, tacho_channel=0)
    np.testing.assert_allclose(recording.samples, -np.arange(100) / 32768)
    assert recording.tacho is not None
    np.testing.assert_allclose(recording.tacho, np.arange(100) / 32768)
    assert _problem(path, channel=2) == "channel 2 is out of range: the file has 2 channels (0–1)"


def test_wav_cut_short_or_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "x.wav"
    wavfile.write(path, 8000, np.zeros(1000, dtype=np.int16))
    whole = path.read_bytes()
    path.write_bytes(whole[:1000])
    problem = _problem(path)
    assert problem.startswith("WAV data cut short")
    assert "expected 2044 bytes" in problem
    path.write_bytes(whole[:30])
    assert _problem(path).startswith("not a valid WAV file or cut short")
    path.write_bytes(b"1,2,3\n" * 20)
    assert _problem(path).startswith("not a valid WAV file or cut short")


# --- .mat ---------------------------------------------------------------------------------


def test_mat_single_signal_is_found_without_variable(tmp_path: Path) -> None:
    path = tmp_path / "x.mat"
    scipy.io.savemat(path, {"X001_DE_time": np.arange(50.0)[:, None], "RPM": np.array([[1797]])})
    recording = load_recording(path)
    np.testing.assert_array_equal(recording.samples, np.arange(50.0))
    assert recording.fs is None
    scipy.io.savemat(path, {"row": np.arange(7.0)})  # MATLAB saves 1-D as a 1×7 row
    assert load_recording(path).samples.tolist() == list(range(7))


def test_mat_ambiguous_or_missing_variable_lists_candidates(tmp_path: Path) -> None:
    path = tmp_path / "x.mat"
    contents = {"a_DE": np.zeros((9, 1)), "a_FE": np.ones((9, 1)), "rpm": np.array([[1797]])}
    scipy.io.savemat(path, contents)
    assert _problem(path) == (
        "several numeric arrays, pass variable= one of: a_DE (9×1 float64), a_FE (9×1 float64)"
    )
    assert load_recording(path, variable="a_FE").samples.tolist() == [1.0] * 9
    assert _problem(path, variable="b") == (
        "no variable 'b'; variables present: "
        "a_DE (9×1 float64), a_FE (9×1 float64), rpm (1×1 int64)"
    )


def test_mat_two_dimensional_variable_uses_channels(tmp_path: Path) -> None:
    path = tmp_path / "x.mat"
    table = np.stack([np.arange(20.0), np.arange(20.0) % 5], axis=1)
    scipy.io.savemat(path, {"data": table})
    recording = load_recording(path, channel=0, tacho_channel=1)
    np.testing.assert_array_equal(recording.samples, table[:, 0])
    assert recording.tacho is not None
    np.testing.assert_array_equal(recording.tacho, table[:, 1])
    problem = _problem(path, variable="data", channel=2)
    assert problem == "channel 2 is out of range: variable 'data' has 2 channels (0–1)"


def test_mat_without_a_numeric_signal(tmp_path: Path) -> None:
    path = tmp_path / "x.mat"
    scipy.io.savemat(path, {"name": "bench 3", "rpm": np.array([[1797.0]])})
    assert _problem(path) == (
        "no numeric array with more than one element; "
        "variables present: name (1 <U7), rpm (1×1 float64)"
    )
    assert _problem(path, variable="name") == "variable 'name' holds <U7 data, expected numbers"
    scipy.io.savemat(path, {"s": {"a": np.arange(3.0)}, "z": np.arange(3) + 1j})
    assert _problem(path, variable="s") == "variable 's' holds struct data, expected numbers"
    assert (
        _problem(path, variable="z") == "variable 'z' holds complex values, expected real samples"
    )


def test_mat_corrupt_or_cut_short(tmp_path: Path) -> None:
    path = tmp_path / "x.mat"
    scipy.io.savemat(path, {"x": np.arange(1000.0)})
    path.write_bytes(path.read_bytes()[:300])
    assert _problem(path).startswith("not a valid MATLAB file or cut short")
    path.write_bytes(b"hello,1,2\n" * 50)
    assert _problem(path).startswith("not a valid MATLAB file or cut short")
    path.write_bytes(path.read_bytes()[:10])
    assert _problem(path).startswith("not a valid MATLAB file or cut short")


# --- the excerpts in tests/data -----------------------------------------------------------


def test_femto_excerpt_loads() -> None:
    recording = load_recording(DATA / "femto_bearing1_1_acc_00001.csv.gz", channel=4)
    assert recording.samples.shape == (2560,)
    assert recording.samples[:3].tolist() == [0.552, 0.501, 0.138]
    vertical = load_recording(DATA / "femto_bearing1_1_acc_00001.csv.gz", channel=5)
    assert vertical.samples[0] == -0.146
    assert "has 6 channels (0–5)" in _problem(DATA / "femto_bearing1_1_acc_00001.csv.gz", channel=6)


def test_cwru_excerpt_loads() -> None:
    recording = load_recording(DATA / "cwru_normal_0_97_X097_DE_time_first2048.npy")
    assert recording.samples.shape == (2048,)
    assert 0.0 < float(np.std(recording.samples)) < 1.0  # g, healthy bearing


# --- the shared data sets (skipped when absent, failing in CI) ---------------------------


def test_shared_data_helper_skips_or_fails_in_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match=r"shared data not found: .*no-such-set"):
        _shared("no-such-set")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI is set"):
        _shared("no-such-set")


def test_shared_femto_csvs_load() -> None:
    files = sorted(_shared("femto_pronostia").glob("Bearing*/acc_*.csv"))
    assert len(files) == 800
    for path in files:
        recording = load_recording(path, channel=4)
        assert recording.samples.shape == (2560,)


@pytest.mark.parametrize(
    ("name", "rows"),
    [("h30hz0.csv.gz", 88_832), ("b30hz80.csv.gz", 110_335)],
)
def test_shared_spectraquest_loads(name: str, rows: int) -> None:
    path = _shared(f"spectraquest_gearbox/{name}")
    for channel in range(4):
        assert load_recording(path, channel=channel).samples.shape == (rows,)
    assert "has 4 channels (0–3)" in _problem(path, channel=4)


def test_shared_cwru_mats_load() -> None:
    files = sorted(_shared("cwru_bearing").glob("*.mat"))
    assert len(files) == 8
    for path in files:
        names = scipy.io.whosmat(path)
        drive_end = next(name for name, _, _ in names if name.endswith("_DE_time"))
        recording = load_recording(path, variable=drive_end)
        assert recording.samples.size > 60_000
    problem = _problem(_shared("cwru_bearing/normal_0_97.mat"))
    assert problem == (
        "several numeric arrays, pass variable= one of: "
        "X097_DE_time (243938×1 float64), X097_FE_time (243938×1 float64)"
    )

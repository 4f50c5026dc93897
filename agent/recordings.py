"""Load one vibration recording from a file into a `Recording`.

Test benches and public data sets store vibration in a handful of formats:
NumPy arrays, numeric text tables (FEMTO/PRONOSTIA CSVs, SpectraQuest
``.csv.gz``), WAV from audio-grade acquisition cards, and MATLAB files (the CWRU
bearing data). This module reads each into one float64 channel (plus an
optional tacho channel), and nothing else: framing into revolutions is the next
step on the line (`gearwatch.agent.framing`).

A file that cannot be read faithfully is rejected with a `RecordingError` that
names the file and says what was expected and what was found. In particular,
NaN or Inf samples reject the file instead of being dropped: dropping samples
would silently shift the angle of everything after them.
"""

from __future__ import annotations

import gzip
import math
import numbers
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import scipy.io
from numpy.typing import NDArray
from scipy.io import wavfile

__all__ = ["SUPPORTED_EXTENSIONS", "Recording", "RecordingError", "load_recording"]

SUPPORTED_EXTENSIONS = (".csv", ".csv.gz", ".mat", ".npy", ".txt", ".wav")
"""File name endings `load_recording` understands (case-insensitive)."""

_NPY_MAGIC = b"\x93NUMPY"

_MAT_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    TypeError,
    struct.error,
    zlib.error,
    scipy.io.matlab.MatReadError,
)
"""What ``scipy.io.loadmat`` raises on a corrupt or truncated file (it has no single class)."""


class RecordingError(ValueError):
    """A file could not be read as a recording.

    Parameters
    ----------
    path : pathlib.Path or str
        The file.
    problem : str
        What is wrong, in plain words: what was expected and what was found.
    """

    def __init__(self, path: Path | str, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem

    def __reduce__(self) -> tuple[type[RecordingError], tuple[Path, str]]:
        # The default pickling would call RecordingError(message) and fail.
        return type(self), (self.path, self.problem)


@dataclass(frozen=True, eq=False)
class Recording:
    """One channel of one recording, with its sampling rate if the file states one.

    The arrays are made read-only: a recording is a fact about a file, and
    framing and the detectors downstream must not change it in place.

    Parameters
    ----------
    path : pathlib.Path
        The file it came from (used in messages and results).
    samples : numpy.ndarray, shape (n,)
        The chosen channel, float64.
    fs : float or None
        Sampling rate in Hz if the file records one (WAV), else ``None``.
    tacho : numpy.ndarray, shape (n,), or None
        A once-per-revolution pulse channel from the same file, when asked for.
    """

    path: Path
    samples: NDArray[np.float64]
    fs: float | None = None
    tacho: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        samples = _frozen_vector(self.samples, "samples")
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "samples", samples)
        if self.tacho is not None:
            tacho = _frozen_vector(self.tacho, "tacho")
            if tacho.shape != samples.shape:
                raise ValueError(f"tacho has {tacho.size} samples but samples has {samples.size}")
            object.__setattr__(self, "tacho", tacho)
        if self.fs is not None:
            if not (isinstance(self.fs, numbers.Real) and math.isfinite(self.fs) and self.fs > 0):
                raise ValueError(
                    f"fs must be a positive finite rate in Hz or None; got {self.fs!r}"
                )
            object.__setattr__(self, "fs", float(self.fs))


def load_recording(
    path: Path | str,
    *,
    channel: int | None = None,
    variable: str | None = None,
    tacho_channel: int | None = None,
) -> Recording:
    """Read one channel (and optionally a tacho channel) from a recording file.

    The format follows the extension:

    - ``.npy``: a 1-D array, or 2-D samples × channels;
    - ``.csv``, ``.csv.gz``, ``.txt``: a numeric table, separated by commas,
      semicolons, tabs or whitespace (detected); columns are channels. A first
      row with no numeric cell is a header and is skipped. Errors give rows as
      1-based lines of the file and columns 0-based, like ``channel``;
    - ``.wav``: integer PCM is scaled to [−1, 1], float data is kept; the rate
      comes from the header;
    - ``.mat`` (MATLAB v4–v7.2): ``variable`` names the array; without it, the
      only numeric array with more than one element is used. A row vector is
      one channel; a 2-D array is samples × channels.

    Parameters
    ----------
    path : pathlib.Path or str
        The file.
    channel : int or None, optional
        0-based column or channel of the vibration; default 0.
    variable : str or None, optional
        The array to read from a ``.mat`` file (for no other format).
    tacho_channel : int or None, optional
        0-based column or channel holding a once-per-revolution pulse.

    Returns
    -------
    Recording
        The channel, the rate if stated, and the tacho if asked for.

    Raises
    ------
    RecordingError
        If the file is missing, has an unsupported extension, is empty, cut
        short or corrupt, holds a non-numeric cell, lacks the channel or
        variable asked for, or holds NaN or Inf samples.

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib
    >>> file = pathlib.Path(tempfile.mkdtemp()) / "two.npy"
    >>> np.save(file, np.array([[0.0, 1.0], [0.5, 0.0], [1.0, 0.0]]))
    >>> rec = load_recording(file, channel=0, tacho_channel=1)
    >>> rec.samples.tolist(), rec.tacho.tolist(), rec.fs
    ([0.0, 0.5, 1.0], [1.0, 0.0, 0.0], None)
    """
    file = Path(path)
    kind = _kind(file)
    _check_options(file, kind, channel, variable, tacho_channel)
    table = _read(file, kind, variable)
    index = 0 if channel is None else channel
    samples = _column(file, table, index, "channel")
    tacho = None if tacho_channel is None else _column(file, table, tacho_channel, "tacho_channel")
    return Recording(file, samples, table.fs, tacho)


class _Table(NamedTuple):
    """What a reader found: samples × channels, the stated rate, and where in the file."""

    data: NDArray[np.float64]
    fs: float | None
    source: str


def _frozen_vector(values: Any, name: str) -> NDArray[np.float64]:
    array = np.array(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"{name} must be 1-D; got shape {array.shape}")
    array.setflags(write=False)
    return array


def _kind(file: Path) -> str:
    """The supported extension of ``file``, after checking it is a readable, non-empty file."""
    name = file.name.lower()
    kind = next((ext for ext in SUPPORTED_EXTENSIONS if name.endswith(ext)), None)
    if not file.exists():
        raise RecordingError(file, "file not found")
    if file.is_dir():
        raise RecordingError(file, "is a directory, expected a recording file")
    if kind is None:
        found = "".join(file.suffixes[-2:]) or "none"
        raise RecordingError(
            file, f"unknown extension {found!r}; supported: {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    try:
        with file.open("rb"):
            pass
    except OSError as exc:
        raise RecordingError(file, f"cannot be read ({exc.strerror})") from exc
    if file.stat().st_size == 0:
        raise RecordingError(file, "file is empty (0 bytes), expected samples")
    return kind


def _check_options(
    file: Path, kind: str, channel: int | None, variable: str | None, tacho: int | None
) -> None:
    if variable is not None and kind != ".mat":
        raise RecordingError(file, f"variable={variable!r} applies only to .mat files")
    for option, value in (("channel", channel), ("tacho_channel", tacho)):
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, numbers.Integral)
        ):
            raise RecordingError(file, f"{option} must be an int; got {value!r}")
        if value is not None and value < 0:
            raise RecordingError(file, f"{option} must be ≥ 0 (0-based); got {value}")
    if tacho is not None and tacho == (channel or 0):
        raise RecordingError(file, f"tacho_channel {tacho} is also the vibration channel")


def _read(file: Path, kind: str, variable: str | None) -> _Table:
    if kind == ".npy":
        table = _Table(_read_npy(file), None, "the file")
    elif kind == ".wav":
        table = _read_wav(file)
    elif kind == ".mat":
        table = _read_mat(file, variable)
    else:
        table = _Table(_read_text(file, compressed=kind.endswith(".gz")), None, "the file")
    if table.data.shape[0] == 0:
        raise RecordingError(file, f"no samples: {table.source} holds 0 rows")
    return table


def _column(file: Path, table: _Table, index: int, option: str) -> NDArray[np.float64]:
    count = table.data.shape[1]
    if index >= count:
        plural = "channel" if count == 1 else "channels"
        raise RecordingError(
            file,
            f"{option} {index} is out of range: "
            f"{table.source} has {count} {plural} (0–{count - 1})",
        )
    values = np.ascontiguousarray(table.data[:, index])
    bad = ~np.isfinite(values)
    if bad.any():
        raise RecordingError(
            file,
            f"channel {index} has {int(bad.sum())} NaN or Inf sample(s) of {values.size}, the "
            f"first at index {int(np.argmax(bad))}; expected finite numbers",
        )
    return values


def _real_table(file: Path, array: NDArray[Any], source: str) -> NDArray[np.float64]:
    """Check ``array`` holds real numbers in at most 2 dimensions; return samples × channels."""
    if np.iscomplexobj(array):
        raise RecordingError(file, f"{source} holds complex values, expected real samples")
    if array.dtype.kind not in "iuf":
        kind = "struct" if array.dtype.names is not None else str(array.dtype)
        raise RecordingError(file, f"{source} holds {kind} data, expected numbers")
    if array.ndim == 0:
        raise RecordingError(file, f"{source} holds a single value, expected a signal")
    if array.ndim > 2:
        raise RecordingError(
            file, f"{source} has shape {array.shape}, expected 1-D or 2-D samples × channels"
        )
    table = array.astype(np.float64, copy=False)
    return table[:, None] if table.ndim == 1 else table


def _read_npy(file: Path) -> NDArray[np.float64]:
    with file.open("rb") as handle:
        magic = handle.read(len(_NPY_MAGIC))
    if magic != _NPY_MAGIC:
        raise RecordingError(file, "not a .npy file: it does not start with the NumPy magic bytes")
    try:
        array = np.load(file, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        if "allow_pickle" in str(exc):
            problem = "holds Python objects, expected numbers (object arrays are not unpickled)"
        else:
            problem = f"corrupt or cut short .npy file ({exc})"
        raise RecordingError(file, problem) from exc
    return _real_table(file, array, "the array")


def _read_wav(file: Path) -> _Table:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rate, data = wavfile.read(file)
        except (ValueError, OSError, EOFError, struct.error) as exc:
            raise RecordingError(file, f"not a valid WAV file or cut short ({exc})") from exc
    for warning in caught:
        if "EOF" in str(warning.message):
            raise RecordingError(file, f"WAV data cut short: {warning.message}")
        warnings.warn(warning.message, stacklevel=4)
    if rate <= 0:
        raise RecordingError(file, f"WAV header states a sampling rate of {rate} Hz")
    return _Table(
        _scale_pcm(_real_table(file, data, "the WAV data"), data.dtype), float(rate), "the file"
    )


def _scale_pcm(table: NDArray[np.float64], dtype: np.dtype[Any]) -> NDArray[np.float64]:
    """Map integer PCM to [−1, 1]: unsigned 8-bit is offset by 128, signed by full scale."""
    if dtype == np.uint8:
        return (table - 128.0) / 128.0
    if dtype.kind == "i":
        return table / -float(np.iinfo(dtype).min)
    return table


def _read_mat(file: Path, variable: str | None) -> _Table:
    try:
        contents = scipy.io.loadmat(file)
    except NotImplementedError as exc:
        raise RecordingError(
            file, "MATLAB v7.3 (HDF5) files are not supported; save with -v7 instead"
        ) from exc
    except _MAT_ERRORS as exc:
        raise RecordingError(file, f"not a valid MATLAB file or cut short ({exc})") from exc
    arrays = {k: v for k, v in contents.items() if not k.startswith("__")}
    name = variable if variable is not None else _only_signal(file, arrays)
    if name not in arrays:
        raise RecordingError(file, f"no variable {name!r}; variables present: {_listing(arrays)}")
    array = np.asarray(arrays[name])
    if array.ndim == 2 and array.shape[0] == 1:
        array = array.T  # MATLAB has no 1-D arrays: a row vector is one signal
    return _Table(_real_table(file, array, f"variable {name!r}"), None, f"variable {name!r}")


def _only_signal(file: Path, arrays: dict[str, Any]) -> str:
    """The one numeric array with more than one element, or an error naming the candidates."""
    candidates = {k: v for k, v in arrays.items() if _is_signal(v)}
    if len(candidates) == 1:
        return next(iter(candidates))
    if not candidates:
        raise RecordingError(
            file,
            f"no numeric array with more than one element; variables present: {_listing(arrays)}",
        )
    raise RecordingError(
        file, f"several numeric arrays, pass variable= one of: {_listing(candidates)}"
    )


def _is_signal(value: Any) -> bool:
    return isinstance(value, np.ndarray) and value.dtype.kind in "iuf" and value.size > 1


def _listing(arrays: dict[str, Any]) -> str:
    if not arrays:
        return "none"
    return ", ".join(f"{k} ({_describe(v)})" for k, v in sorted(arrays.items()))


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        kind = "struct" if value.dtype.names is not None else str(value.dtype)
        return f"{'×'.join(str(n) for n in value.shape)} {kind}"
    return type(value).__name__


def _read_text(file: Path, *, compressed: bool) -> NDArray[np.float64]:
    """Parse a numeric table, with an optional header row and a detected delimiter."""
    rows = [
        (n, line) for n, line in enumerate(_text(file, compressed).splitlines(), 1) if line.strip()
    ]
    if not rows:
        raise RecordingError(file, "no samples: the file holds only blank lines")
    delimiter = _delimiter(rows[0][1])
    if _is_header(rows[0][1], delimiter):
        rows = rows[1:]
        if not rows:
            raise RecordingError(file, "no samples: the file holds only a header row")
        delimiter = _delimiter(rows[0][1])
    try:
        table = np.loadtxt([line for _, line in rows], delimiter=delimiter, comments=None, ndmin=2)
    except ValueError as exc:
        raise RecordingError(file, _first_bad_cell(rows, delimiter) or str(exc)) from exc
    return _real_table(file, table, "the table")


def _text(file: Path, compressed: bool) -> str:
    try:
        raw = gzip.decompress(file.read_bytes()) if compressed else file.read_bytes()
    except (OSError, EOFError, zlib.error) as exc:
        raise RecordingError(file, f"not a valid gzip file or cut short ({exc})") from exc
    if b"\x00" in raw:
        raise RecordingError(file, "holds binary data (NUL bytes), expected a text table")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # a header in a legacy encoding; numbers are ASCII


def _delimiter(line: str) -> str | None:
    """Semicolon, tab or comma if the line has one (in that order), else whitespace."""
    return next((d for d in (";", "\t", ",") if d in line), None)


def _cells(line: str, delimiter: str | None) -> list[str]:
    return [cell.strip() for cell in line.split(delimiter)]


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _is_header(line: str, delimiter: str | None) -> bool:
    """A header has no numeric cell; a row mixing words and numbers is bad data, not a header."""
    return not any(_is_number(cell) for cell in _cells(line, delimiter))


def _first_bad_cell(rows: list[tuple[int, str]], delimiter: str | None) -> str | None:
    """Describe the first ragged row or non-numeric cell (rows are 1-based file lines)."""
    first_row, first_line = rows[0]
    expected = len(_cells(first_line, delimiter))
    for number, line in rows:
        cells = _cells(line, delimiter)
        if len(cells) != expected:
            return (
                f"row {number} has {len(cells)} columns, expected {expected} as in row {first_row}"
            )
        for column, cell in enumerate(cells):
            if not _is_number(cell):
                return f"row {number}, column {column}: {_what(cell, delimiter)}"
    return None


def _what(cell: str, delimiter: str | None) -> str:
    if not cell:
        return "empty cell, expected a number"
    hint = " (decimal commas are not supported)" if delimiter == ";" and "," in cell else ""
    return f"{cell!r} is not a number{hint}"

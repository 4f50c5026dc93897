"""The evaluation's data sets, each a list of cases: files, framing, learning slice, labels.

A *case* is one asset's life as the replay would see it: recordings in time
order, how to cut each into revolutions, how many revolutions are the healthy
learning period, which detectors run, and what is known about each record
(healthy, faulty, or an unlabelled run to failure). Everything here is read
from the data sets' own ``SOURCE.md`` files; the numbers are not tuned to the
detectors' results.

Which detectors run where follows what each data set states. The TSA
detectors (``gear_health``, the single indicators, ``optimal_filter_residual``)
take ``teeth``, the tooth count of the gear on the framed shaft, where the data
set gives one: the simulated bench's pinion (20), SpectraQuest's pinion (32,
as its SOURCE.md infers it). The bearing rigs (FEMTO, CWRU) have no gear:
those detectors run without ``teeth`` (on the shaft orders alone), and the
indicators defined only about a mesh order (`NEED_TEETH`) are not run and are
reported as n/a.

The cepstrum baseline scores the difference of two gears' shaft-period
quefrency peaks. A bearing test rig has one shaft and no mating gear, and its
defect periods are non-integer fractions of a revolution that slip against
the shaft, so on the bearing sets (FEMTO, CWRU) the cepstrum is not run and
is reported as n/a rather than fed invented teeth counts.
"""

from __future__ import annotations

import enum
import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import scipy.io

from gearwatch.agent.framing import Framing
from gearwatch.agent.recordings import load_recording
from gearwatch.agent.simulator import GearboxModel
from gearwatch.offline.bench import write_run
from gearwatch.offline.evaluation.period import hunting_period
from gearwatch.server.pipeline_config import DetectorSpec

__all__ = [
    "DATASETS",
    "DETECTORS",
    "NEED_TEETH",
    "SIM_DRIFT_GROUPS",
    "SIM_SEEDS",
    "SIM_SPALL_GROUP",
    "SIM_TWIN_GROUP",
    "SIM_VARIANTS",
    "TSA_DETECTORS",
    "Case",
    "Condition",
    "DataMissingError",
    "DataSet",
    "Record",
    "compared_detectors",
    "cwru",
    "femto",
    "simulated",
    "spectraquest",
]

DETECTORS = (
    "optimal_filter",
    "optimal_filter_relative",
    "optimal_filter_residual",
    "rms",
    "kurtosis",
    "cepstrum",
    "gear_health",
    "gear_health_default",
    "fm0",
    "fm4",
    "m6a",
    "m8a",
    "na4",
    "nb4",
    "energy_ratio",
    "sideband_level",
    "tsa_rms",
    "tsa_crest",
    "tsa_kurtosis",
)
"""Every detector the evaluation compares, in report order. Each is its registered plugin
under its own name, but for two labels: ``optimal_filter_relative`` (the optimal filter with
``relative: true``) and ``gear_health_default`` (``gear_health`` with every parameter at its
default, whatever the data set states, as it would run on an unknown gearbox)."""

TSA_DETECTORS = (
    "optimal_filter_residual",
    "gear_health",
    "fm0",
    "fm4",
    "m6a",
    "m8a",
    "na4",
    "nb4",
    "energy_ratio",
    "sideband_level",
    "tsa_rms",
    "tsa_crest",
    "tsa_kurtosis",
)
"""Detectors on the synchronous average, given ``teeth`` where the data set states it."""

NEED_TEETH = frozenset({"fm0", "nb4", "energy_ratio", "sideband_level"})
"""Indicators defined only about the mesh order: not run without a tooth count."""

DATASETS = ("femto", "cwru", "spectraquest", "simulated")
"""Data set keys, as ``gearwatch evaluate --only`` takes them."""


class DataMissingError(FileNotFoundError):
    """A data set's folder or files are not where the evaluation looks for them."""


class Condition(enum.StrEnum):
    """What is known about a record."""

    HEALTHY = "healthy"
    FAULTY = "faulty"
    LIFE = "life"
    """A record of a run to failure with no label: healthy until its RMS doubles."""


@dataclass(frozen=True)
class Record:
    """One recording of a case and how to read and cut it."""

    label: str
    """Name shown in tables (an original record number, a fault, a day)."""
    path: Path
    framing: Framing
    condition: Condition
    channel: int | None = None
    variable: str | None = None


@dataclass(frozen=True)
class Case:
    """One asset's recordings in time order, replayed with one pipeline."""

    name: str
    records: tuple[Record, ...]
    learn_revolutions: int
    """The first revolutions of the case, learned on as healthy."""
    detectors: tuple[DetectorSpec, ...]
    group: str = ""
    """Cases of one group are alike but for a seed (the simulated sweep) and are pooled."""


@dataclass(frozen=True)
class DataSet:
    """A data set: its cases and where its description lives."""

    key: str
    title: str
    source: Path | None
    """Its ``SOURCE.md`` (origin, licence, sampling, labels), if it has one."""
    cases: tuple[Case, ...]


def compared_detectors(
    *, pinion_teeth: int | None = None, wheel_teeth: int | None = None, window: int = 4
) -> tuple[DetectorSpec, ...]:
    """The compared detectors, each with its default parameters and threshold policy.

    Every detector keeps its own default policy: the paper's max · f_m with the
    data-derived f_m for most, ``false_alarm`` (pfa 1e-3) for ``gear_health``.
    Nothing here is set from a data set's labels. ``gear_health`` is given the
    stated tooth count, or ``teeth: null`` where there is no gear;
    ``gear_health_default`` is the same plugin with no parameter at all.

    Parameters
    ----------
    pinion_teeth : int or None
        Teeth of the gear on the framed shaft: the TSA detectors' ``teeth``
        and the cepstrum's pinion. ``None`` (bearing data) runs the TSA
        detectors without it, leaves out `NEED_TEETH` and the cepstrum.
    wheel_teeth : int or None
        Teeth of the mating gear, for the cepstrum only.
    window : int
        Cepstrum window in revolutions of the framed shaft.

    Examples
    --------
    >>> names = [d.name for d in compared_detectors()]
    >>> "gear_health" in names, "fm0" in names, "cepstrum" in names
    (True, False, False)
    >>> [d.params for d in compared_detectors() if d.plugin == "gear_health"]
    [{'teeth': None}, {}]
    >>> len(compared_detectors(pinion_teeth=20, wheel_teeth=21)) == len(DETECTORS)
    True
    """
    teeth = {} if pinion_teeth is None else {"teeth": pinion_teeth}
    specs = []
    for name in DETECTORS:
        if name in NEED_TEETH and pinion_teeth is None:
            continue
        if name == "optimal_filter_relative":
            specs.append(DetectorSpec(name, "optimal_filter", {"relative": True}))
        elif name == "cepstrum":
            if pinion_teeth is None or wheel_teeth is None:
                continue
            params = {
                "pinion_teeth": pinion_teeth,
                "wheel_teeth": wheel_teeth,
                "window_revolutions": window,
            }
            specs.append(DetectorSpec(name, name, params))
        elif name == "gear_health":
            # stated or explicitly none (a bearing rig): never left to its default
            specs.append(DetectorSpec(name, name, {"teeth": pinion_teeth}))
        elif name == "gear_health_default":
            specs.append(DetectorSpec(name, "gear_health"))
        else:
            specs.append(DetectorSpec(name, name, teeth if name in TSA_DETECTORS else {}))
    return tuple(specs)


def _folder(root: Path, name: str) -> Path:
    folder = root / name
    if not (folder / "SOURCE.md").is_file():
        raise DataMissingError(f"{folder}: not found (expected a folder with SOURCE.md)")
    return folder


# -- FEMTO PRONOSTIA -------------------------------------------------------------------

FEMTO_FS = 25_600.0
FEMTO_SAMPLES_PER_REV = 1024
"""Above the 853 (930) input samples per revolution, so no bandwidth is lost."""
FEMTO_LEARN_RECORDS = 25
"""Records learned on: 2 revolutions each (a 0.1 s record holds 2 whole revolutions
after framing), 50 revolutions, one reading of the paper's bench."""
FEMTO_CHANNEL = 4
"""The horizontal accelerometer (column 4 of the CSV), as in SOURCE.md's own check."""
FEMTO_BEARINGS = (("Bearing1_1", 1800.0), ("Bearing2_1", 1650.0))
FEMTO_SECONDS_PER_RECORD = 10.0
"""Original records are 10 s apart; the number in a file name is the original index."""


def _record_number(path: Path) -> int:
    match = re.search(r"(\d+)", path.stem)
    if match is None:
        raise DataMissingError(f"{path}: expected a record number in the file name")
    return int(match.group(1))


def femto(root: Path, *, bearings: Sequence[str] | None = None) -> DataSet:
    """FEMTO PRONOSTIA run-to-failure bearings, one case per bearing.

    Parameters
    ----------
    root : pathlib.Path
        The shared data folder holding ``femto_pronostia/``.
    bearings : sequence of str, optional
        A subset of ``Bearing1_1``, ``Bearing2_1`` (default both).
    """
    folder = _folder(root, "femto_pronostia")
    cases = []
    for name, rpm in FEMTO_BEARINGS:
        if bearings is not None and name not in bearings:
            continue
        files = sorted((folder / name).glob("acc_*.csv"), key=_record_number)
        if len(files) <= FEMTO_LEARN_RECORDS:
            raise DataMissingError(f"{folder / name}: found {len(files)} acc_*.csv records")
        framing = Framing(samples_per_rev=FEMTO_SAMPLES_PER_REV, fs=FEMTO_FS, rpm=rpm)
        records = tuple(
            Record(str(_record_number(f)), f, framing, Condition.LIFE, channel=FEMTO_CHANNEL)
            for f in files
        )
        cases.append(Case(name, records, 2 * FEMTO_LEARN_RECORDS, compared_detectors()))
    return DataSet(
        "femto", "FEMTO PRONOSTIA run-to-failure bearings", folder / "SOURCE.md", tuple(cases)
    )


# -- CWRU ------------------------------------------------------------------------------

CWRU_FS = 48_000.0
CWRU_RPM = 1796.0
CWRU_SAMPLES_PER_REV = 1600
"""Just under the 1603.6 input samples per revolution: nearly the whole 24 kHz band."""
CWRU_LEARN_REVOLUTIONS = 75
"""The first half of ``normal_0_97`` (151 revolutions); the other half is held out."""
CWRU_NORMAL = "normal_0_97.mat"
CWRU_FAULTS = (
    ("IR007", "48k_Drive_End_IR007_0_109.mat"),
    ("IR014", "48k_Drive_End_IR014_0_174.mat"),
    ("IR021", "48k_Drive_End_IR021_0_213.mat"),
    ("B007", "48k_Drive_End_B007_0_122.mat"),
    ("B021", "48k_Drive_End_B021_0_226.mat"),
    ("OR007@6", "48k_Drive_End_OR007@6_0_135.mat"),
    ("OR021@6", "48k_Drive_End_OR021@6_0_238.mat"),
)
"""Label and file of each seeded drive-end fault at 0 HP."""


def _drive_end_variable(path: Path) -> str:
    """The ``*_DE_time`` variable (its number need not match the file name: IR014 holds X173)."""
    if not path.is_file():
        raise DataMissingError(f"{path}: not found")
    names = [str(name) for name, _, _ in scipy.io.whosmat(path) if name.endswith("_DE_time")]
    if len(names) != 1:
        raise DataMissingError(f"{path}: expected one *_DE_time variable, found {names}")
    return names[0]


def cwru(root: Path, *, faults: Sequence[str] | None = None) -> DataSet:
    """CWRU seeded bearing faults: learn on half the normal record, score the rest.

    One case: the normal baseline, then each fault file, replayed in that order
    (the detectors do not adapt after learning, so the order of the fault
    files does not change their scores).

    Parameters
    ----------
    root : pathlib.Path
        The shared data folder holding ``cwru_bearing/``.
    faults : sequence of str, optional
        A subset of the fault labels (``IR007``, …), default all.
    """
    folder = _folder(root, "cwru_bearing")
    framing = Framing(samples_per_rev=CWRU_SAMPLES_PER_REV, fs=CWRU_FS, rpm=CWRU_RPM)
    normal = folder / CWRU_NORMAL
    records = [
        Record(
            "normal_0_97", normal, framing, Condition.HEALTHY, variable=_drive_end_variable(normal)
        )
    ]
    for label, name in CWRU_FAULTS:
        if faults is not None and label not in faults:
            continue
        path = folder / name
        records.append(
            Record(label, path, framing, Condition.FAULTY, variable=_drive_end_variable(path))
        )
    case = Case("drive end, 0 HP", tuple(records), CWRU_LEARN_REVOLUTIONS, compared_detectors())
    return DataSet("cwru", "CWRU seeded bearing faults", folder / "SOURCE.md", (case,))


# -- SpectraQuest ------------------------------------------------------------------------

SQ_LOADS = (0, 20, 40, 60, 80)
SQ_CHANNELS = ("a1", "a2", "a3", "a4")
SQ_SAMPLES_PER_REV = 432
"""Just above the ~430 input samples per pinion revolution; 2.5 revolutions (the wheel's
period) is then a whole 1080 samples."""
SQ_PINION_TEETH = 32
SQ_WHEEL_TEETH = 80
"""Inferred in SOURCE.md from the mesh comb (160 per 5-revolution hunting period)."""
SQ_CEPSTRUM_WINDOW = 5
"""Pinion revolutions per cepstrum window: one hunting period (two wheel revolutions)."""
SQ_LEARN_REVOLUTIONS = 100
"""Learned from the healthy file of each load (206–251 revolutions); the rest is held out."""
SQ_NOMINAL_HZ = 30.0
"""Pinion speed assumed to turn the measured period into a sampling rate (only the ratio
of the two matters to the framing)."""


@functools.cache
def _sq_framing(path: Path) -> Framing:
    """Constant-speed framing at the file's own pinion period (one fifth of its hunting period).

    The period is the shaft speed, a property of the recording, so it is measured
    once on ``a1`` and used for all four channels.
    """
    period = hunting_period(load_recording(path, channel=0).samples) / 5.0
    return Framing(
        samples_per_rev=SQ_SAMPLES_PER_REV, fs=SQ_NOMINAL_HZ * period, rpm=60.0 * SQ_NOMINAL_HZ
    )


def spectraquest(
    root: Path, *, loads: Sequence[int] = SQ_LOADS, channels: Sequence[str] = SQ_CHANNELS
) -> DataSet:
    """SpectraQuest healthy and broken-tooth files, one case per load and channel.

    Each case replays the healthy file (the first `SQ_LEARN_REVOLUTIONS` learned
    on, the rest held out), then the broken-tooth file of the same load. The
    sampling rate is undocumented: each file is framed at its own measured
    period, so the two files of a load need not share one.

    Parameters
    ----------
    root : pathlib.Path
        The shared data folder holding ``spectraquest_gearbox/``.
    loads : sequence of int
        Loads in percent.
    channels : sequence of str
        Accelerometers, ``a1`` … ``a4``.
    """
    folder = _folder(root, "spectraquest_gearbox")
    detectors = compared_detectors(
        pinion_teeth=SQ_PINION_TEETH, wheel_teeth=SQ_WHEEL_TEETH, window=SQ_CEPSTRUM_WINDOW
    )
    cases = []
    for load in loads:
        for name in channels:
            channel = SQ_CHANNELS.index(name)
            records = []
            for prefix, condition in (("h", Condition.HEALTHY), ("b", Condition.FAULTY)):
                path = folder / f"{prefix}30hz{load}.csv.gz"
                if not path.is_file():
                    raise DataMissingError(f"{path}: not found")
                framing = _sq_framing(path)
                records.append(Record(path.name, path, framing, condition, channel=channel))
            cases.append(
                Case(f"load {load} %, {name}", tuple(records), SQ_LEARN_REVOLUTIONS, detectors)
            )
    return DataSet(
        "spectraquest",
        "SpectraQuest gearbox, healthy vs broken tooth",
        folder / "SOURCE.md",
        tuple(cases),
    )


# -- simulated ---------------------------------------------------------------------------

SIM_DAYS = 12
SIM_REVOLUTIONS_PER_DAY = 50
SIM_SEEDS = tuple(range(10))
"""The seed sweep: one run of every variant per seed."""
SIM_SPALL_DAY = 6.0
SIM_DRIFT = 0.02
"""The drifting twins' gain settles at ±2 % (the issue's "slow drift of gain")."""
SIM_DRIFT_PER_DAY = 0.004
"""Their initial drift rate: ±1.8 % by day 12 (the default bench drifts +0.1 %/day to 1.5 %)."""

SIM_SPALL_GROUP = "spall from day 6"
SIM_TWIN_GROUP = "healthy twin"
SIM_DRIFT_GROUPS = ("gain drift +2 %", "gain drift −2 %")

SIM_VARIANTS: dict[str, GearboxModel] = {
    SIM_SPALL_GROUP: GearboxModel(spall_onset_day=SIM_SPALL_DAY),
    SIM_TWIN_GROUP: GearboxModel(spall_onset_day=None),
    SIM_DRIFT_GROUPS[0]: GearboxModel(
        spall_onset_day=None, drift_per_day=SIM_DRIFT_PER_DAY, drift_limit=SIM_DRIFT
    ),
    SIM_DRIFT_GROUPS[1]: GearboxModel(
        spall_onset_day=None, drift_per_day=-SIM_DRIFT_PER_DAY, drift_limit=-SIM_DRIFT
    ),
}
"""The simulated runs of one seed, by group name. The same seed gives every variant the
same noise, so a twin differs from the spall run only by the spall, and a drifting twin
from the healthy twin only by its gain."""


def simulated(workdir: Path, *, seeds: Sequence[int] = SIM_SEEDS) -> DataSet:
    """The simulated CETIM-like bench: per seed a spall from day 6 and three healthy twins.

    The twins: the bench's own slow gain drift (+0.1 %/day, settling at
    +1.5 %), and drifts settling at +2 % and −2 %.

    Parameters
    ----------
    workdir : pathlib.Path
        Where the daily recordings are written (a temporary folder).
    seeds : sequence of int
        Simulator seeds.
    """
    cases = []
    for seed in seeds:
        for index, (group, model) in enumerate(SIM_VARIANTS.items()):
            out = workdir / f"seed{seed:02d}-{index}"
            paths = write_run(
                out, model, days=SIM_DAYS, revolutions=SIM_REVOLUTIONS_PER_DAY, seed=seed
            )
            framing = Framing(samples_per_rev=model.samples_per_rev)
            records = tuple(
                Record(f"day {day:02d}", path, framing, _sim_condition(day, model))
                for day, path in enumerate(paths, start=1)
            )
            detectors = compared_detectors(
                pinion_teeth=model.pinion_teeth, wheel_teeth=model.wheel_teeth
            )
            name = f"{group}, seed {seed}"
            cases.append(Case(name, records, SIM_REVOLUTIONS_PER_DAY, detectors, group=group))
    return DataSet("simulated", "Simulated CETIM-like bench", None, tuple(cases))


def _sim_condition(day: int, model: GearboxModel) -> Condition:
    onset = model.spall_onset_day
    return Condition.FAULTY if onset is not None and day >= onset else Condition.HEALTHY

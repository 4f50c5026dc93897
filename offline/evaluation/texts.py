"""The fixed prose of the evaluation report: what each data set is, and the definitions.

Facts about the data come from each data set's ``SOURCE.md`` in the shared data
folder; the definitions restate `gearwatch.offline.evaluation.scoring`. Kept
apart from the table code so the wording can be reviewed on its own.
"""

from __future__ import annotations

from gearwatch.offline.evaluation.datasets import (
    CWRU_LEARN_REVOLUTIONS,
    CWRU_SAMPLES_PER_REV,
    FEMTO_LEARN_RECORDS,
    FEMTO_SAMPLES_PER_REV,
    SQ_CEPSTRUM_WINDOW,
    SQ_LEARN_REVOLUTIONS,
    SQ_PINION_TEETH,
    SQ_SAMPLES_PER_REV,
    SQ_WHEEL_TEETH,
)

__all__ = ["DATASET_TEXT", "DEFINITIONS", "INTRODUCTION"]

INTRODUCTION = [
    "The detectors of gearwatch against each other on public recordings and on the "
    "simulated bench, with one learning rule for all: learn on the first revolutions of a "
    "case (taken as healthy), fit each detector's threshold S_d on their scores by the "
    "detector's own default policy, then flag every later revolution whose score reaches "
    "S_d (C_dd = 1). Two policies are in play: the paper's S_d = max · f_m (f_m = max/mean "
    "of the learning scores, as the paper derives it), for every detector but one, and "
    "`false_alarm` (S_d the upper quantile for pfa = 1e-3 per revolution of a distribution "
    "fitted to out-of-sample learning scores), `gear_health`'s default. Nothing is tuned per "
    "data set beyond what each data set's `SOURCE.md` states (sampling rate, speed, teeth "
    "counts); no default is set from any label.",
    "",
    "| detector | score per revolution |",
    "|---|---|",
    "| `optimal_filter` | σ_r², the variance of the steady-state Kalman residual of an AR(2) "
    "model identified on the learning revolutions (the paper's detector; the default) |",
    "| `optimal_filter_relative` | σ_r² divided by the revolution's own signal variance "
    "(`relative=True`: insensitive to a change of gain) |",
    "| `optimal_filter_residual` | the optimal filter's σ_r² on the revolution minus the "
    "regular signal (shaft orders, mesh harmonics, sidebands) of its sliding TSA |",
    "| `rms` | the revolution's RMS: the plain level rule every detector must beat |",
    "| `kurtosis` | the revolution's kurtosis (the classic expert indicator) |",
    "| `cepstrum` | difference of the two shafts' synchronous-cepstrum peaks over a window "
    "of several revolutions (needs the teeth counts of a gear pair) |",
    "| `gear_health` | fused health: Mahalanobis distance² / k of robust-standardised log gear "
    "indicators of the TSA (without teeth: FM4, M6A, TSA crest and kurtosis; with teeth "
    "also residual kurtosis, energy ratio, sideband level, FM0) |",
    "| `gear_health_default` | `gear_health` with no parameter given, whatever the data set "
    "states: what it does on a gearbox nobody has described to it (its default `teeth: auto` "
    "reads the tooth count from the mesh comb of the first learning window, and falls back "
    "to the set without teeth when the comb is not clear) |",
    "| `fm0`, `fm4`, `m6a`, `m8a`, `na4`, `nb4`, `energy_ratio`, `sideband_level`, "
    "`tsa_rms`, `tsa_crest`, `tsa_kurtosis` | one standard gear indicator each, of the "
    "sliding TSA of 16 revolutions, computed every 16 revolutions (the revolutions between "
    "repeat the last value, so their flags come in bursts of 16) |",
    "",
    "The TSA detectors are given `teeth`, the tooth count of the gear on the framed shaft, "
    "where the data set states it (simulated: the 20-tooth pinion; SpectraQuest: the "
    "32-tooth pinion). The bearing rigs (FEMTO, CWRU) have no gear: there the TSA detectors "
    "run without `teeth` (`gear_health` with an explicit `teeth: null`; their regular "
    "signal is the shaft orders alone) and `fm0`, `nb4`, "
    "`energy_ratio`, `sideband_level` and the cepstrum, which exist only about a mesh, are "
    "n/a.",
]

DEFINITIONS = [
    "## Method and definitions",
    "",
    "- **Framing.** No data set has a shaft encoder. Time-sampled recordings are cut into "
    "revolutions at their nominal (or measured) speed and resampled to equal angle steps by "
    "the agent's band-limited resampler, exactly as `gearwatch replay --fs --rpm` does. A "
    "revolution never spans two records.",
    "- **Flagged fraction** of a record: its monitored revolutions with C_dd = 1 / its "
    "monitored revolutions (records that are all learning have none).",
    "- **First sustained alarm**: among the records, in time order, that have monitored "
    "revolutions, the first record k such that k and the next two each have a flagged "
    "fraction ≥ 50 % (three in a row; the alarm is confirmed at the third). One or two "
    "alarming records in a row are not an alarm. This is the offline counterpart of the live "
    "alert, which wants half a window's revolutions flagged and holds before it fires.",
    "- **RMS doubling** (the reference for the run-to-failure bearings): the early level is "
    "the median RMS (about the mean) of the learning records; the RMS-doubling record is the "
    "first later record whose RMS is at least twice that level — the severity rule a user "
    "without a model would apply.",
    "- **False-alarm rate** on a healthy stretch: *per revolution*, flagged / scored "
    "revolutions; *per day*, where a day is one reading of 50 revolutions as on the paper's "
    "bench, the scored revolutions in time order are cut into consecutive 50-revolution "
    "readings (a trailing part shorter than 50 is counted per revolution but is not a day), "
    "and two figures are given: the expected flagged revolutions in a day (50 × the "
    "per-revolution rate) and the days that would alarm (≥ 50 % of the day flagged).",
    "- **Per revolution and per record.** *Detection rate*: flagged share of the faulty "
    "revolutions, and faulty records whose flagged fraction is ≥ 50 % / faulty records. "
    "*False-alarm rate*: the same on the healthy ones (after learning). Faulty: labelled "
    "faulty records, and on a run to failure the records from the RMS doubling on; healthy: "
    "labelled healthy records, and on a run to failure the records before the doubling.",
    "- **AUC**: P(a faulty revolution's score > a healthy one's), ties half, per case "
    "(scores learned on different recordings are not on one scale, so cases are not "
    "pooled); 0.5 is no separation. It needs no threshold, so it compares the scores "
    "themselves; a threshold only flags upward, so an AUC near 0 flags nothing.",
    "- **Other f_m, other pfa.** No score depends on f_m, which only scales S_d. Decisions "
    "at another f_m are recomputed exactly from the learning scores with the detectors' own "
    "threshold rule, so the false-alarm table needs one replay per case, not one per f_m. "
    "A detector under the `false_alarm` policy has no f_m; its decisions at another pfa are "
    "recomputed the same way, by refitting its policy on the same learning scores.",
]

DATASET_TEXT: dict[str, list[str]] = {
    "femto": [
        "**What it is.** The FEMTO-ST PRONOSTIA accelerated-ageing bench (IEEE PHM 2012 "
        "Prognostic Challenge; P. Nectoux et al., PHM 2012), copied from the public GitHub "
        "repo `Lucky-Loek/ieee-phm-2012-data-challenge-dataset` (see `femto_pronostia/SOURCE.md` "
        "in the shared data). Two bearings run to failure: Bearing1_1 at 1800 rpm, 4000 N, and "
        "Bearing2_1 at 1650 rpm, 4200 N. Each record is a 0.1 s snapshot at 25.6 kHz taken every "
        "10 s; the copy holds every 5th record plus the complete end of life (the last 40 and 30 "
        "records), with the original record numbers in the file names. Degradation is natural, "
        "with no onset label; the runs stop when the vibration exceeds 20 g.",
        "",
        f"**How it is run.** Horizontal accelerometer; {FEMTO_SAMPLES_PER_REV} samples per "
        "revolution at the nominal speed, which gives 2 whole revolutions per record (the third "
        "would end past the record's last sample and is dropped). Learning: the first "
        f"{FEMTO_LEARN_RECORDS} records, {2 * FEMTO_LEARN_RECORDS} revolutions — one reading of "
        "the paper's bench, covering the first ~20 minutes of the run. The reference is the "
        'RMS-doubling record. "Three records in a row" means three records of the copy: 50 s '
        "apart in most of the life, 10 s apart in the complete end of life. SOURCE.md's own "
        "check, with the median of the first tenth of the life as the early level, finds the "
        "RMS doubling of Bearing1_1 at record 1796; the early level here is the learning "
        "records', which include the run-in (higher RMS), hence a later record.",
        "",
        "**Cepstrum: n/a.** The cepstrum scores the difference between two gears' shaft-period "
        "quefrency peaks. A bearing rig has no gear pair, and bearing defect periods are "
        "non-integer fractions of a revolution that slip against the shaft (SOURCE.md adds that "
        "the classical defect frequencies did not match what was observed on this bench), so "
        "any teeth counts given to it would be invented; it is not run on the bearing data.",
        "",
        "**The TSA detectors on FEMTO.** They run without `teeth` (no gear), and what they "
        "average is not synchronous: a record holds 2 revolutions, the records are 10 s or "
        "more apart, and with no tacho each record starts at an unknown shaft angle, so the "
        "16-revolution TSA averages revolutions of 8 records at unrelated phases. Bearing "
        "defect frequencies are not shaft orders either, so a TSA would average them out "
        "even with a tacho. They are run to show what they do on such data, not as a test of "
        "gear diagnostics.",
    ],
    "cwru": [
        "**What it is.** Case Western Reserve University Bearing Data Center, drive-end "
        "accelerometer, 0 HP, 48 kHz (also the normal baseline, see `cwru_bearing/SOURCE.md`), "
        "1796 rpm; copied from the public GitHub repo `yyxyz/CaseWesternReserveUniversityData`. "
        "One normal baseline and seven single-point faults made by EDM in the drive-end "
        "bearing (SKF 6205): inner race (IR), ball (B) and outer race at 6 o'clock (OR), "
        "0.007–0.021 in.",
        "",
        f"**How it is run.** {CWRU_SAMPLES_PER_REV} samples per revolution at 1796 rpm. "
        f"Learning: the first {CWRU_LEARN_REVOLUTIONS} revolutions of `normal_0_97` (its first "
        "half); its other half is held out, then each fault file is scored whole. The files are "
        "replayed as one stream, so a windowed or filtered score's first revolutions of a file "
        "still remember the previous file (a few revolutions of each). Caveats from SOURCE.md: "
        "the normal and the fault records were not made with the same bearing installed, so "
        "part of any separation may be the set-up; the ball-fault records are weak (low "
        "kurtosis), and published benchmarks find many of them hard to diagnose; IR014 is only "
        "1.3 s long. Cepstrum: n/a, as for FEMTO. The TSA detectors run without `teeth`, on "
        "a continuous recording framed at the logged speed: bearing defect frequencies "
        "(BPFI 5.42×, BPFO 3.58× the shaft rate) are not shaft orders, so the 16-revolution "
        "TSA keeps about 1/16 of their power; what the TSA indicators see is what is "
        "synchronous with the shaft.",
    ],
    "spectraquest": [
        "**What it is.** A SpectraQuest Gearbox Fault Diagnostics Simulator recorded for NREL's "
        '"Gearbox Fault Diagnosis Data" (OpenEI 623), copied from the public GitHub repo '
        "`kokikwbt/predictive-maintenance` (see `spectraquest_gearbox/SOURCE.md`): for each load "
        "(0–80 %) one stationary recording labelled healthy (`h30hz*`) and one labelled broken "
        "tooth (`b30hz*`), four accelerometers (a1–a4). The sampling rate is not documented.",
        "",
        "**The label caveat (from SOURCE.md).** With standard indicators the files labelled "
        "*healthy* look *worse* than those labelled *broken* (higher kurtosis, higher residual "
        "after synchronous averaging); the labels may be swapped in the redistributed copies, "
        "or the two recordings may differ in set-up. The results below are therefore reported "
        "as **two-class separability**, without assuming which class should score higher, and "
        "nothing is tuned to the labels.",
        "",
        "**How it is run.** Each file is framed at its own period: the hunting period "
        "(autocorrelation peak near 2150 samples) over five, one pinion revolution, resampled to "
        f"{SQ_SAMPLES_PER_REV} samples. Teeth counts {SQ_PINION_TEETH}/{SQ_WHEEL_TEETH} as "
        f"SOURCE.md infers them; cepstrum window {SQ_CEPSTRUM_WINDOW} revolutions (one hunting "
        f"period). One case per load and channel: learning on the first {SQ_LEARN_REVOLUTIONS} "
        "revolutions of the healthy file, its rest held out, then the broken-tooth file scored "
        "whole.",
    ],
    "simulated": [
        "**What it is.** `gearwatch simulate`'s CETIM-like bench (20/21 teeth, 1200 samples per "
        "revolution, one 50-revolution reading a day for 12 days), seeds 0–9. Per seed four "
        "runs with the same noise: a tooth spall from day 6 that grows (with the bench's own "
        "slow gain drift, +0.1 %/day settling at +1.5 %); its healthy twin (same drift, no "
        "spall); and two healthy twins whose gain drifts slowly to +2 % and to −2 % (±1.8 % "
        "by day 12). Learning: day 1. This is where the detectors' expected behaviour is "
        "known exactly. The simulator has no load parameter that changes over days, so a "
        "slow load drift is not simulated (its load jitters ±2 % per revolution only).",
    ],
    "false_alarms": [
        "Every healthy stretch the evaluation has: per simulated run, its healthy days "
        "(days 2–5 before the spall, days 2–12 of each twin), pooled over the seeds; CWRU's "
        "held-out normal half; each FEMTO bearing's records before its RMS doubling; the "
        "held-out part of every SpectraQuest healthy file (pooled). The simulated stretches "
        "are certainly healthy. CWRU's and SpectraQuest's are held-out parts of the very "
        "recording learned on, so a flag there is a false alarm whatever the label is worth. "
        "The FEMTO stretches are healthy by the RMS rule only, and their last few hundred "
        "records already show the slow rise SOURCE.md describes, so flags there can be early "
        "warnings as much as false alarms. A day is 50 scored revolutions wherever they come "
        "from: a simulated day; 25 FEMTO records (about 21 min of the run, the copy's "
        "records being 50 s apart); CWRU's held-out half holds one day, each SpectraQuest "
        "held-out part two or three. The rate a detector reaches on *your* machine's healthy "
        "running is what matters: re-run `gearwatch compare` on a healthy stretch of your "
        "own before fixing f_m or pfa.",
    ],
    "scorecard": [
        "Every detector against the aims the evaluation was asked to judge, each a fixed "
        "rule: on a growing fault, a first sustained alarm no later than both `rms` and "
        "`kurtosis` (on the simulated spall for every seed, and on or after its onset; on "
        "both FEMTO bearings, the only real growing fault here, a bearing one, with the "
        "bearing louder than 0.9× its early level at the alarm, since a wearing bearing gets "
        "louder, and under half of the revolutions before the RMS doubling flagged, since a "
        "detector that flags most of the life cannot be said to have found the fault); under "
        "1 % of the revolutions flagged on every labelled-healthy stretch (the "
        "simulated ones, CWRU's and SpectraQuest's held-out parts of the recordings learned "
        "on); and no sustained alarm on any ±2 % gain-drift twin. A slow load drift is not "
        "tested (no data set here has one). Each detector runs at its own default threshold. "
        "The last column is context, not an aim: SpectraQuest's labels may be swapped, so "
        "there only a separation in either direction counts.",
    ],
    "reproduce": [
        "## Reproduce",
        "",
        "```",
        "pip install -e '.[plot]'",
        "gearwatch evaluate docs/evaluation   # all data sets, from the checkout",
        "gearwatch evaluate /tmp/eval --quick --only simulated,femto   # a smoke slice",
        "```",
        "",
        "The full run (18 detectors; 63 cases, 40 of them the simulated seed sweep) takes "
        "about one and a half to two minutes on two shared cores, most of it the replays; "
        "progress goes to stderr, one line per case. "
        "The data sets are read from `--data`, else `$GEARWATCH_SHARED_DATA`, else "
        "`../shared/data` from the current folder; each folder's `SOURCE.md` says where the "
        "files came from and under which terms.",
    ],
}

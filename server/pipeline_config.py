"""Which detectors an asset runs, with what parameters and learning length.

The same section is read by ``gearwatch replay --config`` and by the server's
per-asset pipelines, so an offline replay and the live server of one asset
compute the same thing::

    learn_revolutions: 50
    detectors:
      - optimal_filter                      # a registered name, default parameters
      - name: optimal_filter_relative       # an instance name (a metric label)
        plugin: optimal_filter
        params: {relative: true}
      - {plugin: cepstrum, params: {pinion_teeth: 20, wheel_teeth: 21}}
      - {plugin: rms, threshold: {policy: false_alarm, pfa: 0.001}}   # S_d's policy
      - {plugin: kurtosis, operating_bins: false}   # one baseline whatever the operating state
    sensor_faults: {clip_fraction: 0.01}    # or false; see gearwatch.server.sensor_faults
    operating_bins: {speed_rpm: [600, 1200, 1800], load: [25, 50, 75]}

``operating_bins`` (off by default) gives every detector one baseline per
operating bin (`gearwatch.server.operating_bins`); a detector entry may give
its own edges or opt out with ``operating_bins: false``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from gearwatch.common.config_file import ConfigError
from gearwatch.plugins.registry import check_name
from gearwatch.plugins.threshold import policy_from_config
from gearwatch.server.operating_bins import OperatingBins, parse_operating_bins
from gearwatch.server.sensor_faults import (
    DEFAULT_SENSOR_FAULTS,
    SensorFaultConfig,
    parse_sensor_faults,
)

__all__ = [
    "COMPARE_PIPELINE",
    "DEFAULT_PIPELINE",
    "PIPELINE_KEYS",
    "ConfigError",
    "DetectorSpec",
    "PipelineConfig",
    "parse_pipeline",
]


PIPELINE_KEYS = frozenset({"detectors", "learn_revolutions", "operating_bins", "sensor_faults"})
"""The keys of a pipeline section (server assets, replay's ``--config``)."""


@dataclass(frozen=True)
class DetectorSpec:
    """One detector instance: its label ``name``, the registered ``plugin``, its ``params``.

    ``threshold`` is the threshold policy's configuration
    (`gearwatch.plugins.policy_from_config` input, normalised: every option
    present), or None for the detector's default, the paper's max · f_m.
    ``operating_bins`` is the detector's own bin edges, False if it keeps one
    baseline whatever the pipeline's bins, or None to take the pipeline's.
    """

    name: str
    plugin: str
    params: Mapping[str, Any] = field(default_factory=dict)
    threshold: Mapping[str, Any] | None = None
    operating_bins: OperatingBins | Literal[False] | None = None


@dataclass(frozen=True)
class PipelineConfig:
    """The detectors of one asset, the healthy revolutions they learn on, the sensor checks.

    ``sensor_faults`` None runs no sensor-fault check (every revolution reaches
    the detectors). ``operating_bins`` None keeps one baseline per detector;
    bins give each detector that does not opt out one baseline per bin.
    """

    detectors: tuple[DetectorSpec, ...]
    learn_revolutions: int = 50
    sensor_faults: SensorFaultConfig | None = DEFAULT_SENSOR_FAULTS
    operating_bins: OperatingBins | None = None

    def bins_for(self, spec: DetectorSpec) -> OperatingBins | None:
        """The bins ``spec`` keeps a baseline per: its own, none, or the pipeline's."""
        if spec.operating_bins is False:
            return None
        return spec.operating_bins or self.operating_bins


DEFAULT_PIPELINE = PipelineConfig(
    detectors=(
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("gear_health", "gear_health"),
    )
)
"""The default pipeline: the optimal filter and ``gear_health``, the two detectors that page.

The optimal filter is the default detector: the paper's method, and what the
shipped ``GearToothFault`` alert and the C_dd dashboards were written for.
``gear_health`` runs beside it with its default parameters (``teeth: auto``:
the tooth count read from the first learning window's TSA, or the indicators
that need none when it shows no clear mesh): the fused TSA indicators a
gear-diagnostics engineer expects, and a score that told the recorded
SpectraQuest faults apart where the plain optimal filter did not
(``docs/evaluation``). The alert pages on either, naming the detector.

**Why not the paper's baselines.** Kurtosis and the synchronous cepstrum are
what the paper compares the optimal filter *against*: the shipped rules never
page on them, and on the simulated spall the cepstrum raised no sustained
alarm on any seed (``docs/evaluation``). Every asset would pay for them all the
same, out of the server's budget of 20,000 revolutions per core second (50 µs
a revolution for everything, gRPC and the commit included, ≈ 25 µs of it for
the detectors). At 1,200 samples and 16 revolutions a call
(``benchmarks/bench_detectors.py``) the optimal filter costs ≈ 10 µs a
revolution and ``gear_health`` ≈ 15 µs, against ≈ 20 µs for the cepstrum (the
FFT of a 4-revolution window at every revolution) and ≈ 5 µs for kurtosis: the
four together measured 68 µs a revolution, these two 31 µs in the same run on
a loaded machine. The cepstrum also carries the window of its last 3
revolutions, new at every batch: 19 kB written per batch, where issue #12
budgets 2 kB. Both stay registered and run wherever they are asked for: in
``gearwatch compare`` (`COMPARE_PIPELINE`), in a replay, or in a server
pipeline that lists them (``detectors: [optimal_filter, gear_health,
kurtosis, cepstrum]``).
"""

COMPARE_PIPELINE = PipelineConfig(
    detectors=(
        DetectorSpec("optimal_filter", "optimal_filter"),
        DetectorSpec("optimal_filter_relative", "optimal_filter", {"relative": True}),
        DetectorSpec("kurtosis", "kurtosis"),
        DetectorSpec("cepstrum", "cepstrum"),
        DetectorSpec("rms", "rms"),
        DetectorSpec("gear_health", "gear_health"),
        DetectorSpec("fm4", "fm4"),
    )
)
"""What ``gearwatch compare`` runs by default: both optimal-filter scores, the baselines
(kurtosis, cepstrum and the plain level rule RMS), ``gear_health`` and FM4."""


def _detector_spec(item: Any, where: str) -> DetectorSpec:
    if isinstance(item, str):
        item = {"plugin": item}
    if not isinstance(item, Mapping):
        raise ConfigError(f"{where}: expected a detector name or a mapping, got {item!r}")
    unknown = set(item) - {"name", "plugin", "params", "threshold", "operating_bins"}
    if unknown:
        raise ConfigError(
            f"{where}: unknown keys {sorted(unknown, key=str)} "
            "(expected name, plugin, params, threshold, operating_bins)"
        )
    plugin = item.get("plugin", item.get("name"))
    if plugin is None:
        raise ConfigError(f"{where}: 'plugin' is required")
    name = item.get("name", plugin)
    params = item.get("params") or {}
    if not isinstance(params, Mapping):
        raise ConfigError(f"{where}.params: expected a mapping, got {params!r}")
    try:
        check_name(name)
        check_name(plugin)
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    threshold = None
    if item.get("threshold") is not None:
        try:
            threshold = policy_from_config(item["threshold"]).config()
        except ValueError as exc:
            raise ConfigError(f"{where}.threshold: {exc}") from None
    bins: OperatingBins | Literal[False] | None = None
    if "operating_bins" in item:
        bins = _operating_bins(item["operating_bins"], f"{where}.operating_bins") or False
    return DetectorSpec(
        name=name, plugin=plugin, params=dict(params), threshold=threshold, operating_bins=bins
    )


def _operating_bins(data: Any, where: str) -> OperatingBins | None:
    try:
        return parse_operating_bins(data)
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def parse_pipeline(
    data: Any, where: str, default: PipelineConfig = DEFAULT_PIPELINE
) -> PipelineConfig:
    """Parse a pipeline mapping; missing keys take their values from ``default``.

    Parameters
    ----------
    data : mapping or None
        The YAML section.
    where : str
        ``FILE: key`` prefix for error messages.
    default : PipelineConfig
        Values for keys the section leaves out.
    """
    if data is None:
        return default
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    unknown = set(data) - PIPELINE_KEYS
    if unknown:
        raise ConfigError(
            f"{where}: unknown keys {sorted(unknown, key=str)} "
            f"(expected {', '.join(sorted(PIPELINE_KEYS))})"
        )
    learn = data.get("learn_revolutions", default.learn_revolutions)
    if isinstance(learn, bool) or not isinstance(learn, int) or learn < 1:
        raise ConfigError(f"{where}.learn_revolutions: expected a positive integer, got {learn!r}")
    detectors = default.detectors
    if "detectors" in data:
        items = data["detectors"]
        if not isinstance(items, list) or not items:
            raise ConfigError(f"{where}.detectors: expected a non-empty list")
        detectors = tuple(
            _detector_spec(item, f"{where}.detectors[{i}]") for i, item in enumerate(items)
        )
        names = [d.name for d in detectors]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ConfigError(f"{where}.detectors: names used twice: {duplicates}")
    faults = default.sensor_faults
    if "sensor_faults" in data:
        try:
            faults = parse_sensor_faults(data["sensor_faults"])
        except ValueError as exc:
            raise ConfigError(f"{where}.sensor_faults: {exc}") from None
    bins = default.operating_bins
    if "operating_bins" in data:
        bins = _operating_bins(data["operating_bins"], f"{where}.operating_bins")
    return PipelineConfig(
        detectors=detectors, learn_revolutions=learn, sensor_faults=faults, operating_bins=bins
    )

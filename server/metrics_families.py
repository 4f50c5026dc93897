"""The per-asset metric families: names, help texts, labels, and which samples an asset has.

A served asset has every known label set from the start: each
``gearwatch_frames_rejected_total`` reason (`RejectReason`), each
``gearwatch_frames_dropped_total`` reason (``gearwatch.v1.Gap.Reason``) and
each sensor-fault kind at 0 until it first happens, as exporters do, so
``rate()`` and the alerts see the first one. An asset that is only reserved
by a Hello (``hidden``) has no sample at all.
"""

from __future__ import annotations

import functools
import math

from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, Metric

from gearwatch.server.frames import RejectReason, split_channel_key
from gearwatch.server.gaps import GAP_REASONS
from gearwatch.server.metrics_text import headers
from gearwatch.server.metrics_values import AssetValues, DetectorValues
from gearwatch.server.operating_bins import UNKNOWN_BIN
from gearwatch.server.sensor_faults import SensorFault

__all__ = ["REJECT_REASONS", "AssetFamilies", "asset_headers"]

REJECT_REASONS = tuple(reason.value for reason in RejectReason)
"""Every ``reason`` of ``gearwatch_frames_rejected_total``."""


def _add(family: Metric, labels: dict[str, str], value: float) -> None:
    """One sample of ``family`` with these labels (a channel's carry one more than the family's)."""
    name = f"{family.name}_total" if family.type == "counter" else family.name
    family.add_sample(name, labels, value)


@functools.cache
def asset_headers() -> list[tuple[str, str]]:
    """Every per-asset family's header, in exposition order (the same for every scrape)."""
    return headers(AssetFamilies().all())


class AssetFamilies:
    """The per-asset families of one scrape (or of one asset's rendering), filled asset by asset."""

    def __init__(self) -> None:
        det = ["asset", "detector"]
        self.cdd = GaugeMetricFamily(
            "gearwatch_cdd", "Decision C_dd of the last revolution (1 = fault).", labels=det
        )
        self.score = GaugeMetricFamily(
            "gearwatch_score", "The detector's score of the last revolution.", labels=det
        )
        self.residual_variance = GaugeMetricFamily(
            "gearwatch_residual_variance",
            "Residual variance sigma_r^2 of the last revolution (detectors that report it).",
            labels=det,
        )
        self.threshold = GaugeMetricFamily(
            "gearwatch_threshold", "Threshold S_d the score is held against.", labels=det
        )
        self.severity = GaugeMetricFamily(
            "gearwatch_severity_ratio",
            "Health index of the last revolution: 0 healthy, 0.75 warning, 1 alarm (C_dd = 1).",
            labels=det,
        )
        self.learning = GaugeMetricFamily(
            "gearwatch_learning_progress_ratio",
            "Fraction of the learning period done (1 = monitoring).",
            labels=det,
        )
        self.last_timestamp = GaugeMetricFamily(
            "gearwatch_last_revolution_timestamp_seconds",
            "Unix time of the asset's last processed revolution.",
            labels=["asset"],
        )
        self.revolutions = CounterMetricFamily(
            "gearwatch_revolutions_total",
            "Revolutions processed over the asset's life (persisted).",
            labels=["asset"],
        )
        self.flagged = CounterMetricFamily(
            "gearwatch_revolutions_flagged_total",
            "Monitored revolutions with C_dd = 1 since the server started.",
            labels=det,
        )
        self.rejected = CounterMetricFamily(
            "gearwatch_frames_rejected_total",
            "Frames rejected by the server, by reason.",
            labels=["asset", "reason"],
        )
        self.errors = CounterMetricFamily(
            "gearwatch_detector_errors_total",
            "Blocks a detector failed on (isolated and logged).",
            labels=det,
        )
        self.dropped = CounterMetricFamily(
            "gearwatch_frames_dropped_total",
            "Frames lost before reaching the server (agent buffer full, gap), by reason.",
            labels=["asset", "reason"],
        )
        self.sensor_faults = CounterMetricFamily(
            "gearwatch_sensor_faults_total",
            "Revolutions kept from the detectors for a sensor fault since the server started.",
            labels=["asset", "kind"],
        )
        self.connected = GaugeMetricFamily(
            "gearwatch_asset_connected",
            "1 while the asset has a live agent stream, 0 otherwise.",
            labels=["asset"],
        )
        binned = [*det, "bin"]
        self.bin_active = GaugeMetricFamily(
            "gearwatch_operating_bin_active",
            "1 for the operating bin of the detector's last revolution, 0 for its other bins.",
            labels=binned,
        )
        self.bin_learning = GaugeMetricFamily(
            "gearwatch_operating_bin_learning_progress_ratio",
            "Fraction of an operating bin's learning period done (1 = the bin monitors).",
            labels=binned,
        )
        self.bin_revolutions = CounterMetricFamily(
            "gearwatch_operating_bin_revolutions_total",
            "Revolutions routed to an operating bin since the server started (unknown: no "
            "speed or load where the bins need one; never scored).",
            labels=binned,
        )

    def add_asset(self, asset: str, values: AssetValues) -> None:
        """Add one asset's samples; a served one has every known label set, at 0 if need be.

        ``asset`` is a board key: an asset id, or ``ASSET#CHANNEL`` for a
        non-default channel (`gearwatch.server.frames.channel_key`), whose
        per-detector, revolution and sensor-fault series carry
        ``channel="CHANNEL"``; the asset-level series (connection, last
        revolution time, rejected and dropped frames) are the asset's own.
        """
        if values.hidden:
            return
        name, channel = split_channel_key(asset)
        if channel:
            if values.served:
                self._add_channel({"asset": name, "channel": channel}, values)
            return
        rejected, dropped = values.rejected, values.dropped
        if values.served:  # every reason from the start, so rate() and alerts see the first
            rejected = {**dict.fromkeys(REJECT_REASONS, 0), **rejected}
            dropped = {**dict.fromkeys(GAP_REASONS.values(), 0), **dropped}
        for reason, count in sorted(rejected.items()):
            self.rejected.add_metric([asset, reason], count)
        for reason, count in sorted(dropped.items()):
            self.dropped.add_metric([asset, reason], count)
        if not values.served:
            return
        self.connected.add_metric([asset], 1 if values.connected else 0)
        if values.last_timestamp is not None:
            self.last_timestamp.add_metric([asset], values.last_timestamp)
        self._add_channel({"asset": asset}, values)

    def _add_channel(self, labels: dict[str, str], values: AssetValues) -> None:
        """One channel's revolutions, detectors and sensor faults under ``labels``."""
        _add(self.revolutions, labels, values.revolutions)
        for detector, d in values.detectors.items():
            self._add_detector({**labels, "detector": detector}, d)
        for kind in SensorFault:  # every kind from the start, so rate() sees the first one
            count = values.sensor_faults.get(kind.value, 0)
            _add(self.sensor_faults, {**labels, "kind": kind.value}, count)

    def _add_detector(self, labels: dict[str, str], d: DetectorValues) -> None:
        _add(self.cdd, labels, d.cdd)
        _add(self.learning, labels, d.learning_progress)
        _add(self.flagged, labels, d.flagged)
        _add(self.errors, labels, d.errors)
        if not math.isnan(d.score):
            _add(self.score, labels, d.score)
        if not math.isnan(d.threshold):
            _add(self.threshold, labels, d.threshold)
        if not math.isnan(d.severity):
            _add(self.severity, labels, d.severity)
        if d.residual_variance is not None and not math.isnan(d.residual_variance):
            _add(self.residual_variance, labels, d.residual_variance)
        for label, b in (d.bins or {}).items():
            binned = {**labels, "bin": label}
            _add(self.bin_active, binned, 1 if label == d.active_bin else 0)
            _add(self.bin_revolutions, binned, b.revolutions)
            if label != UNKNOWN_BIN:
                _add(self.bin_learning, binned, b.learning_progress)

    def all(self) -> list[Metric]:
        """Every family, in exposition order."""
        return [
            self.cdd,
            self.score,
            self.residual_variance,
            self.threshold,
            self.severity,
            self.learning,
            self.last_timestamp,
            self.connected,
            self.revolutions,
            self.flagged,
            self.rejected,
            self.errors,
            self.dropped,
            self.sensor_faults,
            self.bin_active,
            self.bin_learning,
            self.bin_revolutions,
        ]

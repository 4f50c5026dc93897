"""A source's vibration channels: which inputs are an asset's sensors, and their channel ids.

An asset may carry several accelerometers (a test rig's four, the drive and
non-drive ends of a gearbox). A source with several inputs names the ones
that are vibration in one of two ways, the same for every source that has
several inputs (``stdin``, ``pipe``, ``soundcard``, ``daqmx``):

``channel: 2``
    One sensor: input 2 is the asset's default channel, as before channels
    existed (its frames carry no channel; its series no ``channel`` label).
``channel: [0, 2, 3]``
    Several sensors, named after their inputs: ``ch0``, ``ch2``, ``ch3``.
``vibration_channels: [{name: drive_end, column: 0}, {name: nde, column: 2}]``
    Several sensors with names of their own (the ``channel`` metric label).

Channel ids are 1 to 32 letters, digits and ``._-``, starting with a letter or
digit (the server's rule, ``gearwatch.server.frames.check_channel_id``; the
server caps an asset at ``asset_budget.max_channels``, 16 by default). Every
channel is cut at the same revolution boundaries as the first (the same tacho
or encoder cut) and sent as one frame per channel per revolution
(`gearwatch.agent.sources.RevolutionBlock.more_channels`).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gearwatch.agent.source_plugins.schema import OptionError
from gearwatch.agent.stream_framing import Cut, StreamCutter

__all__ = [
    "CHANNEL_ID_RULE",
    "MAX_CHANNELS",
    "ChannelCut",
    "ChannelCutter",
    "LoadedCut",
    "LoadedCutter",
    "VibrationChannel",
    "is_channel_id",
    "vibration_channels",
]

CHANNEL_ID_RULE = "1 to 32 letters, digits and '._-', starting with a letter or digit"
_CHANNEL_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,31}")

MAX_CHANNELS = 64
"""Vibration channels one source may name: four times the server's default cap.

The server refuses an asset's channels past its own ``asset_budget.max_channels``
(16 by default, at most 1,024) frame by frame; the agent's bound is only to
catch a runaway list in a config, since a server may be configured higher.
"""


def is_channel_id(name: object) -> bool:
    """Whether ``name`` is a valid non-default channel id (`CHANNEL_ID_RULE`).

    >>> is_channel_id("drive_end"), is_channel_id("-x"), is_channel_id("")
    (True, False, False)
    """
    return isinstance(name, str) and _CHANNEL_ID.fullmatch(name) is not None


@dataclass(frozen=True)
class VibrationChannel:
    """One vibration input: its channel id ("" for the default channel) and its input index."""

    name: str
    column: int


def _named(items: Sequence[Any], key: str) -> list[VibrationChannel]:
    channels = []
    for i, item in enumerate(items):
        if not isinstance(item, Mapping) or set(item) != {"name", "column"}:
            raise OptionError(key, f"a list of {{name: ID, column: N}} (item {i} is {item!r})")
        name, column = item["name"], item["column"]
        if not isinstance(column, int) or isinstance(column, bool) or column < 0:
            raise OptionError(key, f"item {i}: a column that is an integer >= 0, got {column!r}")
        if not is_channel_id(name):
            raise OptionError(key, f"item {i}: a name of {CHANNEL_ID_RULE}, got {name!r}")
        channels.append(VibrationChannel(name, column))
    return channels


def vibration_channels(
    channel: int | Sequence[int],
    named: Sequence[Any] | None,
    *,
    inputs: int,
    taken: Mapping[str, int | None] | None = None,
    inputs_name: str = "channels",
) -> tuple[VibrationChannel, ...]:
    """The vibration channels a source's ``channel`` and ``vibration_channels`` keys give.

    Parameters
    ----------
    channel : int or sequence of int
        The ``channel`` key: one input (the default channel) or several
        (named ``ch<N>``).
    named : sequence of mappings or None
        The ``vibration_channels`` key, ``{name, column}`` each; given, it
        replaces ``channel`` (which must then be left at its default 0).
    inputs : int
        Inputs the source has; every column must be below it.
    taken : mapping or None
        Other keys' inputs (``tacho_channel``, ``load_channel``): no vibration
        channel may use one.
    inputs_name : str
        What the inputs are called in an error ("channels", "inputs").

    Raises
    ------
    OptionError
        Naming the key and what was expected.

    Examples
    --------
    >>> vibration_channels(1, None, inputs=2)
    (VibrationChannel(name='', column=1),)
    >>> [c.name for c in vibration_channels([0, 2], None, inputs=3)]
    ['ch0', 'ch2']
    >>> vibration_channels(0, [{"name": "de", "column": 1}], inputs=2)
    (VibrationChannel(name='de', column=1),)
    """
    key = "vibration_channels" if named is not None else "channel"
    if named is not None:
        if channel != 0:
            raise OptionError("vibration_channels", "no value with a channel key (one or other)")
        found = _named(named, key)
    elif isinstance(channel, int):
        found = [VibrationChannel("", channel)]
    else:
        found = [VibrationChannel(f"ch{c}", c) for c in channel]
        if any(not isinstance(c, int) or c < 0 for c in channel):
            raise OptionError(key, f"integers >= 0, got {list(channel)}")
    if not found:
        raise OptionError(key, "at least one channel")
    if len(found) > MAX_CHANNELS:
        raise OptionError(key, f"at most {MAX_CHANNELS} channels, got {len(found)}")
    columns = [c.column for c in found]
    names = [c.name for c in found]
    if len(set(columns)) != len(columns) or len(set(names)) != len(names):
        raise OptionError(key, f"channels of different inputs and names, got {columns}")
    for c in found:
        if c.column >= inputs:
            if inputs_name == "channels":
                raise OptionError(key, f"a channel below channels ({inputs})")
            raise OptionError(key, f"an input below {inputs}")
    for other, column in (taken or {}).items():
        if column is not None and column in columns:
            raise OptionError(other, "another channel than the vibration's")
    return tuple(found)


@dataclass(frozen=True)
class ChannelCut:
    """The revolutions one piece of the stream completes, on every vibration channel.

    ``cut`` is the first channel's (with the speeds, if measured); ``more`` the
    others' rows over the same revolutions, by channel id.
    """

    cut: Cut
    more: tuple[tuple[str, NDArray[np.float64]], ...] = ()

    def __len__(self) -> int:
        return len(self.cut)

    def finite(self) -> NDArray[np.bool_]:
        """The revolutions whose samples are finite on every channel."""
        ok = np.isfinite(self.cut.rows).all(axis=1)
        for _, rows in self.more:
            ok &= np.isfinite(rows).all(axis=1)
        return np.asarray(ok)

    def select(self, keep: NDArray[np.bool_] | slice) -> ChannelCut:
        """The same revolutions of every channel (a mask or a slice of them)."""
        speeds = self.cut.speeds_rpm
        return ChannelCut(
            Cut(self.cut.rows[keep], None if speeds is None else speeds[keep]),
            tuple((name, rows[keep]) for name, rows in self.more),
        )


class ChannelCutter:
    """Cuts every vibration channel of a frame stream at the same revolution boundaries.

    One cutter per channel, all built alike and fed the same tacho (or none):
    the boundaries depend only on the sample count and the pulse, never on a
    channel's values, so every channel gives the same revolutions. A count
    that differs is a bug, raised rather than sent misaligned.

    Parameters
    ----------
    channels : sequence of VibrationChannel
        The vibration channels, the first one the block's own.
    new_cutter : callable
        A fresh `StreamCutter`, called once per channel.
    """

    def __init__(
        self, channels: Sequence[VibrationChannel], new_cutter: Callable[[], StreamCutter]
    ) -> None:
        self.channels = tuple(channels)
        self._cutters = [new_cutter() for _ in self.channels]

    @property
    def dropped_samples(self) -> int:
        """Samples of the first channel in no revolution so far (as every channel's)."""
        return self._cutters[0].dropped_samples

    def push(self, frames: NDArray[np.float64], tacho: NDArray[np.float64] | None) -> ChannelCut:
        """Cut the next frames (one row per sampling instant, one column per input)."""
        return self._joined(
            [
                c.push(frames[:, ch.column], tacho)
                for c, ch in zip(self._cutters, self.channels, strict=True)
            ]
        )

    def finish(self) -> ChannelCut:
        """The stream ended: what every channel can still cut."""
        return self._joined([c.finish() for c in self._cutters])

    def _joined(self, cuts: list[Cut]) -> ChannelCut:
        counts = {len(c) for c in cuts}
        if len(counts) > 1:
            raise RuntimeError(
                f"vibration channels cut into different numbers of revolutions: {counts}"
            )
        more = tuple((ch.name, c.rows) for ch, c in zip(self.channels[1:], cuts[1:], strict=True))
        return ChannelCut(cuts[0], more)


LoadedCut = tuple[ChannelCut, NDArray[np.float64] | None]
"""Revolutions on every vibration channel, and each one's mean load (None: no load channel)."""


class LoadedCutter:
    """The vibration channels' cutter and the load channel's, fed the same frames and tacho.

    One for every source that reads a load column beside the vibration (the
    stdin and pipe sources, the sound card, NI-DAQmx).

    Both are built by the same factory, and the boundaries depend only on the
    sample count and the pulse: they cut the same revolutions, and a count
    that differs is a bug, raised rather than sent misaligned.
    """

    def __init__(
        self, vibration: ChannelCutter, column: int | None, load: StreamCutter | None
    ) -> None:
        self.vibration = vibration
        self._column = column
        self._load = load

    def push(self, frames: NDArray[np.float64], tacho: NDArray[np.float64] | None) -> LoadedCut:
        """Cut the next frames on every channel."""
        cut = self.vibration.push(frames, tacho)
        if self._load is None or self._column is None:
            return cut, None
        return self._joined(cut, self._load.push(frames[:, self._column], tacho))

    def finish(self) -> LoadedCut:
        """The device stopped: what every channel can still cut."""
        cut = self.vibration.finish()
        if self._load is None:
            return cut, None
        return self._joined(cut, self._load.finish())

    @staticmethod
    def _joined(cut: ChannelCut, load: Cut) -> LoadedCut:
        if len(load) != len(cut):
            raise RuntimeError(
                f"the load channel cut {len(load)} revolutions, the vibration {len(cut)}"
            )
        return cut, np.asarray(load.rows.mean(axis=1), dtype=np.float64)

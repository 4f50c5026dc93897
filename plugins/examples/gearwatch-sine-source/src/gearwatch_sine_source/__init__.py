"""An example third-party gearwatch source: a synthetic gear-mesh tone, revolution by revolution.

It shows the whole of what a source plugin needs: an options schema (a
frozen dataclass: its fields are the keys of the agent's ``source:``
section, checked before the factory runs), a source (a ``samples_per_rev``
and a ``blocks()`` generator of `RevolutionBlock`), a factory, a hook
implementation that registers them, and an entry point in the ``gearwatch``
group (pyproject.toml).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from gearwatch.agent.source_plugins import (
    OptionError,
    Pacer,
    RevolutionBlock,
    SourceContext,
    SourceRegistry,
    bounds,
    hookimpl,
)


@dataclass(frozen=True, kw_only=True)
class SineOptions:
    """The keys of ``source: {type: sine, ...}``."""

    order: float = field(default=20.0, metadata=bounds(above=0, help="cycles per revolution"))
    amplitude: float = field(default=1.0, metadata=bounds(above=0, help="tone amplitude"))
    noise: float = field(default=0.1, metadata=bounds(minimum=0, help="noise RMS"))
    max_revolutions: int | None = field(default=None, metadata=bounds(minimum=1))
    rate: float | None = field(default=None, metadata=bounds(above=0, help="revolutions/s"))
    seed: int = 0

    def __post_init__(self) -> None:
        if self.noise > 10 * self.amplitude:
            raise OptionError("noise", "at most 10 × amplitude (the tone would be lost)")


class SineSource:
    """Revolutions of ``amplitude · sin(2π · order · θ)`` plus white noise."""

    def __init__(self, options: SineOptions, samples_per_rev: int, rpm: float | None) -> None:
        self._options = options
        self.samples_per_rev = samples_per_rev
        self._rpm = rpm
        self._pacer = Pacer(options.rate)
        self._rng = np.random.default_rng(options.seed)

    def blocks(self) -> Iterator[RevolutionBlock]:
        """Blocks of revolutions until ``max_revolutions`` (for ever without it)."""
        opts, made = self._options, 0
        angle = np.arange(self.samples_per_rev) / self.samples_per_rev
        tone = opts.amplitude * np.sin(2 * np.pi * opts.order * angle)
        while opts.max_revolutions is None or made < opts.max_revolutions:
            count = self._pacer.block_size
            if opts.max_revolutions is not None:
                count = min(count, opts.max_revolutions - made)
            noise = opts.noise * self._rng.standard_normal((count, self.samples_per_rev))
            yield RevolutionBlock(tone + noise, self._pacer.stamp(count), self._rpm)
            made += count


def sine_source(options: SineOptions, context: SourceContext) -> SineSource:
    """The factory: checked options and the framing in, a source out."""
    return SineSource(options, context.framing.samples_per_rev, context.framing.rpm)


@hookimpl
def gearwatch_register_sources(register: SourceRegistry) -> None:
    """Register ``sine``."""
    register(
        "sine", sine_source, options=SineOptions, description="a synthetic mesh tone (example)"
    )

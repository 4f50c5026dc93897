"""The source hook, the agent's ``hookimpl`` marker, and what a registration records.

Sources are found like detectors: through the ``gearwatch`` entry-point group
and pluggy, with a registration hook that runs once when the agent starts and
hands out source factories (nothing of pluggy on the per-revolution path).
The agent cannot import the server's plugin host (its layer stops at
``common`` and ``v1``), so the source hook is specified here.

One entry point may serve both hosts: the server's host loads every plugin
of the group too, and would refuse a hook it does not specify. The agent's
`hookimpl` therefore marks its implementations ``optionalhook``: the server
passes over ``gearwatch_register_sources``, and a package that ships only a
source is not reported broken by ``gearwatch plugins``.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import pluggy

from gearwatch.agent.config import ConfigError, FramingConfig
from gearwatch.agent.sources import Source

__all__ = [
    "PROJECT",
    "SourceContext",
    "SourceFactory",
    "SourceRegistration",
    "SourceRegistry",
    "SourceSpec",
    "check_source_name",
    "hookimpl",
]

PROJECT = "gearwatch"
"""The PluginManager's project name, the hook markers' and the entry-point group's."""

_F = TypeVar("_F", bound=Callable[..., Any])
_spec = pluggy.HookspecMarker(PROJECT)
_impl = pluggy.HookimplMarker(PROJECT)
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def hookimpl(function: _F) -> _F:
    """Mark ``gearwatch_register_sources`` in a plugin module (optional to hosts that lack it)."""
    marked: _F = _impl(function, optionalhook=True)
    return marked


@dataclass(frozen=True)
class SourceContext:
    """What a source factory gets besides its options: the framing and where they came from.

    Attributes
    ----------
    name : str
        The ``source.type`` being built.
    framing : FramingConfig
        Samples per revolution (every block must have that many columns) and,
        for time-sampled input, the sampling rate and nominal speed.
    origin : str
        The configuration file (or ``command line``), for errors.
    """

    name: str
    framing: FramingConfig
    origin: str

    def error(self, key: str, expected: str) -> ConfigError:
        """A `ConfigError` naming the file and the dotted key (``framing.fs``, ``source.x``)."""
        dotted = key if "." in key else f"source.{key}"
        return ConfigError(f"{self.origin}: {dotted}: expected {expected} (source {self.name})")


SourceFactory = Callable[[Any, SourceContext], Source]
"""Builds a source from its checked options (an instance of its schema) and the context."""


@dataclass(frozen=True)
class SourceRegistration:
    """One registered source: name, factory, options schema, description and origin."""

    name: str
    factory: SourceFactory
    options: type[Any]
    description: str
    origin: str
    """``built-in`` or ``entry point <dist>==<version>`` (or ``plugin <name>`` in-process)."""


class SourceRegistry(Protocol):
    """The ``register`` argument of ``gearwatch_register_sources``."""

    def __call__(
        self,
        name: str,
        factory: SourceFactory,
        *,
        options: type[Any] = ...,
        description: str = "",
    ) -> None:
        """Register ``factory`` as ``source.type: name`` with its options schema (a dataclass)."""
        ...


def check_source_name(name: Any) -> str:
    """Return ``name`` if it can be a ``source.type`` (lower case, digits, ``_``), else raise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(
            f"source name {name!r} must be lower case letters, digits and underscores, "
            "starting with a letter"
        )
    return name


class SourceSpec:
    """Hooks the agent calls (or knows of) in plugins of the ``gearwatch`` group."""

    @_spec
    def gearwatch_register_sources(self, register: SourceRegistry) -> None:
        """Register source factories: ``register("name", factory, options=Schema)``.

        ``options`` is a frozen dataclass whose fields are the keys of the
        ``source:`` section (`gearwatch.agent.source_plugins.schema`); the
        factory receives an instance, checked, and a `SourceContext`, and
        returns a `~gearwatch.agent.sources.Source`. It raises `ConfigError`
        (e.g. ``context.error("framing.fs", ...)``) for what the schema cannot
        check.
        """

    @_spec
    def gearwatch_register_detectors(self, register: Any) -> None:
        """The server's detector hook, declared so a detector plugin is not taken for broken.

        The agent never calls it.
        """

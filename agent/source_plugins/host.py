"""The agent's plugin host: finds source plugins with pluggy and builds the configured source.

The built-in sources are a plugin module (`gearwatch.agent.source_plugins.builtin`)
registered through the same hook as a third-party package found through the
``gearwatch`` entry-point group. The environment variables are the server's:
``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD=1`` keeps to the built-ins,
``GEARWATCH_DISABLE_PLUGINS=a,b`` blocks the plugins (entry-point names)
``a`` and ``b`` (``gearwatch.builtin_sources`` names the built-ins).

Detector plugins share the group; the agent imports them too (it cannot tell
a module's hooks without importing it) and passes over those that register
no source. One broken plugin does not stop the others: it is skipped, logged,
listed by `SourceHost.broken`, and named when the configured source type is
not found.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from gearwatch.agent.config import ConfigError, FramingConfig, SourceConfig
from gearwatch.agent.source_plugins import builtin
from gearwatch.agent.source_plugins.hookspec import (
    PROJECT,
    SourceContext,
    SourceFactory,
    SourceRegistration,
    SourceSpec,
    check_source_name,
)
from gearwatch.agent.source_plugins.schema import NoOptions, check_schema, read_options
from gearwatch.agent.sources import Source
from gearwatch.common.plugin_loading import AUTOLOAD_ENV, DISABLE_ENV, IsolatedPlugins

__all__ = [
    "AUTOLOAD_ENV",
    "BUILTIN_PLUGIN",
    "DISABLE_ENV",
    "BrokenSourcePlugin",
    "SourceHost",
    "build_source",
]

BUILTIN_PLUGIN = "gearwatch.builtin_sources"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BrokenSourcePlugin:
    """A plugin that was skipped: its name, where it came from, and why (one line)."""

    name: str
    origin: str
    reason: str


class _Collector:
    """The ``register`` handed to one plugin: checks each registration, keeps them apart."""

    def __init__(self, origin: str, taken: Mapping[str, SourceRegistration]) -> None:
        self._origin = origin
        self._taken = taken
        self.found: dict[str, SourceRegistration] = {}

    def __call__(
        self,
        name: str,
        factory: SourceFactory,
        *,
        options: type[Any] = NoOptions,
        description: str = "",
    ) -> None:
        check_source_name(name)
        if not callable(factory):
            raise TypeError(f"factory for source {name!r} is not callable")
        check_schema(options)
        taken = self._taken.get(name) or self.found.get(name)
        if taken is not None:
            raise ValueError(
                f"source {name!r} is registered twice: by {taken.origin} and by {self._origin}"
            )
        self.found[name] = SourceRegistration(name, factory, options, description, self._origin)


class SourceHost:
    """Owns the agent's PluginManager; one typed method per hook, so nothing calls ``pm.hook``.

    Parameters
    ----------
    autoload : bool or None
        Load plugins of the ``gearwatch`` entry-point group; ``None``: unless
        ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD`` is set.
    extra_plugins : iterable of modules or objects
        Plugins registered in-process (tests, embedding applications).
    disabled : iterable of str or None
        Plugin names to block; ``None`` reads ``GEARWATCH_DISABLE_PLUGINS``.
    """

    def __init__(
        self,
        *,
        autoload: bool | None = None,
        extra_plugins: Iterable[object] = (),
        disabled: Iterable[str] | None = None,
    ) -> None:
        self._broken: list[BrokenSourcePlugin] = []
        self._plugins = IsolatedPlugins(
            PROJECT,
            SourceSpec,
            builtin=builtin,
            builtin_name=BUILTIN_PLUGIN,
            skipped=self._skip,
            autoload=autoload,
            extra_plugins=extra_plugins,
            disabled=disabled,
        )
        self._disabled = self._plugins.disabled
        self._registrations: dict[str, SourceRegistration] = {}
        self._plugins.call_each("gearwatch_register_sources", self._register_for)

    def _skip(self, name: str, origin: str, reason: str) -> None:
        self._broken.append(BrokenSourcePlugin(name, origin, reason))
        log.info("plugin %s (%s) skipped by the agent: %s", name, origin, reason)

    def _register_for(self, origin: str) -> tuple[_Collector, Callable[[], None]]:
        """The ``register`` one plugin gets, and what keeps its sources if its hook returned."""
        collector = _Collector(origin, self._registrations)
        return collector, lambda: self._registrations.update(collector.found)

    def registrations(self) -> list[SourceRegistration]:
        """Every registered source, sorted by name."""
        return [self._registrations[name] for name in sorted(self._registrations)]

    def names(self) -> list[str]:
        """The registered ``source.type`` names, sorted."""
        return sorted(self._registrations)

    def broken(self) -> list[BrokenSourcePlugin]:
        """The plugins skipped, in the order found."""
        return list(self._broken)

    def disabled(self) -> list[str]:
        """The plugin names blocked, sorted."""
        return list(self._disabled)

    def build(self, config: SourceConfig, framing: FramingConfig) -> Source:
        """Build the configured source; `ConfigError` names the file and key if it cannot be."""
        registration = self._registrations.get(config.type)
        if registration is None:
            raise ConfigError(self._unknown(config))
        options = read_options(registration.options, config.options, origin=config.origin)
        context = SourceContext(config.type, framing, config.origin)
        source = registration.factory(options, context)
        if source.samples_per_rev != framing.samples_per_rev:
            raise ConfigError(
                f"{config.origin}: source {config.type} gives {source.samples_per_rev} samples "
                f"per revolution, framing.samples_per_rev is {framing.samples_per_rev}"
            )
        return source

    def _unknown(self, config: SourceConfig) -> str:
        message = (
            f"{config.origin}: source.type: expected one of {', '.join(self.names())}, "
            f"got {config.type!r}"
        )
        if self._broken:
            skipped = ", ".join(f"{b.name} ({b.reason})" for b in self._broken)
            message += f"; plugins skipped: {skipped} (see `gearwatch plugins`)"
        return message


def build_source(
    config: SourceConfig, framing: FramingConfig, *, host: SourceHost | None = None
) -> Source:
    """Build the configured source with ``host`` (by default, one over the installed plugins)."""
    return (host or SourceHost()).build(config, framing)

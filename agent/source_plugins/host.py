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

import importlib.metadata
import logging
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import pluggy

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

__all__ = [
    "AUTOLOAD_ENV",
    "BUILTIN_PLUGIN",
    "DISABLE_ENV",
    "BrokenSourcePlugin",
    "SourceHost",
    "build_source",
]

AUTOLOAD_ENV = "GEARWATCH_DISABLE_PLUGIN_AUTOLOAD"
DISABLE_ENV = "GEARWATCH_DISABLE_PLUGINS"
BUILTIN_PLUGIN = "gearwatch.builtin_sources"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BrokenSourcePlugin:
    """A plugin that was skipped: its name, where it came from, and why (one line)."""

    name: str
    origin: str
    reason: str


def _reason(exc: BaseException) -> str:
    message = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def _origin(ep: importlib.metadata.EntryPoint) -> str:
    dist = ep.dist
    if dist is None:
        return f"entry point {ep.value}"
    return f"entry point {dist.metadata['Name']}=={dist.version}"


def _disabled_from_env() -> list[str]:
    value = os.environ.get(DISABLE_ENV, "")
    return [name for name in (part.strip() for part in value.split(",")) if name]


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
        self._pm = pluggy.PluginManager(PROJECT)
        self._pm.add_hookspecs(SourceSpec)
        self._origins: dict[str, str] = {}
        self._broken: list[BrokenSourcePlugin] = []
        self._disabled = sorted(set(_disabled_from_env() if disabled is None else disabled))
        for name in self._disabled:
            self._pm.set_blocked(name)
        self._register(builtin, BUILTIN_PLUGIN, "built-in")
        for plugin in extra_plugins:
            name = self._pm.get_canonical_name(plugin)
            self._register(plugin, name, f"plugin {name}")
        if autoload if autoload is not None else not os.environ.get(AUTOLOAD_ENV):
            self._load_entry_points()
        self._check_pending()
        self._registrations = self._collect()

    def _skip(self, name: str, origin: str, reason: str, plugin: object = None) -> None:
        if plugin is not None and self._pm.is_registered(plugin):
            self._pm.unregister(plugin=plugin)
        self._origins.pop(name, None)
        self._broken.append(BrokenSourcePlugin(name, origin, reason))
        log.info("plugin %s (%s) skipped by the agent: %s", name, origin, reason)

    def _register(self, plugin: object, name: str, origin: str) -> None:
        if self._pm.is_blocked(name):
            return
        if name in self._origins or self._pm.is_registered(plugin):
            self._skip(name, origin, "the plugin name or object is registered already")
            return
        try:
            self._pm.register(plugin, name=name)
        except Exception as exc:  # a hook whose arguments do not match its spec
            self._skip(name, origin, _reason(exc), plugin)
            return
        self._origins[name] = origin

    def _load_entry_points(self) -> None:
        for ep in importlib.metadata.entry_points(group=PROJECT):
            if self._pm.is_blocked(ep.name):
                continue
            origin = _origin(ep)
            try:
                plugin = ep.load()
            except Exception as exc:
                self._skip(ep.name, origin, f"import of {ep.value!r} failed: {_reason(exc)}")
                continue
            self._register(plugin, ep.name, origin)

    def _check_pending(self) -> None:
        """Skip each plugin that implements a hook neither host specifies."""
        while True:
            try:
                self._pm.check_pending()
            except pluggy.PluginValidationError as exc:
                name = self._pm.get_name(exc.plugin) or str(exc.plugin)
                origin = self._origins.get(name, f"plugin {name}")
                self._skip(name, origin, _reason(exc), exc.plugin)
            else:
                return

    def _collect(self) -> dict[str, SourceRegistration]:
        """Call each plugin's hook on its own, so one that raises skips only itself."""
        found: dict[str, SourceRegistration] = {}
        plugins = [(n, p) for n, p in self._pm.list_name_plugin() if p is not None]
        for name, plugin in plugins:
            collector = _Collector(self._origins[name], found)
            others = [p for _, p in plugins if p is not plugin]
            call = self._pm.subset_hook_caller("gearwatch_register_sources", others)
            try:
                call(register=collector)
            except Exception as exc:
                reason = f"gearwatch_register_sources: {_reason(exc)}"
                self._skip(name, self._origins[name], reason, plugin)
                continue
            found.update(collector.found)
        return found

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

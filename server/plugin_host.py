"""The plugin host: finds detector plugins with pluggy and builds detectors by name.

Built-in detectors are a plugin module registered through the same hook as a
third-party package found through the ``gearwatch`` entry-point group.

One broken plugin does not stop the others: a plugin whose entry point does
not import, whose hooks do not match the specification, whose registration
hook raises or which registers a name already taken is skipped, logged once
at ERROR with its source and the reason, and listed by `PluginHost.broken`
(``gearwatch plugins`` prints it). Two environment variables rule plugins
out:

- ``GEARWATCH_DISABLE_PLUGINS=a,b`` blocks the plugins named ``a`` and ``b``
  (entry-point names, the keys of ``[project.entry-points.gearwatch]``;
  ``gearwatch.builtin`` is the built-ins);
- ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD=1`` loads only the built-ins (and
  in-process plugins).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from gearwatch.common.plugin_loading import (
    AUTOLOAD_ENV,
    DISABLE_ENV,
    IsolatedPlugins,
    disabled_from_env,
)
from gearwatch.plugins import builtin
from gearwatch.plugins.detector import Detector
from gearwatch.plugins.hookspec import PROJECT, GearwatchSpec
from gearwatch.plugins.registry import (
    DetectorFactory,
    DetectorRegistry,
    Registration,
    check_factory,
    check_name,
)
from gearwatch.plugins.spec import APIVersionError, check_api_version

__all__ = [
    "AUTOLOAD_ENV",
    "BUILTIN_PLUGIN",
    "DISABLE_ENV",
    "BrokenPlugin",
    "PluginError",
    "PluginHost",
    "disabled_from_env",
]

BUILTIN_PLUGIN = "gearwatch.builtin"
"""The plugin name of the built-in detectors (what `DISABLE_ENV` would name to block them)."""

log = logging.getLogger(__name__)


class PluginError(ValueError):
    """A plugin misbehaved, or a detector name or its parameters are wrong."""


@dataclass(frozen=True)
class BrokenPlugin:
    """A plugin that was skipped, with where it came from and why."""

    name: str
    """The plugin's name: its entry-point name, or its in-process name."""
    source: str
    """``entry point <dist>==<version>`` (or ``built-in``, ``plugin <name>``)."""
    reason: str
    """What went wrong, in one line."""


class PluginHost:
    """Owns the PluginManager; one typed method per hook, so nothing else calls ``pm.hook``.

    Parameters
    ----------
    autoload : bool or None
        Load third-party plugins from the ``gearwatch`` entry-point group.
        ``None`` loads them unless ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD`` is set.
    extra_plugins : iterable of modules or objects
        Plugins to register in-process (tests, embedding applications).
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
        self._broken: list[BrokenPlugin] = []
        self._plugins = IsolatedPlugins(
            PROJECT,
            GearwatchSpec,
            builtin=builtin,
            builtin_name=BUILTIN_PLUGIN,
            skipped=self._skip,
            autoload=autoload,
            extra_plugins=extra_plugins,
            disabled=disabled,
        )
        self._disabled = self._plugins.disabled
        self._registrations: dict[str, Registration] = {}
        self._plugins.call_each("gearwatch_register_detectors", self._register_for)

    def _skip(self, name: str, source: str, reason: str) -> None:
        """Record a broken plugin and log it once."""
        self._broken.append(BrokenPlugin(name, source, reason))
        log.error("plugin %s (%s) skipped: %s", name, source, reason)

    def _register_for(self, source: str) -> tuple[DetectorRegistry, Callable[[], None]]:
        """The ``register`` one plugin gets, and what keeps its detectors if its hook returned.

        A plugin that registers a bad or taken name is skipped whole, so none
        of its detectors is half-registered.
        """
        found = self._registrations
        mine: dict[str, Registration] = {}

        def register(name: str, factory: DetectorFactory, *, description: str = "") -> None:
            check_name(name)
            if not callable(factory):
                raise PluginError(f"factory for {name!r} is not callable")
            check_factory(factory)  # a detector class of another contract version
            taken = found.get(name) or mine.get(name)
            if taken is not None:
                raise PluginError(
                    f"detector {name!r} is registered twice: by {taken.source} and by {source}"
                )
            mine[name] = Registration(name, factory, description, source)

        return register, lambda: found.update(mine)

    def registrations(self) -> list[Registration]:
        """Every registered detector, sorted by name."""
        return [self._registrations[name] for name in sorted(self._registrations)]

    def names(self) -> list[str]:
        """Registered detector names, sorted."""
        return sorted(self._registrations)

    def broken(self) -> list[BrokenPlugin]:
        """The plugins that were skipped, in the order they were found."""
        return list(self._broken)

    def disabled(self) -> list[str]:
        """The plugin names blocked (``GEARWATCH_DISABLE_PLUGINS`` or ``disabled``), sorted."""
        return list(self._disabled)

    def create(self, name: str, params: Mapping[str, Any] | None = None) -> Detector:
        """Build a fresh detector; raises `PluginError` naming the problem."""
        reg = self._registrations.get(name)
        if reg is None:
            known = ", ".join(self.names()) or "none"
            message = f"unknown detector {name!r} (installed: {known})"
            if self._broken:
                skipped = ", ".join(b.name for b in self._broken)
                message += f"; broken plugins skipped: {skipped} (see `gearwatch plugins`)"
            raise PluginError(message)
        try:
            detector = reg.factory(**dict(params or {}))
            check_api_version(detector)
        except APIVersionError as exc:
            raise PluginError(f"{reg.source}: detector {name!r}: {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise PluginError(f"detector {name!r}: bad parameters: {exc}") from exc
        if not isinstance(detector, Detector):
            raise PluginError(
                f"detector {name!r} from {reg.source} does not implement the Detector protocol"
            )
        return detector

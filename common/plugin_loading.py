"""Loading plugins one at a time, so one that fails is skipped and never stops the rest.

The server's detector host and the agent's source host load the same
``gearwatch`` entry-point group through the same pluggy life cycle: block the
disabled names, register the built-ins, the in-process plugins and each
entry point on its own, drop any plugin whose hooks the spec does not know,
then call the registration hook plugin by plugin (a subset caller each, so
one that raises skips only itself). `IsolatedPlugins` is that life cycle
once; each host adds its hook's ``register`` and what it builds from it.

- ``GEARWATCH_DISABLE_PLUGINS=a,b`` blocks the plugins named ``a`` and ``b``;
- ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD=1`` loads only the built-ins (and the
  in-process plugins a caller passes).
"""

from __future__ import annotations

import importlib.metadata
import os
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import pluggy

__all__ = [
    "AUTOLOAD_ENV",
    "DISABLE_ENV",
    "IsolatedPlugins",
    "disabled_from_env",
    "entry_point_origin",
    "reason_of",
]

AUTOLOAD_ENV = "GEARWATCH_DISABLE_PLUGIN_AUTOLOAD"
DISABLE_ENV = "GEARWATCH_DISABLE_PLUGINS"

Skipped = Callable[[str, str, str], None]
"""Told of each skipped plugin: its name, where it came from, why (one line)."""


def disabled_from_env(environ: Mapping[str, str] | None = None) -> list[str]:
    """The plugin names in ``GEARWATCH_DISABLE_PLUGINS`` (comma-separated, trimmed).

    Examples
    --------
    >>> disabled_from_env({"GEARWATCH_DISABLE_PLUGINS": " rms, crest_factor ,,"})
    ['rms', 'crest_factor']
    """
    value = (os.environ if environ is None else environ).get(DISABLE_ENV, "")
    return [name for name in (part.strip() for part in value.split(",")) if name]


def reason_of(exc: BaseException) -> str:
    """The exception in one line: its type and its message's lines joined.

    Examples
    --------
    >>> reason_of(ValueError("bad  "))
    'ValueError: bad'
    """
    message = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def entry_point_origin(ep: importlib.metadata.EntryPoint) -> str:
    """``entry point <dist>==<version>``: where a plugin came from, for messages."""
    dist = ep.dist
    if dist is None:
        return f"entry point {ep.value}"
    return f"entry point {dist.metadata['Name']}=={dist.version}"


class _ByIdentity:
    """An unhashable plugin object (a ``SimpleNamespace``) made hashable by identity.

    pluggy's subset hook callers, which keep one plugin's failure from the
    others, hold plugins in a set. The plugin's attributes are copied into this
    object's own ``__dict__`` rather than forwarded by ``__getattr__``: pluggy
    1.7 finds hook implementations by static attribute lookup, which never
    reaches ``__getattr__``.
    """

    def __init__(self, plugin: object) -> None:
        self.__dict__.update(vars(plugin))
        self.__name__ = getattr(plugin, "__name__", type(plugin).__name__)


def _hashable(plugin: object) -> object:
    try:
        hash(plugin)
    except TypeError:
        return _ByIdentity(plugin)
    return plugin


class IsolatedPlugins:
    """A pluggy `PluginManager` loaded plugin by plugin; a failing one is skipped and reported.

    Parameters
    ----------
    project : str
        The entry-point group and pluggy project name.
    spec : type
        The hook specifications of the host.
    builtin, builtin_name : module, str
        The host's built-in plugin and the name it is registered (and blocked) under.
    skipped : callable
        Told of each plugin skipped (name, origin, reason).
    autoload : bool or None
        Load the entry-point group; ``None``: unless ``GEARWATCH_DISABLE_PLUGIN_AUTOLOAD`` is set.
    extra_plugins : iterable of modules or objects
        Plugins registered in-process (tests, embedding applications).
    disabled : iterable of str or None
        Plugin names to block; ``None`` reads ``GEARWATCH_DISABLE_PLUGINS``.
    """

    def __init__(
        self,
        project: str,
        spec: type,
        *,
        builtin: object,
        builtin_name: str,
        skipped: Skipped,
        autoload: bool | None = None,
        extra_plugins: Iterable[object] = (),
        disabled: Iterable[str] | None = None,
    ) -> None:
        self.pm = pluggy.PluginManager(project)
        self.pm.add_hookspecs(spec)
        self._project = project
        self._skipped = skipped
        self.origins: dict[str, str] = {}
        """Plugin name → where it came from, for every plugin registered."""
        self.disabled = sorted(set(disabled_from_env() if disabled is None else disabled))
        for name in self.disabled:
            self.pm.set_blocked(name)
        self._register(builtin, builtin_name, "built-in")
        for plugin in extra_plugins:
            name = self.pm.get_canonical_name(plugin)
            self._register(_hashable(plugin), name, f"plugin {name}")
        if autoload if autoload is not None else not os.environ.get(AUTOLOAD_ENV):
            self._load_entry_points()
        self._check_pending()

    def _skip(self, name: str, origin: str, reason: str, plugin: object = None) -> None:
        if plugin is not None and self.pm.is_registered(plugin):
            self.pm.unregister(plugin=plugin)
        self.origins.pop(name, None)
        self._skipped(name, origin, reason)

    def _register(self, plugin: object, name: str, origin: str) -> None:
        if self.pm.is_blocked(name):
            return
        taken = self.origins.get(name)
        if taken is not None:
            self._skip(name, origin, f"the plugin name is taken by {taken}")
            return
        if self.pm.is_registered(plugin):
            self._skip(name, origin, f"the same object as plugin {self.pm.get_name(plugin)}")
            return
        try:
            self.pm.register(plugin, name=name)
        except Exception as exc:  # a hook whose arguments do not match its spec, ...
            self._skip(name, origin, reason_of(exc), plugin)
            return
        self.origins[name] = origin

    def _load_entry_points(self) -> None:
        """Import each plugin of the entry-point group on its own; a failure skips only it."""
        for ep in importlib.metadata.entry_points(group=self._project):
            if self.pm.is_blocked(ep.name):
                continue
            origin = entry_point_origin(ep)
            try:
                plugin = ep.load()
            except Exception as exc:
                self._skip(ep.name, origin, f"import of {ep.value!r} failed: {reason_of(exc)}")
                continue
            self._register(_hashable(plugin), ep.name, origin)

    def _check_pending(self) -> None:
        """Skip each plugin that implements a hook the spec does not know."""
        while True:
            try:
                self.pm.check_pending()
            except pluggy.PluginValidationError as exc:
                name = self.pm.get_name(exc.plugin) or str(exc.plugin)
                origin = self.origins.get(name, f"plugin {name}")
                self._skip(name, origin, reason_of(exc), exc.plugin)
            else:
                return

    def call_each(
        self, hook: str, register_for: Callable[[str], tuple[Any, Callable[[], None]]]
    ) -> None:
        """Call ``hook`` plugin by plugin with the ``register`` that ``register_for(origin)`` makes.

        ``register_for`` returns the ``register`` argument and a function that
        keeps what was registered; it is called only if the plugin's hook
        returned. pluggy calls every implementation in one hook call, so one
        that raised would stop the rest: a subset caller per plugin keeps them
        apart, and a plugin whose hook raises is skipped whole, so none of its
        registrations is half-kept.
        """
        plugins = [(n, p) for n, p in self.pm.list_name_plugin() if p is not None]
        for name, plugin in plugins:
            origin = self.origins[name]
            register, keep = register_for(origin)
            others = [p for _, p in plugins if p is not plugin]
            try:
                self.pm.subset_hook_caller(hook, others)(register=register)
            except Exception as exc:
                self._skip(name, origin, f"{hook}: {reason_of(exc)}", plugin)
                continue
            keep()

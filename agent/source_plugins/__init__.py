"""Source plugins: the hook, the options schema, the host that finds and builds sources.

A third-party source package needs only what is exported here::

    from gearwatch.agent.source_plugins import RevolutionBlock, SourceContext, bounds, hookimpl

and an entry point in the ``gearwatch`` group (the same group as detectors)
naming the module that holds its ``gearwatch_register_sources``
implementation. The README's source plugin guide walks through one;
docs/acquisition.md gives the built-ins' command lines.
"""

from gearwatch.agent.source_plugins.hookspec import (
    PROJECT,
    SourceContext,
    SourceFactory,
    SourceRegistration,
    SourceRegistry,
    hookimpl,
)
from gearwatch.agent.source_plugins.host import (
    AUTOLOAD_ENV,
    BUILTIN_PLUGIN,
    DISABLE_ENV,
    BrokenSourcePlugin,
    SourceHost,
    build_source,
)
from gearwatch.agent.source_plugins.schema import (
    NoOptions,
    OptionError,
    bounds,
    describe_keys,
    read_options,
)
from gearwatch.agent.sources import (
    MAX_BLOCK,
    Pacer,
    RevolutionBlock,
    Source,
    SourceError,
)

__all__ = [
    "AUTOLOAD_ENV",
    "BUILTIN_PLUGIN",
    "DISABLE_ENV",
    "MAX_BLOCK",
    "PROJECT",
    "BrokenSourcePlugin",
    "NoOptions",
    "OptionError",
    "Pacer",
    "RevolutionBlock",
    "Source",
    "SourceContext",
    "SourceError",
    "SourceFactory",
    "SourceHost",
    "SourceRegistration",
    "SourceRegistry",
    "bounds",
    "build_source",
    "describe_keys",
    "hookimpl",
    "read_options",
]

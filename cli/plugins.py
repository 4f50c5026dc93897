"""``gearwatch plugins``: installed detectors and sources, where each comes from, what was skipped.

Two sections, ``detectors:`` and ``sources:`` (the agent's ``source.type``
values), one line each: name, origin (``built-in`` or ``entry point
<dist>==<version>``), description. Plugins that were skipped follow under
``broken plugins (skipped):`` with the reason (a plugin skipped by both the
server's and the agent's host is listed once), and the names blocked by
``GEARWATCH_DISABLE_PLUGINS`` under ``disabled``. The exit status is 1 when
a plugin is broken, so a deployment check fails on it, although the server
and the agent start with the others.
"""

from __future__ import annotations

import argparse
from typing import Any

from gearwatch.agent.source_plugins import SourceHost
from gearwatch.server.plugin_host import DISABLE_ENV, PluginHost

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``plugins`` subcommand to the ``gearwatch`` parser."""
    p = subparsers.add_parser(
        "plugins",
        help="list installed detectors and sources, and their origin (exit 1 if one is broken)",
    )
    p.set_defaults(func=_run)


def _table(rows: list[tuple[str, str, str]], indent: str = "") -> None:
    widths = [max(len(row[i]) for row in rows) for i in range(2)]
    for name, source, text in rows:
        print(f"{indent}{name:<{widths[0]}}  {source:<{widths[1]}}  {text}".rstrip())


def _section(title: str, rows: list[tuple[str, str, str]], empty: str) -> None:
    print(f"{title}:")
    if rows:
        _table(rows)
    else:
        print(f"  {empty}")


def _broken(detectors: PluginHost, sources: SourceHost) -> list[tuple[str, str, str]]:
    """Both hosts' skipped plugins; one that both skipped (an import error) once."""
    rows = [(b.name, b.source, b.reason) for b in detectors.broken()]
    seen = {(name, origin) for name, origin, _ in rows}
    rows += [
        (b.name, b.origin, b.reason) for b in sources.broken() if (b.name, b.origin) not in seen
    ]
    return rows


def _run(args: argparse.Namespace) -> int:
    detectors, sources = PluginHost(), SourceHost()
    _section(
        "detectors",
        [(r.name, r.source, r.description) for r in detectors.registrations()],
        "no detectors installed",
    )
    print()
    _section(
        "sources",
        [(r.name, r.origin, r.description) for r in sources.registrations()],
        "no sources installed",
    )
    broken = _broken(detectors, sources)
    if broken:
        print("\nbroken plugins (skipped):")
        _table(broken, indent="  ")
    disabled = sorted(set(detectors.disabled()) | set(sources.disabled()))
    if disabled:
        print(f"\ndisabled ({DISABLE_ENV}): {', '.join(disabled)}")
    return 1 if broken else 0

"""Which state store a ``--state`` or ``state:`` value names: a PostgreSQL URL or an SQLite file.

``postgresql://…`` (or ``postgres://…``) selects `PostgresStateStore`, shared
by server replicas; anything else is the path of an SQLite file
(`SqliteStateStore`), one server's own. The choice is made here only, so the
command line, the configuration file and the admin commands agree on it.

Examples
--------
>>> is_database_url("postgresql://gearwatch@db/gearwatch"), is_database_url("state.sqlite")
(True, False)
>>> str(state_spec("state.sqlite", Path("/srv/gw")))
'/srv/gw/state.sqlite'
"""

from __future__ import annotations

from pathlib import Path

from gearwatch.server.store import SqliteStateStore
from gearwatch.server.store_api import StateStore
from gearwatch.server.store_file import StoreError

__all__ = ["SCHEMES", "describe_spec", "is_database_url", "open_store", "state_spec"]

SCHEMES = ("postgresql://", "postgres://")
"""URL prefixes that select the PostgreSQL store (libpq's two spellings)."""

_INSTALL = "pip install 'gearwatch[postgresql]'"


def is_database_url(spec: str | Path) -> bool:
    """Whether ``spec`` names a PostgreSQL database rather than an SQLite file.

    A `Path` is always a file: ``Path("postgresql://x")`` has already lost
    one of its slashes, so callers keep URLs as `str` (see `state_spec`).
    """
    return isinstance(spec, str) and spec.lower().startswith(SCHEMES)


def describe_spec(spec: str | Path) -> str:
    """``spec`` as logs and messages show it: a URL without its password, a path as it is.

    >>> describe_spec("postgresql://gw:secret@db.plant/gearwatch")
    'postgresql://gw@db.plant/gearwatch'
    """
    if not is_database_url(spec):
        return str(spec)
    try:
        from gearwatch.server.store_postgres_schema import describe
    except ImportError:  # no driver: strip what a URL's user part may hold after a colon
        scheme, _, rest = str(spec).partition("://")
        user, at, host = rest.rpartition("@")
        return f"{scheme}://{user.split(':')[0]}{at}{host.split('?')[0]}"
    return describe(str(spec))


def state_spec(value: str | Path, base: Path) -> str | Path:
    """A ``state`` value as the store takes it: a URL kept as it is, a path made absolute.

    A relative path resolves against ``base`` (the current directory for
    ``--state``, the configuration file's folder for ``state.path``).
    """
    if is_database_url(value):
        return str(value)
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def open_store(spec: str | Path, *, exclusive: bool) -> StateStore:
    """The state store ``spec`` names, opened.

    Parameters
    ----------
    spec : str or Path
        A PostgreSQL URL (`is_database_url`) or an SQLite file's path.
    exclusive : bool
        For SQLite, hold the file's one-server lock (a server, an offline
        writer). PostgreSQL needs no lock: replicas share the database and
        each asset's commits are fenced by its owner's epoch
        (`gearwatch.server.store_postgres`).

    Raises
    ------
    StoreError
        If the store cannot be opened, or the PostgreSQL driver is not
        installed (the message says how to install it).
    """
    if not is_database_url(spec):
        return SqliteStateStore(spec, exclusive=exclusive)
    try:
        from gearwatch.server.store_postgres import PostgresStateStore
    except ImportError as exc:
        raise StoreError(
            f"state {describe_spec(spec)}: a PostgreSQL store needs psycopg 3, which "
            f"is not installed ({exc}): {_INSTALL}"
        ) from None
    return PostgresStateStore(str(spec))

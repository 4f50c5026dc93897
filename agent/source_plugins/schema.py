"""A source's configuration schema: a frozen dataclass whose typed fields are its keys.

A source plugin declares the keys of its ``source:`` section as the fields of
a dataclass; `read_options` checks a parsed section against it before the
plugin sees anything. A schema rather than ad-hoc reads, because then every
source, built-in or third-party, refuses a typo, a wrong type or a missing
key the same way, with an error that names the file, the key and what was
expected (an agent is configured by someone reading its log on a remote box),
and the keys can be listed without building the source.

The field types understood are ``bool``, ``int``, ``float``, ``str``,
`pathlib.Path`, ``Literal[...]``, ``tuple[X, ...]``, ``list[X]``, ``Any`` and
unions of them (``X | None`` for an optional key); bounds go in the field's
``metadata`` (`bounds`).
A check that spans keys goes in ``__post_init__`` and raises `OptionError`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

from gearwatch.common.config_file import ConfigError

__all__ = ["NoOptions", "OptionError", "bounds", "check_schema", "describe_keys", "read_options"]

T = TypeVar("T")

_MINIMUM = "gearwatch.minimum"
_ABOVE = "gearwatch.above"
_HELP = "gearwatch.help"


class OptionError(ValueError):
    """Raised by a schema's ``__post_init__``: ``key`` is wrong, ``expected`` says how.

    `read_options` turns it into a `ConfigError` naming the file and the key.
    """

    def __init__(self, key: str, expected: str) -> None:
        super().__init__(f"{key}: expected {expected}")
        self.key = key
        self.expected = expected


@dataclasses.dataclass(frozen=True)
class NoOptions:
    """The schema of a source that takes no keys besides ``type``."""


def bounds(
    *, minimum: float | None = None, above: float | None = None, help: str = ""
) -> dict[str, Any]:
    """The ``metadata`` of a schema field: its numeric bounds and its description.

    Parameters
    ----------
    minimum, above : float or None
        A number must be ``>= minimum`` / ``> above``.
    help : str
        One line for the documentation of the key.

    Examples
    --------
    >>> @dataclasses.dataclass(frozen=True)
    ... class Opts:
    ...     channels: int = dataclasses.field(default=1, metadata=bounds(minimum=1))
    >>> read_options(Opts, {"channels": 0}, origin="agent.yaml")
    Traceback (most recent call last):
    ...
    gearwatch.common.config_file.ConfigError: agent.yaml: source.channels: expected an integer >= 1, got 0
    """  # noqa: E501
    return {_MINIMUM: minimum, _ABOVE: above, _HELP: help}


def check_schema(schema: Any) -> None:
    """Raise `TypeError` unless ``schema`` is a dataclass type whose field types resolve."""
    if not (isinstance(schema, type) and dataclasses.is_dataclass(schema)):
        raise TypeError(f"a source's options schema must be a dataclass type, got {schema!r}")
    try:
        typing.get_type_hints(schema)
    except Exception as exc:
        name = schema.__name__
        raise TypeError(f"options schema {name}: field types do not resolve: {exc}") from exc


def describe_keys(schema: type[Any]) -> list[tuple[str, str, str]]:
    """``(key, type and default, help)`` for each key of ``schema``, in declaration order."""
    hints = typing.get_type_hints(schema)
    rows = []
    for f in dataclasses.fields(schema):
        if f.default is not dataclasses.MISSING:
            kind = f"{_expected(hints[f.name])}, default {f.default!r}"
        elif f.default_factory is not dataclasses.MISSING:
            kind = f"{_expected(hints[f.name])}, default {f.default_factory()!r}"
        else:
            kind = f"{_expected(hints[f.name])}, required"
        rows.append((f.name, kind, str(f.metadata.get(_HELP, ""))))
    return rows


def read_options(
    schema: type[T],
    section: Mapping[str, Any],
    *,
    origin: str,
    prefix: str = "source",
    ignore: frozenset[str] = frozenset({"type"}),
) -> T:
    """Check a parsed section against ``schema`` and build it.

    Parameters
    ----------
    schema : dataclass type
        The keys, their types, defaults and bounds.
    section : mapping
        The section as parsed from YAML (or built from the command line).
    origin : str
        The file the section came from, named in every error.
    prefix : str
        The section's dotted key.
    ignore : frozenset of str
        Keys the caller has read already (``type``).

    Raises
    ------
    ConfigError
        For an unknown key, a missing required key, a value of the wrong type
        or out of bounds, or an `OptionError` of the schema's own checks; each
        names ``origin`` and the dotted key.

    Examples
    --------
    >>> @dataclasses.dataclass(frozen=True)
    ... class Opts:
    ...     path: Path
    ...     rate: float | None = None
    >>> read_options(Opts, {"type": "x", "path": "/run/daq", "rate": 5}, origin="a.yaml")
    Opts(path=PosixPath('/run/daq'), rate=5.0)
    >>> read_options(Opts, {"path": "p", "rat": 5}, origin="a.yaml")
    Traceback (most recent call last):
    ...
    gearwatch.common.config_file.ConfigError: a.yaml: unknown key(s) in source: rat (known: path, rate)
    """  # noqa: E501
    fields = {f.name: f for f in dataclasses.fields(schema)}  # type: ignore[arg-type]
    unknown = sorted(str(k) for k in section if k not in fields and k not in ignore)
    if unknown:
        known = ", ".join(fields) or "none"
        raise ConfigError(
            f"{origin}: unknown key(s) in {prefix}: {', '.join(unknown)} (known: {known})"
        )
    hints = typing.get_type_hints(schema)
    values: dict[str, Any] = {}
    for name, f in fields.items():
        where = f"{origin}: {prefix}.{name}"
        value = section.get(name)
        if value is None and not _admits_none(hints[name]):
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: required key is missing")
            continue
        values[name] = _bounded(_convert(hints[name], value, where), f, where)
    try:
        return schema(**values)
    except OptionError as exc:
        got = section.get(exc.key)
        found = "" if got is None else f", got {got!r}"
        raise ConfigError(f"{origin}: {prefix}.{exc.key}: expected {exc.expected}{found}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{origin}: {prefix}: {exc}") from None


def _admits_none(hint: Any) -> bool:
    return hint is Any or (_is_union(hint) and type(None) in typing.get_args(hint))


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (Union, types.UnionType)


def _expected(hint: Any) -> str:
    """What a value of ``hint`` looks like, in words."""
    if _is_union(hint):
        return " or ".join(_expected(a) for a in typing.get_args(hint))
    origin = typing.get_origin(hint)
    if origin is Literal:
        return " or ".join(repr(a) for a in typing.get_args(hint))
    if origin in (tuple, list):
        return f"a list of {_expected(typing.get_args(hint)[0])}"
    names = {
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a non-empty string",
        Path: "a path",
        type(None): "null",
    }
    return names.get(hint, "a value") if hint is not Any else "any value"


class _MismatchError(Exception):
    """A value is not of the type asked for (turned into one `ConfigError` by `_convert`)."""


def _convert(hint: Any, value: Any, where: str) -> Any:
    try:
        return _as(hint, value)
    except _MismatchError:
        raise ConfigError(f"{where}: expected {_expected(hint)}, got {value!r}") from None


def _as(hint: Any, value: Any) -> Any:
    if hint is Any:
        return value
    if _is_union(hint):
        for member in typing.get_args(hint):
            try:
                return _as(member, value)
            except _MismatchError:
                continue
        raise _MismatchError
    origin = typing.get_origin(hint)
    if origin is Literal:
        if value in typing.get_args(hint) and not isinstance(value, bool):
            return value
        raise _MismatchError
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise _MismatchError
        items = [_as(typing.get_args(hint)[0], v) for v in value]
        return tuple(items) if origin is tuple else items
    return _scalar(hint, value)


def _scalar(hint: Any, value: Any) -> Any:
    if hint is type(None) and value is None:
        return None
    if hint is bool and isinstance(value, bool):
        return value
    if isinstance(value, bool):
        raise _MismatchError
    if hint is int and isinstance(value, int):
        return value
    if hint is float and isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    if hint in (str, Path) and isinstance(value, str) and value:
        return value if hint is str else Path(value)
    raise _MismatchError


def _bounded(value: Any, f: dataclasses.Field[Any], where: str) -> Any:
    minimum, above = f.metadata.get(_MINIMUM), f.metadata.get(_ABOVE)
    if not isinstance(value, int | float) or isinstance(value, bool):
        return value
    kind = "an integer" if isinstance(value, int) else "a number"
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: expected {kind} >= {minimum:g}, got {value!r}")
    if above is not None and not value > above:
        raise ConfigError(f"{where}: expected {kind} > {above:g}, got {value!r}")
    return value

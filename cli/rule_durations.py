"""Prometheus rule files with every duration scaled, and nothing else changed.

The shipped rules debounce over minutes (GearToothFault pages about 10 minutes
after a fault appears), which is right on a plant and tedious when
commissioning one: `scale_rules` multiplies every duration of a rules file
by one factor (0.01: ``5m`` → ``3s``) so the whole alert path, Prometheus to
Alertmanager to the receiver, can be checked in seconds with the shipped
expressions, labels and annotations. The integration test runs its real
Prometheus on such a copy.

A duration is changed where Prometheus reads one: a group's ``interval``, a
rule's ``for:`` and ``keep_firing_for:``, and inside an expression a range
selector or subquery (``[5m]``, ``[1h:30s]``) and an ``offset``. PromQL string
literals are left alone (``{le="5m"}`` is a label value, not a duration), and
so is every other text: the annotations still say "5 minutes".

>>> scale_duration("10m", 0.01)
'6s'
>>> map_durations('rate(x{le="5m"}[5m]) offset 1h', lambda d: scale_duration(d, 0.01))
'rate(x{le="5m"}[3s]) offset 36s'
"""

from __future__ import annotations

import copy
import re
from collections.abc import Callable, Mapping
from typing import Any

__all__ = [
    "duration_seconds",
    "durations",
    "map_durations",
    "map_rule_durations",
    "range_durations",
    "scale_duration",
    "scale_rules",
]

_DURATION = r"(?:\d+(?:ms|[smhdwy]))+"
_DURATION_PART = re.compile(r"(\d+)(ms|[smhdwy])")
_UNIT_SECONDS = {
    "ms": 0.001,
    "s": 1,
    "m": 60,
    "h": 3600,
    "d": 86400,
    "w": 7 * 86400,
    "y": 365 * 86400,
}
# A PromQL string literal (left alone), and the two places a duration appears
# in an expression: a range selector or subquery, and an offset.
_PROMQL_STRING = re.compile(r"(\"(?:[^\"\\]|\\.)*\"|'(?:[^'\\]|\\.)*'|`[^`]*`)")
_DURATION_CONTEXT = re.compile(
    rf"\[\s*{_DURATION}\s*(?::\s*(?:{_DURATION})?\s*)?\]|\boffset\s+-?{_DURATION}"
)
_RANGE = re.compile(rf"\[\s*({_DURATION})\s*[\]:]")
_DURATION_LITERAL = re.compile(_DURATION)
_DURATION_FIELDS = ("for", "keep_firing_for")


def duration_seconds(duration: str) -> float:
    """A Prometheus duration literal in seconds.

    >>> duration_seconds("1h30m")
    5400.0
    """
    if not re.fullmatch(_DURATION, duration):
        raise ValueError(f"not a Prometheus duration: {duration!r} (expected e.g. 5m, 1h30m)")
    return float(sum(int(n) * _UNIT_SECONDS[u] for n, u in _DURATION_PART.findall(duration)))


def scale_duration(duration: str, scale: float) -> str:
    """``duration`` times ``scale`` as a literal, whole seconds where exact, else milliseconds.

    Never below 1 ms, Prometheus' resolution (a zero duration would change
    the rule's meaning, not just its speed).

    >>> [scale_duration(d, 1 / 60) for d in ("5m", "30s", "1m30s")]
    ['5s', '500ms', '1500ms']
    """
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale!r}")
    millis = max(1, round(duration_seconds(duration) * 1000 * scale))
    return f"{millis // 1000}s" if millis % 1000 == 0 else f"{millis}ms"


def map_durations(expr: str, change: Callable[[str], str]) -> str:
    """``expr`` with every range, subquery and offset duration replaced by ``change(it)``."""
    parts = _PROMQL_STRING.split(expr)
    for i in range(0, len(parts), 2):  # odd parts are string literals
        parts[i] = _DURATION_CONTEXT.sub(
            lambda m: _DURATION_LITERAL.sub(lambda d: change(d.group(0)), m.group(0)), parts[i]
        )
    return "".join(parts)


def map_rule_durations(rules: Mapping[str, Any], change: Callable[[str], str]) -> dict[str, Any]:
    """A deep copy of a rules document with ``change`` applied to every duration."""
    out: dict[str, Any] = copy.deepcopy(dict(rules))
    for group in out.get("groups") or []:
        if "interval" in group:
            group["interval"] = change(str(group["interval"]))
        for rule in group.get("rules") or []:
            rule["expr"] = map_durations(str(rule["expr"]), change)
            for key in _DURATION_FIELDS:
                if key in rule:
                    rule[key] = change(str(rule[key]))
    return out


def scale_rules(rules: Mapping[str, Any], scale: float) -> dict[str, Any]:
    """The rules with every duration multiplied by ``scale``."""
    return map_rule_durations(rules, lambda d: scale_duration(d, scale))


def durations(rules: Mapping[str, Any]) -> list[str]:
    """Every duration of a rules document, in file order."""
    found: list[str] = []

    def keep(duration: str) -> str:
        found.append(duration)
        return duration

    map_rule_durations(rules, keep)
    return found


def range_durations(rules: Mapping[str, Any]) -> list[str]:
    """The range-selector and subquery ranges of the expressions (what scraping must fill)."""
    found: list[str] = []
    for group in rules.get("groups") or []:
        for rule in group.get("rules") or []:
            code = _PROMQL_STRING.split(str(rule["expr"]))[::2]
            found.extend(m.group(1) for part in code for m in _RANGE.finditer(part))
    return found

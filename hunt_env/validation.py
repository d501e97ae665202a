"""Value checks of configuration values and command-line options, one message format
for the whole package.

Every environment keyword and every scene or task config field is checked by one of
these, so a wrong value fails with ``"<name> must be in [lo, hi], got <value>"`` (or the
pair form) wherever it is set; the lower bounds and the choices of configs and
command-line options read ``"<name> must be > 0, got <value>"``, ``"<name> must be >= 1,
got <value>"`` and ``"<name> must be one of <choices>, got <value>"`` (``name`` is the
``--flag`` of a command-line option).
"""

from __future__ import annotations

import math

__all__ = ["check_in_range", "check_pair", "check_positive", "check_at_least", "check_choice"]


def check_in_range(name: str, value, lo: float, hi: float, kind: type = float, unit: str = ""):
    """``kind(value)`` when it is finite and ``lo <= kind(value) <= hi``; a ``ValueError``
    naming ``name``, the range (with ``unit`` when given) and ``value`` otherwise."""
    try:
        ok = lo <= kind(value) <= hi and math.isfinite(float(value))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        where = f"[{lo}, {hi}] {unit}" if unit else f"[{lo}, {hi}]"
        raise ValueError(f"{name} must be in {where}, got {value!r}")
    return kind(value)


def check_pair(name: str, value, lo: float, hi: float) -> None:
    """``value`` is a pair ``(a, b)`` with ``lo <= a <= b <= hi``; a ``ValueError`` naming
    ``name`` otherwise."""
    if len(value) != 2 or not (lo <= value[0] <= value[1] <= hi):
        raise ValueError(f"{name} must be a pair (a, b) with {lo} <= a <= b <= {hi}, got {value!r}")


def check_positive(name: str, value, unit: str = "", finite: bool = False):
    """``value`` when ``value > 0`` (and finite, with ``finite``); a ``ValueError``
    ``"<name> must be > 0[ <unit>], got <value>"`` otherwise (NaN fails)."""
    if not ((not finite or math.isfinite(value)) and value > 0):
        where = f"0 {unit}" if unit else "0"
        raise ValueError(f"{name} must be > {where}, got {value!r}")
    return value


def check_at_least(name: str, value, lo: float, finite: bool = False):
    """``value`` when ``value >= lo`` (and finite, with ``finite``); a ``ValueError``
    ``"<name> must be >= <lo>, got <value>"`` otherwise (NaN fails)."""
    if not ((not finite or math.isfinite(value)) and value >= lo):
        raise ValueError(f"{name} must be >= {lo}, got {value!r}")
    return value


def check_choice(name: str, value, choices):
    """``value`` when it is one of ``choices``; a ``ValueError`` ``"<name> must be one of
    <choices>, got <value>"`` otherwise (``choices`` shown as given: pass a tuple)."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value

"""Range checks of configuration values, one message format for the whole package.

Every environment keyword and every scene or task config field is checked by one of
these, so a wrong value fails with ``"<name> must be in [lo, hi], got <value>"`` (or the
pair form) wherever it is set.
"""

from __future__ import annotations

import math

__all__ = ["check_in_range", "check_pair"]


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

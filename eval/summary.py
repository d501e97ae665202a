"""Summaries of episode records: rates with Wilson intervals, means with bootstrap CIs.

:func:`summarize` turns the records of one cell (one env, policy, filter setting and set
of keywords) into::

    {"episodes": n, "seeds": [...],
     "rates": {"success" | "crash" | "timeout" | "failed": {"count", "rate", "ci"}},
     "success_at_speed": {"count", "rate", "ci"} | None,
     "terminations": {reason: count},
     "return_iqm": {"value", "ci", "n"},
     "metrics": {name: {"mean", "ci", "n"}},      # reproducible figures
     "timings": {name: {"mean", "ci", "n"}},      # wall-clock figures (policy_ms_*, wall_s)
     "errors": [{"seed", "error"}, ...]}

Rates are over all episodes (a failed episode counts as neither success nor crash: it
has its own rate).  ``success_at_speed`` counts the successes that also cruised at the
commanded speed (:mod:`eval.metrics`), over all episodes; ``None`` when a record of the
cell predates the metric.  Means are over the finished (``ok``) episodes where the metric is
defined (``n`` says how many).  The return's IQM is over the episodes flown under today's
reward (``reward_version`` equal to :data:`hunt_env.tasks.REWARD_VERSION`); returns of an
older reward stay in the records but are not summarised.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from eval.metrics import METRIC_KEYS, TIMING_KEYS
from eval.stats import bootstrap_ci, iqm, wilson_interval
from hunt_env.tasks import REWARD_VERSION

__all__ = ["summarize", "format_summary", "fmt_value", "fmt_ci", "RATE_KEYS", "MEAN_KEYS"]

RATE_KEYS = ("success", "crash", "timeout", "failed")
#: Metrics averaged over episodes (flags, the outcome and the return are reported as
#: rates and the IQM instead).
MEAN_KEYS = tuple(
    k
    for k in METRIC_KEYS
    if k
    not in ("outcome", "success", "crash", "timeout", "termination", "return", "reward_version", "success_at_speed")
    and k not in TIMING_KEYS
)
_MAX_ERRORS = 20


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def _mean_ci(values: list[float], statistic: str = "mean") -> dict:
    if not values:
        return {"mean": None, "ci": None, "n": 0}
    x = np.asarray(values, dtype=float)
    point = float(np.mean(x)) if statistic == "mean" else float(iqm(x))
    ci = bootstrap_ci(x, statistic)
    return {"mean": point, "ci": None if ci is None else [ci[0], ci[1]], "n": int(x.size)}


def summarize(records: Iterable[dict]) -> dict:
    """Summary of one cell's episode records (see the module docstring)."""
    records = sorted(records, key=lambda r: r["seed"])
    n = len(records)
    ok = [r for r in records if r["status"] == "ok" and r.get("metrics")]
    counts = dict.fromkeys(RATE_KEYS, 0)
    terminations: dict[str, int] = {}
    for r in records:
        m = r.get("metrics") or {}
        outcome = m.get("outcome") if r["status"] == "ok" else None
        counts[outcome if outcome in RATE_KEYS else "failed"] += 1
        if outcome is not None:
            terminations[m["termination"]] = terminations.get(m["termination"], 0) + 1
    rates = {}
    for k, c in counts.items():
        ci = wilson_interval(c, n)
        rates[k] = {"count": c, "rate": (c / n) if n else None, "ci": None if ci is None else list(ci)}

    at_speed = None
    if ok and all("success_at_speed" in r["metrics"] for r in ok):
        c = sum(bool(r["metrics"]["success_at_speed"]) for r in ok)
        ci = wilson_interval(c, n)
        at_speed = {"count": c, "rate": c / n, "ci": None if ci is None else list(ci)}

    def column(key: str) -> list[float]:
        return [float(r["metrics"][key]) for r in ok if r["metrics"].get(key) is not None]

    # Returns of an older reward (another or no ``reward_version``) stay in the records
    # but are not summarised with today's.
    returns = [
        float(r["metrics"]["return"])
        for r in ok
        if r["metrics"].get("return") is not None and r["metrics"].get("reward_version") == REWARD_VERSION
    ]
    ret = _mean_ci(returns, "iqm")
    return {
        "episodes": n,
        "seeds": [r["seed"] for r in records],
        "rates": rates,
        "success_at_speed": at_speed,
        "terminations": dict(sorted(terminations.items())),
        "return_iqm": {"value": ret["mean"], "ci": ret["ci"], "n": ret["n"]},
        "metrics": {k: _mean_ci(column(k)) for k in MEAN_KEYS},
        "timings": {
            **{k: _mean_ci(column(k)) for k in TIMING_KEYS},
            "wall_s": _mean_ci([float(r["wall_s"]) for r in records if _finite(r.get("wall_s"))]),
        },
        "errors": [{"seed": r["seed"], "error": r["error"]} for r in records if r["status"] == "failed"][:_MAX_ERRORS],
    }


def fmt_value(x, digits: int = 3) -> str:
    """A number for a table: ``digits`` decimals (``-`` for ``None``)."""
    if x is None:
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if x != 0.0 and (abs(x) >= 1e5 or abs(x) < 10.0**-digits):
        return f"{x:.{digits}g}"
    return f"{x:.{digits}f}"


def fmt_ci(ci, digits: int = 3) -> str:
    """``[lo, hi]`` for a table (``-`` for no interval)."""
    if ci is None:
        return "-"
    return f"[{fmt_value(ci[0], digits)}, {fmt_value(ci[1], digits)}]"


def format_summary(summary: dict, title: str = "") -> str:
    """The summary as an aligned text table (what ``eval.run`` prints)."""
    lines = []
    if title:
        lines += [title, "=" * len(title)]
    n = summary["episodes"]
    lines.append(f"{n} episodes")
    rows = [("rate", "value", "95% CI (Wilson)", "count")]
    for k in RATE_KEYS:
        r = summary["rates"][k]
        rows.append((k, fmt_value(r["rate"]), fmt_ci(r["ci"]), str(r["count"])))
    ret = summary["return_iqm"]
    rows.append(("return (IQM)", fmt_value(ret["value"]), fmt_ci(ret["ci"]), str(ret["n"])))
    lines += _table(rows)
    if summary["terminations"]:
        lines.append("terminations: " + ", ".join(f"{k} {v}" for k, v in summary["terminations"].items()))
    lines.append("")
    rows = [("metric", "mean", "95% CI (bootstrap)", "n")]
    for group in ("metrics", "timings"):
        for k, v in summary[group].items():
            if v["n"]:
                rows.append((k, fmt_value(v["mean"]), fmt_ci(v["ci"]), str(v["n"])))
    lines += _table(rows)
    if summary["errors"]:
        lines.append("")
        lines.append(f"failed episodes ({summary['rates']['failed']['count']}):")
        lines += [f"  seed {e['seed']}: {e['error']}" for e in summary["errors"]]
    return "\n".join(lines)


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    out = []
    for k, r in enumerate(rows):
        out.append(
            "  ".join(cell.ljust(w) if c == 0 else cell.rjust(w) for c, (cell, w) in enumerate(zip(r, widths))).rstrip()
        )
        if k == 0:
            out.append("  ".join("-" * w for w in widths))
    return out

"""Interval estimates for the leaderboard, after rliable (Agarwal et al., 2021).

* :func:`bootstrap_ci`: 95% stratified bootstrap confidence interval of a statistic
  (the mean by default) with ``scipy.stats.bootstrap``, percentile method as rliable.
  Strata (e.g. the tasks of an aggregate score) are resampled independently, each
  keeping its size, so the interval reflects seed-to-seed variation and never mixes
  tasks.  rliable's own repository is archived; this is its method on scipy.
* :func:`wilson_interval`: Wilson score interval of a binomial rate (success, crash),
  well behaved at 0 and 1 and for few episodes, where the normal interval is not.
* :func:`iqm`: interquartile mean, the mean of the middle 50% (25% trimmed each side),
  robust to outlier episodes yet more efficient than the median.

Everything is seeded: the same values give the same intervals.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats as _st

__all__ = ["bootstrap_ci", "wilson_interval", "iqm", "CONFIDENCE", "N_RESAMPLES"]

CONFIDENCE = 0.95
N_RESAMPLES = 2000


def iqm(values: Sequence[float], axis: int = -1) -> float | np.ndarray:
    """Interquartile mean (25% trimmed mean) along ``axis``."""
    return _st.trim_mean(np.asarray(values, dtype=float), 0.25, axis=axis)


_STATISTICS: dict[str, Callable] = {"mean": np.mean, "iqm": iqm}


def bootstrap_ci(
    values: Sequence[float] | Sequence[Sequence[float]],
    statistic: str = "mean",
    *,
    stratified: bool = False,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float] | None:
    """Stratified percentile-bootstrap confidence interval of ``statistic``.

    :param values: one sample (a sequence of floats), or with ``stratified=True`` a
        sequence of strata (one sequence of floats each, e.g. one per task).
    :param statistic: ``"mean"`` or ``"iqm"``, of all the values pooled.
    :param stratified: whether ``values`` is a sequence of strata.
    :param confidence: confidence level in (0, 1).
    :param n_resamples: bootstrap resamples.
    :param seed: seed of the resampling (deterministic intervals).
    :return: ``(low, high)``, or ``None`` when no stratum has two or more values
        (nothing to resample).
    """
    if statistic not in _STATISTICS:
        raise ValueError(f"statistic must be one of {tuple(_STATISTICS)}, got {statistic!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    strata = (
        [np.asarray(s, dtype=float).reshape(-1) for s in values]
        if stratified
        else [np.asarray(values, dtype=float).reshape(-1)]
    )
    if any(not np.all(np.isfinite(s)) for s in strata):
        raise ValueError("bootstrap_ci needs finite values (drop the episodes where a metric is undefined first)")
    resampled = tuple(s for s in strata if s.size >= 2)
    if not resampled:
        return None
    # A stratum of one value is the same in every resample: a constant of the statistic.
    fixed = np.concatenate([s for s in strata if s.size == 1]) if any(s.size == 1 for s in strata) else np.zeros(0)
    fn = _STATISTICS[statistic]

    def pooled(*samples, axis=-1):
        batch = np.broadcast_shapes(*(np.shape(x)[:-1] for x in samples))
        parts = [np.broadcast_to(x, batch + np.shape(x)[-1:]) for x in samples]
        parts.append(np.broadcast_to(fixed, batch + fixed.shape))
        return fn(np.concatenate(parts, axis=-1), axis=-1)

    res = _st.bootstrap(
        resampled,
        pooled,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method="percentile",
        paired=False,
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    lo, hi = res.confidence_interval
    return float(lo), float(hi)


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float] | None:
    """Wilson score interval of a rate ``successes / n``; ``None`` for ``n = 0``.

    :raises ValueError: unless ``0 <= successes <= n``.
    """
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval needs 0 <= successes <= n, got successes={successes!r}, n={n!r}")
    if n == 0:
        return None
    z = float(_st.norm.ppf(0.5 + confidence / 2.0))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    # the bounds hold the rate itself: exactly 0 at no successes and 1 at n of n (rounding
    # would otherwise leave them a few ulps inside)
    lo = 0.0 if successes == 0 else min(p, max(0.0, centre - half))
    hi = 1.0 if successes == n else max(p, min(1.0, centre + half))
    return lo, hi

"""Bootstrap coverage on a known distribution, Wilson intervals, IQM."""

import numpy as np
import pytest

from eval.stats import bootstrap_ci, iqm, wilson_interval


def test_bootstrap_ci_covers_the_mean_about_95_percent():
    rng = np.random.default_rng(2024)
    hits = 0
    for k in range(200):
        x = rng.normal(1.0, 2.0, size=30)
        lo, hi = bootstrap_ci(x, n_resamples=1000, seed=k)
        hits += lo <= 1.0 <= hi
    assert 0.90 <= hits / 200 <= 0.99


def test_stratified_bootstrap_covers_the_pooled_mean():
    rng = np.random.default_rng(7)
    true = (0.2 * 20 + 0.8 * 20) / 40  # two tasks, success probabilities 0.2 and 0.8
    hits = 0
    for k in range(200):
        strata = [rng.random(20) < 0.2, rng.random(20) < 0.8]
        lo, hi = bootstrap_ci([s.astype(float) for s in strata], stratified=True, n_resamples=1000, seed=k)
        hits += lo <= true <= hi
    assert 0.90 <= hits / 200 <= 0.99


def test_bootstrap_edge_cases_and_determinism():
    x = [1.0, 2.0, 4.0, 8.0]
    assert bootstrap_ci(x, seed=3) == bootstrap_ci(x, seed=3)
    assert bootstrap_ci([5.0]) is None
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)
    # A one-value stratum is a constant of every resample.
    lo, hi = bootstrap_ci([[1.0, 3.0], [10.0]], stratified=True, n_resamples=500)
    assert (1.0 + 10.0) / 3 - 1e-9 <= lo <= hi <= (3.0 + 3.0 + 10.0) / 3 + 1e-9
    with pytest.raises(ValueError, match="finite"):
        bootstrap_ci([1.0, float("nan")])
    with pytest.raises(ValueError, match="statistic"):
        bootstrap_ci(x, "median")


def test_wilson_interval_holds_the_rate_at_the_ends():
    """At no successes the lower bound is exactly 0 and at n of n the upper is exactly 1,
    for every n (rounding left them a few ulps inside at n = 3, 6, 10, 13, ...)."""
    for n in range(1, 60):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0, n
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert lo <= k / n <= hi, (k, n)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.236593, abs=1e-6) and hi == pytest.approx(0.763407, abs=1e-6)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.161125, abs=1e-6)
    assert wilson_interval(20, 20)[1] == 1.0
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="successes <= n"):
        wilson_interval(3, 2)


def test_iqm_trims_a_quarter_each_side():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)
    assert iqm([1.0, 3.0]) == pytest.approx(2.0)
    lo, hi = bootstrap_ci([1, 2, 3, 4, 5, 6, 7, 100], "iqm", n_resamples=500)
    assert lo < 4.5 < hi < 100


def test_success_at_speed_is_a_rate_over_every_episode_and_absent_for_older_records():
    from eval.summary import summarize

    def rec(seed, outcome, at_speed=None, has_key=True, status="ok"):
        m = {"outcome": outcome, "termination": outcome, "success": outcome == "success"}
        if has_key:
            m["success_at_speed"] = at_speed
        return {"seed": seed, "status": status, "metrics": m, "wall_s": 1.0, "error": None}

    cell = [rec(0, "success", True), rec(1, "success", False), rec(2, "crash", False), rec(3, "success", True),
            rec(4, None, status="failed", has_key=False)]  # fmt: skip
    s = summarize(cell)
    assert s["success_at_speed"]["count"] == 2 and s["success_at_speed"]["rate"] == pytest.approx(2 / 5)
    assert s["success_at_speed"]["ci"][0] < 0.4 < s["success_at_speed"]["ci"][1]
    assert "success_at_speed" not in s["metrics"]
    assert summarize([*cell, rec(5, "success", has_key=False)])["success_at_speed"] is None

"""Safe RL (``train.ppo --safety-filter``): the reward pays for the filter's corrections,
the counts reach episodes.csv and result.json, and a checkpoint continues only as it was
trained."""

from __future__ import annotations

import csv
import json
import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import tiny_ppo_argv

import hunt_env  # noqa: F401  (registers the environments)
from policies.safety_filter import SafetyFilterWrapper
from train.common import FILTER_INFO_KEYS, FilterPenalty
from train.ppo import main

MAX_RATES = np.array([0.0, 1.0, 1.0, 1.0], np.float32)  # ctbr: hover-ish thrust, full body rates


def _rollout(penalty: float, steps: int = 40):
    env = FilterPenalty(SafetyFilterWrapper(gym.make("HuntForest-v0", action_type="ctbr")), penalty)
    try:
        env.reset(seed=3)
        rows = []
        for _ in range(steps):
            _, reward, terminated, truncated, info = env.step(MAX_RATES)
            rows.append((reward, info["safety_filter"]["change"], info["safety_filter"]["status"], info))
            if terminated or truncated:
                break
        return rows, env
    finally:
        env.close()


def test_penalty_is_the_correction_times_the_weight_and_counts_accumulate():
    free, _ = _rollout(0.0)
    paid, env = _rollout(2.0)
    assert len(free) == len(paid)
    changes = np.array([c for _, c, _, _ in paid])
    assert changes.max() > 0.1  # full body rates are corrected
    np.testing.assert_allclose([c for _, c, _, _ in free], changes, atol=1e-9)  # same flight
    np.testing.assert_allclose(
        [r for r, *_ in free], np.array([r for r, *_ in paid]) + 2.0 * changes, rtol=0, atol=1e-9
    )
    last = paid[-1][3]
    assert last["filter_changed"] == sum(s != "pass" for _, _, s, _ in paid) > 0
    assert last["filter_infeasible"] == sum(s == "infeasible" for _, _, s, _ in paid)
    assert last["filter_penalty"] == pytest.approx(2.0 * changes.sum(), abs=1e-9)
    assert set(FILTER_INFO_KEYS) <= set(last)


def test_penalty_needs_the_filter_inside_it():
    env = gym.make("HuntTraverse-v0", action_type="ctbr")
    try:
        with pytest.raises(TypeError, match="SafetyFilterWrapper"):
            FilterPenalty(env, 1.0)
        with pytest.raises(ValueError, match="filter penalty"):
            FilterPenalty(SafetyFilterWrapper(env), -1.0)
    finally:
        env.close()


COMMON = tiny_ppo_argv("HuntForest-v0", "ctbr", time_limit=1)


def test_safe_ppo_run_logs_the_filter_and_evaluates_with_and_without_it(tmp_path):
    out = str(tmp_path / "safe")
    result = main([*COMMON, "--total-timesteps", "128", "--safety-filter", "--filter-penalty", "0.5",
                   "--eval-episodes", "1", "--out", out])  # fmt: skip
    assert json.load(open(os.path.join(out, "config.json")))["safety_filter"] is True
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(k in rows[0] for k in FILTER_INFO_KEYS)
    training = result["training"]
    assert training["episodes"] == len(rows)
    assert training["filter_changed_total"] == pytest.approx(sum(float(r["filter_changed"]) for r in rows))
    assert sum(training["terminations"].values()) == len(rows)
    assert result["validation"]["episodes"] == result["validation_filter"]["episodes"] == 1
    assert "filter_intervention_rate" in result["validation_filter"]
    assert "filter_intervention_rate" not in result["validation"]
    # a checkpoint continues only as it was trained
    ckpt = os.path.join(out, "checkpoints", "ppo_64_steps.zip")
    with pytest.raises(SystemExit, match="with the safety filter"):
        main([*COMMON, "--total-timesteps", "192", "--out", str(tmp_path / "r"), "--resume", ckpt])


def test_safe_ppo_with_worker_rollouts_logs_the_filters_counts(tmp_path):
    """--rollouts workers: the filter's per-episode counts reach episodes.csv through the
    workers' episode infos as they do in lock step."""
    out = str(tmp_path / "safe_workers")
    result = main([*COMMON, "--total-timesteps", "128", "--safety-filter", "--rollouts", "workers", "--out", out])
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(k in rows[0] for k in FILTER_INFO_KEYS)
    assert result["training"]["filter_changed_total"] == pytest.approx(sum(float(r["filter_changed"]) for r in rows))
    assert all(0 <= float(r["filter_changed"]) <= int(r["length"]) for r in rows)

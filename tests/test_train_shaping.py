"""train.ppo's training-only reward shaping and update limit: ``ClearancePenalty`` costs
``weight * max(0, 1 - d / margin) * dt / time_limit`` per step on the ground-truth
clearance, its total reaches episodes.csv, and ``--target-kl`` reaches SB3."""

from __future__ import annotations

import csv
import json
import os

import gymnasium as gym
import numpy as np
import pytest

import hunt_env  # noqa: F401  (registers the environments)
from train.common import ClearancePenalty
from train.ppo import main

HOVER = np.zeros(4, np.float32)  # velocity: the zero action hovers


def _rollout(weight: float, margin: float, steps: int = 30):
    env = ClearancePenalty(gym.make("HuntTraverse-v0", action_type="velocity", depth=False), weight, margin)
    try:
        env.reset(seed=5)
        rows = []
        for _ in range(steps):
            _, reward, terminated, truncated, info = env.step(HOVER)
            rows.append((reward, info["nearest_obstacle"], info["clearance_penalty"]))
            if terminated or truncated:
                break
        return rows, env.unwrapped.task.share
    finally:
        env.close()


def test_penalty_is_the_closeness_times_the_weight_and_the_share():
    free, share = _rollout(0.0, 1.0)
    paid, _ = _rollout(3.0, 40.0)  # a 40 m margin: every tree in the scene is near
    assert len(free) == len(paid) == 30
    d = np.array([c for _, c, _ in paid])
    np.testing.assert_allclose([c for _, c, _ in free], d, atol=1e-12)  # the same flight
    assert 0.0 < d.min() and d.max() < 40.0
    cost = 3.0 * (1.0 - d / 40.0) * share
    assert share == pytest.approx(1.0 / (50 * 60.0))  # 50 Hz over Traverse's 60 s limit
    np.testing.assert_allclose([r for r, *_ in free], np.array([r for r, *_ in paid]) + cost, rtol=0, atol=1e-12)
    assert paid[-1][2] == pytest.approx(cost.sum(), abs=1e-12)
    assert free[-1][2] == 0.0
    # beyond the margin nothing is paid
    far, _ = _rollout(3.0, 0.05)
    assert [r for r, *_ in far] == [r for r, *_ in free]


@pytest.mark.parametrize(
    "weight, margin, message",
    [(-1.0, 1.0, "clearance penalty weight"), (10.0, 1.0, "below the crash penalty"), (1.0, 0.0, "margin")],
)
def test_penalty_refuses_weights_that_break_the_return_order(weight, margin, message):
    env = gym.make("HuntTraverse-v0", action_type="velocity", depth=False)
    try:
        with pytest.raises(ValueError, match=message):
            ClearancePenalty(env, weight, margin)
    finally:
        env.close()


COMMON = [
    "--env", "HuntTraverse-v0", "--action-type", "velocity", "--env-kwargs", json.dumps({"time_limit": 1}),
    "--n-steps", "64", "--batch-size", "32", "--n-epochs", "4", "--checkpoint-freq", "64",
    "--curve-bin", "64", "--no-progress-bar", "--no-tensorboard", "--n-envs", "1",
]  # fmt: skip


def test_shaped_run_logs_the_penalty_and_limits_its_updates(tmp_path):
    from stable_baselines3 import PPO

    out = str(tmp_path / "shaped")
    argv = ["--clearance-penalty", "2", "--clearance-margin", "30", "--target-kl", "0.01"]
    main([*COMMON, *argv, "--total-timesteps", "128", "--out", out])
    config = json.load(open(os.path.join(out, "config.json")))
    assert (config["clearance_penalty"], config["clearance_margin"], config["target_kl"]) == (2.0, 30.0, 0.01)
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) >= 2  # 1 s episodes at 50 Hz
    paid = [float(r["clearance_penalty"]) for r in rows]
    assert all(0.0 < p < 2.0 for p in paid)  # an episode pays at most the weight
    assert PPO.load(os.path.join(out, "model.zip"), device="cpu").target_kl == 0.01
    # the log's columns are this run's: a run without the shaping needs another folder,
    # and is refused before it writes anything there
    before = open(os.path.join(out, "config.json")).read()
    with pytest.raises(SystemExit, match="--clearance-penalty differ"):
        main([*COMMON, "--total-timesteps", "192", "--out", out,
              "--resume", os.path.join(out, "checkpoints", "ppo_64_steps.zip")])  # fmt: skip
    assert open(os.path.join(out, "config.json")).read() == before


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--clearance-penalty", "10"], "below the crash penalty"),
        (["--clearance-penalty", "1", "--clearance-margin", "0"], "--clearance-margin"),
        (["--target-kl", "0"], "--target-kl"),
    ],
)
def test_bad_shaping_options_are_refused(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*COMMON, *extra, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err

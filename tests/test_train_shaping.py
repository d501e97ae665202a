"""train.ppo's training-only reward shaping and update limit: ``ShapingPenalty`` costs
``clearance * max(0, 1 - d / margin)`` and ``view * out_of_view`` per metre flown, on ground
truth, caps an episode's total below the gap between crash, timeout and success returns,
its total reaches episodes.csv, and ``--target-kl`` reaches SB3."""

from __future__ import annotations

import csv
import json
import math
import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import tiny_ppo_argv

import hunt_env  # noqa: F401  (registers the environments)
from hunt_env.tasks import TraverseTask
from train.common import Shaping, ShapingPenalty
from train.ppo import main

HOVER = np.zeros(4, np.float32)  # velocity: the zero action hovers
SIDEWAYS = np.array([0.0, 0.4, 0.0, 0.0], np.float32)  # 2 m/s to the left: outside an 87 deg view


def _rollout(shaping: Shaping | None, action=HOVER, steps: int = 30):
    env = gym.make("HuntTraverse-v0", action_type="velocity", depth=False)
    if shaping is not None:
        env = ShapingPenalty(env, shaping)
    try:
        env.reset(seed=5)
        rows = []
        for _ in range(steps):
            _, reward, terminated, truncated, info = env.step(action)
            rows.append((reward, info))
            if terminated or truncated:
                break
        return rows
    finally:
        env.close()


def test_clearance_term_is_the_closeness_times_the_weight_per_metre():
    free = _rollout(None, SIDEWAYS)
    paid = _rollout(Shaping(clearance=3.0, margin=40.0), SIDEWAYS)  # a 40 m margin: every tree is near
    assert len(free) == len(paid) == 30
    d = np.array([info["nearest_obstacle"] for _, info in paid])
    np.testing.assert_allclose([info["nearest_obstacle"] for _, info in free], d, atol=1e-12)  # the same flight
    assert 0.0 < d.min() and d.max() < 40.0
    metres = np.array([np.linalg.norm(info["v_W"]) for _, info in paid]) * 0.02  # flown per 50 Hz step
    assert metres.sum() > 0.3
    cost = 3.0 * (1.0 - d / 40.0) * metres
    np.testing.assert_allclose([r for r, _ in free], np.array([r for r, _ in paid]) + cost, rtol=0, atol=1e-12)
    assert paid[-1][1]["shaping_penalty"] == pytest.approx(cost.sum(), abs=1e-12)
    # beyond the margin nothing is paid
    far = _rollout(Shaping(clearance=3.0, margin=0.05), SIDEWAYS)
    assert [r for r, _ in far] == [r for r, _ in free]
    # hovering in place flies (almost) no metres, so (almost) nothing is paid
    still = _rollout(Shaping(clearance=3.0, margin=40.0))
    assert 0.0 < still[-1][1]["shaping_penalty"] < 0.05 * paid[-1][1]["shaping_penalty"]


def test_view_term_pays_for_flying_where_the_camera_does_not_look():
    ahead = _rollout(Shaping(view=1.0), HOVER, steps=100)
    assert ahead[-1][1]["shaping_penalty"] == 0.0  # hovering: too slow to count
    side = _rollout(Shaping(view=1.0), SIDEWAYS, steps=100)
    free = _rollout(None, SIDEWAYS, steps=100)
    speeds = np.array([math.hypot(*info["v_W"][:2]) for _, info in side])
    fast = speeds > 0.5
    assert fast.sum() > 50  # most of the 2 s flown sideways faster than 0.5 m/s
    cost = np.array([r0 - r for (r, _), (r0, _) in zip(side, free)])
    np.testing.assert_allclose(cost, 1.0 * speeds * 0.02 * fast, rtol=0, atol=1e-12)
    assert 1.0 < cost.sum() < 5.0  # 1 per metre, over more than a metre, under the cap


def test_cap_bounds_the_episode_and_keeps_the_return_order():
    capped = _rollout(Shaping(clearance=100.0, margin=40.0, cap=0.5), SIDEWAYS)
    totals = [info["shaping_penalty"] for _, info in capped]
    assert totals[-1] == pytest.approx(0.5) and max(totals) <= 0.5 + 1e-12
    b = TraverseTask.return_bounds()
    gap = min(b["timeout"][0] - b["crash"][1], b["success"][0] - b["timeout"][1])
    assert gap == pytest.approx(6.6)
    env = gym.make("HuntTraverse-v0", action_type="velocity", depth=False)
    try:
        ShapingPenalty(env, Shaping(view=1.0, cap=6.5))  # inside the gap
        with pytest.raises(ValueError, match="must be below 6.60"):
            ShapingPenalty(env, Shaping(view=1.0, cap=6.6))
    finally:
        env.close()
    for bad, message in (({"view": -1.0}, "shaping view"), ({"margin": 0.0}, "margin")):
        with pytest.raises(ValueError, match=message):
            Shaping(**bad)


COMMON = tiny_ppo_argv("HuntTraverse-v0", "velocity", time_limit=1, batch_size=32, n_epochs=4)


def test_shaped_run_logs_the_penalty_and_limits_its_updates(tmp_path):
    from stable_baselines3 import PPO

    out = str(tmp_path / "shaped")
    argv = ["--clearance-penalty", "2", "--clearance-margin", "30", "--view-penalty", "1", "--target-kl", "0.01"]
    main([*COMMON, *argv, "--total-timesteps", "128", "--out", out])
    config = json.load(open(os.path.join(out, "config.json")))
    assert (config["clearance_penalty"], config["clearance_margin"], config["view_penalty"]) == (2.0, 30.0, 1.0)
    assert (config["shaping_cap"], config["target_kl"]) == (5.0, 0.01)
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) >= 2  # 1 s episodes at 50 Hz
    paid = [float(r["shaping_penalty"]) for r in rows]
    assert all(0.0 < p <= 5.0 for p in paid)  # the cap
    assert PPO.load(os.path.join(out, "model.zip"), device="cpu").target_kl == 0.01
    # the log's columns are this run's: a run without the shaping needs another folder,
    # and is refused before it writes anything there
    before = open(os.path.join(out, "config.json")).read()
    with pytest.raises(SystemExit, match="the shaping differ"):
        main([*COMMON, "--total-timesteps", "192", "--out", out,
              "--resume", os.path.join(out, "checkpoints", "ppo_64_steps.zip")])  # fmt: skip
    assert open(os.path.join(out, "config.json")).read() == before


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--view-penalty", "1", "--shaping-cap", "7"], "must be below 6.60"),
        (["--clearance-penalty", "1", "--clearance-margin", "0"], "--clearance-margin"),
        (["--view-penalty", "-1"], "--view-penalty"),
        (["--target-kl", "0"], "--target-kl"),
    ],
)
def test_bad_shaping_options_are_refused(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*COMMON, *extra, "--out", str(tmp_path / "x")])
    assert message in capsys.readouterr().err + str(exc.value)
    assert not os.path.exists(tmp_path / "x" / "config.json")

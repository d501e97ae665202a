"""The learned adversary's reward (train.adversary) and its training option."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import hunt_env  # noqa: F401
from train import ppo
from train.adversary import AdversaryReward
from train.common import training_env


class _Scripted(gym.Wrapper):
    """Replays the step infos given, over a real environment's spaces."""

    def __init__(self, env, infos):
        super().__init__(env)
        self.infos = list(infos)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        scripted = self.infos.pop(0)
        return obs, reward, scripted.get("termination") is not None, truncated, {**info, **scripted}


def _info(d, q, z, termination=None):
    return {"nearest_obstacle": d, "q_W": np.asarray(q, dtype=float), "p_W": np.array([0.0, 0.0, z]),
            "termination": termination}  # fmt: skip


def test_adversary_reward_pays_closeness_tilt_lowness_and_the_crash():
    base = gym.make("HuntForest-v0", depth=False)
    s = np.sin(np.pi / 4)  # 90 deg roll: tilt 1/2
    infos = [
        _info(5.0, [1, 0, 0, 0], 2.0),  # far, level, high: nothing
        _info(0.25, [np.cos(np.pi / 4), s, 0, 0], 0.5),  # 3/4 close, rolled 90 deg, half low
        _info(0.1, [1, 0, 0, 0], 2.0, "collision"),
    ]
    env = AdversaryReward(_Scripted(base, infos))
    env.reset(seed=3)
    a = np.zeros(4, dtype=np.float32)
    dt = base.unwrapped.ctrl_dt
    rewards, crashed = [], []
    for _ in range(3):
        _, r, *_, info = env.step(a)
        rewards.append(r)
        crashed.append(info["is_success"])
    assert rewards[0] == pytest.approx(0.0)
    assert rewards[1] == pytest.approx(dt * (0.75 + 0.5 + 0.5))
    assert rewards[2] == pytest.approx(dt * 0.9 + 10.0)
    assert crashed == [False, False, True]
    base.close()
    with pytest.raises(ValueError, match="reach"):
        AdversaryReward(gym.make("HuntForest-v0", depth=False), reach=0.0)


def test_training_env_builds_the_adversary_behind_the_filter():
    env = training_env("HuntForest-v0", {"action_type": "thrusts", "depth": False}, 0.0, reward="adversary")
    inner, names = env, []
    while isinstance(inner, gym.Wrapper):
        names.append(type(inner).__name__)
        inner = inner.env
    assert names.index("SafetyFilterWrapper") < names.index("AdversaryReward")  # the filter sees the proposal first
    env.close()
    with pytest.raises(ValueError, match="reward"):
        training_env("HuntForest-v0", {}, reward="chaos")


def test_ppo_args_keep_the_adversary_off_the_tasks_shaping():
    with pytest.raises(ValueError, match="--reward"):
        ppo.Args(reward="chaos")
    with pytest.raises(ValueError, match="adversary excludes"):
        ppo.Args(reward="adversary", curriculum=True)
    assert ppo.Args(reward="adversary", safety_filter=True, filter_penalty=0.0).reward == "adversary"

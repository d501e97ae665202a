"""Every zip under ``checkpoints/`` flies the way its ecosystem loads it: SB3's own loader
(sb3-contrib's ``RecurrentPPO`` for a recurrent student, ``PPO`` for the others) gives the
action ``policies.load`` gives, step by step in closed loop on the task it was trained on."""

import os

import gymnasium as gym
import numpy as np
import pytest

import hunt_env
import policies
from eval.entries import discover_policies
from policies.learned import read_meta

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = [e for e in discover_policies(os.path.join(HERE, "checkpoints")) if ":" in e.spec]


def test_every_shipped_checkpoint_is_found():
    names = sorted(os.path.relpath(e.spec.partition(":")[2], HERE) for e in SHIPPED)
    assert "checkpoints/dagger_forest_speed_ctbr.zip" in names
    assert "checkpoints/ppo_traverse_velocity/model.zip" in names
    assert len(names) == 11


@pytest.mark.parametrize("entry", SHIPPED, ids=lambda e: os.path.relpath(e.spec.partition(":")[2], HERE))
def test_sb3_loader_gives_policies_load_action(entry):
    path = entry.spec.partition(":")[2]
    student = (read_meta(path) or {}).get("student") or {}
    if student.get("recurrent"):
        from sb3_contrib import RecurrentPPO as Algorithm
    else:
        from stable_baselines3 import PPO as Algorithm
    env = gym.make(entry.envs[0], time_limit=2.0, **entry.env_kwargs)
    try:
        ours = policies.load(entry.spec, env)
        theirs = Algorithm.load(path, device="cpu")
        flat = hunt_env.FlattenHuntObservation(env)
        obs, _ = env.reset(seed=1_000_001)
        ours.reset()
        state, start = None, np.array([True])
        for _ in range(30):
            a = ours.act(obs)
            b, state = theirs.predict(flat.observation(obs)[None], state=state, episode_start=start, deterministic=True)
            start = np.array([False])
            np.testing.assert_allclose(a, b[0], atol=1e-6)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    finally:
        env.close()

"""Every zip under ``checkpoints/`` flies the way its ecosystem loads it: SB3's own loader
(sb3-contrib's ``RecurrentPPO`` for a recurrent student, ``PPO`` for the others) gives the
action ``policies.load`` gives, step by step in closed loop on the task it was trained on."""

import os

import gymnasium as gym
import pytest
from conftest import assert_sb3_agrees

import policies
from eval.entries import discover_policies
from policies.learned import read_meta

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = [e for e in discover_policies(os.path.join(HERE, "checkpoints")) if ":" in e.spec]


def test_every_shipped_checkpoint_is_found():
    names = sorted(os.path.relpath(e.spec.partition(":")[2], HERE) for e in SHIPPED)
    assert "checkpoints/dagger_forest_speed_ctbr.zip" in names
    assert "checkpoints/ppo_traverse_velocity/model.zip" in names
    assert "checkpoints/ppo_traverse_cruise/model.zip" in names
    assert "checkpoints/ppo_traverse_10hz/model.zip" in names
    assert "checkpoints/ppo_traverse_256/model.zip" in names
    assert "checkpoints/ppo_traverse_256_anneal/model.zip" in names
    assert "checkpoints/ppo_traverse_ctbr/model.zip" in names
    assert "checkpoints/ppo_traverse_ctbr_long/model.zip" in names
    assert "checkpoints/ppo_forest_cruise/model.zip" in names
    assert "checkpoints/ppo_forest_ctbr/model.zip" not in names  # the 100 k-step run it replaced
    assert len(names) == 17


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
        assert assert_sb3_agrees(ours, Algorithm.load(path, device="cpu"), env, seed=1_000_001, steps=30) >= 1
    finally:
        env.close()

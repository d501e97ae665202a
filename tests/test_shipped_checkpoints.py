"""Every zip under ``checkpoints/`` flies the way its ecosystem loads it: SB3's own loader
(sb3-contrib's ``RecurrentPPO`` for a recurrent student, ``PPO`` for the others) gives the
action ``policies.load`` gives, step by step in closed loop on the task it was trained on."""

import os

import gymnasium as gym
import pytest
from conftest import assert_sb3_agrees

import hunt_env
import policies
from eval.entries import STRESS_FOLDER, discover_policies
from policies.learned import read_meta

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = [e for e in discover_policies(os.path.join(HERE, "checkpoints")) if ":" in e.spec]


#: The release's shipped set: one folder per policy, the best of each family.
SHIPPED_SET = {
    "bc_traverse_ctbr": ("bc", ("HuntTraverse-v0",), {"action_type": "ctbr"}),
    "dagger_all_ctbr": ("dagger", None, {"action_type": "ctbr"}),
    "dagger_all_velocity": ("dagger", None, {"action_type": "velocity"}),
    "dagger_forest_speed_ctbr": ("dagger", ("HuntForest-v0",), {"action_type": "ctbr"}),
    "ppo_ft_forest_ctbr": ("ppo", ("HuntForest-v0",), {"action_type": "ctbr"}),
    "ppo_traverse_ctbr_long": ("ppo", ("HuntTraverse-v0",), {"action_type": "ctbr", "ctrl_freq": 10, "depth_rate": 10}),
}


def test_the_shipped_set_is_one_folder_per_policy():
    found = {os.path.relpath(e.spec.partition(":")[2], HERE): e for e in SHIPPED}
    assert sorted(found) == sorted(f"checkpoints/{name}/model.zip" for name in SHIPPED_SET)
    for name, (prefix, envs, interface) in SHIPPED_SET.items():
        entry = found[f"checkpoints/{name}/model.zip"]
        assert entry.spec.partition(":")[0] == prefix
        assert entry.envs == (envs or tuple(hunt_env.ENV_IDS)), name
        # the interface it was trained with, rates included: it flies at them on the board
        assert entry.env_kwargs == interface, name
        folder = os.path.join(HERE, "checkpoints", name)
        assert {"model.zip", "config.json", "README.md"} <= set(os.listdir(folder)), name
    # nothing but the shipped folders and the stress suite's (no loose zip) under checkpoints/
    assert sorted(os.listdir(os.path.join(HERE, "checkpoints"))) == sorted([*SHIPPED_SET, STRESS_FOLDER])
    assert sorted(os.listdir(os.path.join(HERE, "checkpoints", STRESS_FOLDER))) == sorted(STRESS_SET)


#: The stress suite's learned adversaries (not board entries).
STRESS_SET = ("adversary_forest_thrusts",)


@pytest.mark.parametrize("name", STRESS_SET)
def test_the_stress_adversaries_fly_as_sb3_loads_them(name):
    from stable_baselines3 import PPO

    folder = os.path.join(HERE, "checkpoints", STRESS_FOLDER, name)
    assert {"model.zip", "config.json", "README.md", "learning_curve.png"} <= set(os.listdir(folder))
    path = os.path.join(folder, "model.zip")
    meta = read_meta(path)
    env = gym.make(meta["env_id"], time_limit=2.0, action_type=meta["action_type"], realism="field")
    try:
        ours = policies.load(f"ppo:{path}", env)
        assert assert_sb3_agrees(ours, PPO.load(path, device="cpu"), env, seed=1_000_001, steps=30) >= 1
    finally:
        env.close()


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

"""Learned-policy loading: a saved student reloads and predicts identically, through
``policies.load`` and through SB3 itself; bad checkpoints fail saying which part is bad;
loading a ``hunt_gym.json`` zip unpickles nothing."""

from __future__ import annotations

import os
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import hunt_env
from policies import registry
from policies.learned import CheckpointError, LearnedPolicy, load_learned, read_meta
from train.common import _SpacesEnv, obs_norm_dict, policy_meta, write_policy_zip
from train.convert import convert


@pytest.fixture(scope="module")
def env():
    e = gym.make("HuntForest-v0", action_type="ctbr")
    yield e
    e.close()


@pytest.fixture(scope="module")
def saved(env, tmp_path_factory):
    """A small random policy of the older layout (SB3's ``MlpPolicy``, VecNormalize
    statistics in ``hunt_gym.json``, as ``train.ppo`` writes it) with non-trivial
    normalisation, made self-contained by ``train.convert`` as the shipped zips are."""
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    th.manual_seed(0)
    flat = hunt_env.FlattenHuntObservation(env)
    dim = flat.observation_space.shape[0]
    venv = DummyVecEnv([lambda: _SpacesEnv(dim)])
    policy_kwargs = {"net_arch": {"pi": [32, 32], "vf": [16]}, "activation_fn": th.nn.ReLU}
    model = PPO("MlpPolicy", venv, policy_kwargs=policy_kwargs, device="cpu")
    rng = np.random.default_rng(0)
    norm = obs_norm_dict(rng.normal(0, 0.1, dim), rng.uniform(0.5, 2.0, dim))
    meta = policy_meta(
        "bc", "HuntForest-v0", {"action_type": "ctbr"}, env, {"pi": [32, 32], "vf": [16]}, "relu", norm, {"test": True}
    )
    path = str(tmp_path_factory.mktemp("learned") / "student.zip")
    write_policy_zip(model, path, meta)
    convert(path, path)
    return path, model, meta


def observations(env, n=5):
    obs, _ = env.reset(seed=1_000_003)
    out = [obs]
    for _ in range(n - 1):
        obs, *_ = env.step(np.array([-0.5, 0.0, 0.0, 0.0], np.float32))
        out.append(obs)
    return out


def test_saved_student_reloads_and_predicts_identically(env, saved):
    """The saved zip is self-contained (statistics and offset inside): it flies as the
    in-memory student did, and SB3's own PPO.load(...).predict on the flat observation
    gives the same action."""
    path, model, meta = saved
    in_memory = LearnedPolicy(model.policy, meta, env)
    reloaded = load_learned(path, env)
    assert read_meta(path)["student"]["policy_class"] == "HuntNormalizedMlpPolicy"
    obs = observations(env)
    for o in obs:
        np.testing.assert_allclose(reloaded.act(o), in_memory.act(o), atol=2e-7)
    from stable_baselines3 import PPO

    sb3 = PPO.load(path, device="cpu")
    flat = hunt_env.FlattenHuntObservation(env)
    for o in obs:
        a, _ = sb3.predict(flat.observation(o), deterministic=True)
        np.testing.assert_allclose(reloaded.act(o), a, atol=1e-7)
    # SB3 predict shape through the Policy interface.
    batched = {k: np.asarray(v)[None] for k, v in obs[0].items()}
    a, state = reloaded.predict(batched)
    assert a.shape == (1, 4) and state is None


def test_conversion_refuses_a_converted_zip(saved, tmp_path):
    path, _, _ = saved
    with pytest.raises(CheckpointError, match="already self-contained"):
        convert(path, str(tmp_path / "again.zip"))


def test_loaders_registered_and_used_by_policies_load(env, saved):
    import policies

    path, _, _ = saved
    for prefix in ("ppo", "bc", "dagger"):
        assert prefix in registry.LOADERS
        assert registry.LOADERS[prefix] == f"policies.learned:load_{prefix}"  # imported on use
    pol = policies.load(f"bc:{path}", env)
    assert pol.act(observations(env, 1)[0]).shape == (4,)


def test_loading_unpickles_nothing(env, saved, monkeypatch):
    import pickle

    from stable_baselines3.common import save_util

    path, _, _ = saved

    def forbidden(*a, **k):
        raise AssertionError("the loader unpickled something")

    monkeypatch.setattr(save_util, "json_to_data", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    assert load_learned(path, env).act(observations(env, 1)[0]).shape == (4,)


def test_action_space_mismatch_is_named(saved):
    path, _, _ = saved
    other = gym.make("HuntForest-v0", action_type="thrusts")
    try:
        with pytest.raises(CheckpointError, match="action space mismatch.*ctbr"):
            load_learned(path, other)
    finally:
        other.close()


def test_observation_space_mismatch_is_named(saved):
    path, _, _ = saved
    other = gym.make("HuntForest-v0", action_type="ctbr", depth=False)
    try:
        with pytest.raises(CheckpointError, match="observation space mismatch"):
            load_learned(path, other)
    finally:
        other.close()


def test_unreadable_files_are_named(saved, tmp_path, env):
    path, _, _ = saved
    with pytest.raises(CheckpointError, match="unreadable.*no such file"):
        load_learned(str(tmp_path / "missing.zip"), env)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_learned(str(junk), env)
    truncated = tmp_path / "truncated.zip"
    data = open(path, "rb").read()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="unreadable"):
        load_learned(str(truncated), env)
    # A zip without SB3's policy.pth.
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(CheckpointError, match="no policy.pth"):
        load_learned(str(other), env)


def test_metadata_describes_the_policy(saved):
    path, _, _ = saved
    meta = read_meta(path)
    assert meta["format"] == "hunt-gym-policy/1"
    assert meta["action_type"] == "ctbr" and meta["obs_dim"] == 4 + 3 + 3 + 1 + 3 + 1 + 7 + 4 + 12 * 16
    np.testing.assert_allclose(meta["action_offset"], [-0.5, 0, 0, 0], atol=1e-6)
    assert os.path.getsize(path) < 200_000


def test_bench_reports_the_figures():
    import torch as th

    from policies.bench import run

    threads = th.get_num_threads()
    try:
        out = run(student=None, steps=15)
    finally:
        th.set_num_threads(threads)
    for key in ("student_infer_ms", "expert_step_ms", "filter_median_ms", "student_act_ms"):
        assert out[key] > 0, key
    assert out["steps"] == 15 and out["torch_threads"] == 1

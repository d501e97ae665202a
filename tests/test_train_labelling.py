"""train.labelling through the one rollout loop: a DAgger round collected by
``eval.rollout`` labels and mixes exactly as a plain loop does, the policy's episode data
reaches the record (and only then), a policy that raises mid-episode is a failed episode
left out of the dataset, and ``--backend ray`` without Ray says how to install it."""

from __future__ import annotations

import importlib.util
import json
import pickle

import gymnasium as gym
import numpy as np
import pytest

import hunt_env
import policies
from eval.rollout import EpisodeSpec, RolloutOptions, run_episode
from policies.baselines import HoverPolicy
from train.distill import fly_labelled, load_dataset, main
from train.labelling import Labelling

SHORT = {"time_limit": 1.0}


class FailingExpert:
    """Hovers; on an odd seed it raises at step 5."""

    def __init__(self, hover):
        self.hover = hover

    @classmethod
    def for_env(cls, env):
        return cls(HoverPolicy.for_env(env))

    def reset(self, seed=None):
        self.odd = seed % 2 == 1
        self.steps = 0
        self.hover.reset(seed)

    def act(self, observation):
        self.steps += 1
        if self.odd and self.steps == 5:
            raise RuntimeError("expert bug at step 5")
        return self.hover.act(observation)


def _plain_dagger_episode(env_kwargs, seed, student_spec, beta, coin_seed):
    """The DAgger episode written out as a plain loop: the expert labels every step, the
    student answers every step (its memory sees every observation), a coin picks whose
    action is executed."""
    env = gym.make("HuntForest-v0", **env_kwargs)
    try:
        flatten = hunt_env.FlattenHuntObservation(env)
        expert, student = policies.load("hunt", env), policies.load(student_spec, env)
        coin = np.random.default_rng(coin_seed)
        obs, info = env.reset(seed=seed)
        expert.reset(seed)
        student.reset(seed)
        rows_obs, labels, expert_acted, ret = [], [], [], 0.0
        while True:
            label = np.asarray(expert.act(obs), dtype=np.float32)
            rows_obs.append(flatten.observation(obs))
            labels.append(label)
            own = np.asarray(student.act(obs), dtype=np.float32)
            use_expert = coin.random() < beta
            expert_acted.append(use_expert)
            action = label if use_expert else own
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            if terminated or truncated:
                return np.asarray(rows_obs), np.asarray(labels), np.asarray(expert_acted, np.uint8), ret, info
    finally:
        env.close()


def test_a_dagger_round_through_the_rollout_loop_labels_as_a_plain_loop():
    seed, beta = 17, 0.5
    # In this process, as the plain loop: the comparison is bit for bit.
    kwargs, coin_seed = {**SHORT, "action_type": "ctbr"}, 3 * 7919 + seed
    labelling = Labelling("hunt", "random", beta, coin_seed)
    options = RolloutOptions(workers=0, progress=False)
    episodes, failed = fly_labelled(options, "HuntForest-v0", [(seed, kwargs, labelling)], 1, desc="test")
    assert failed == [] and len(episodes) == 1
    ep = episodes[0]
    obs, labels, acted, ret, info = _plain_dagger_episode(kwargs, seed, "random", beta, coin_seed)
    np.testing.assert_array_equal(ep["obs"], obs)
    np.testing.assert_array_equal(ep["actions"], labels)
    np.testing.assert_array_equal(ep["expert_acted"], acted)
    assert 0 < acted.sum() < len(acted)  # both flew
    assert ep["steps"] == len(labels) and ep["seed"] == seed and ep["round"] == 1 and ep["beta"] == beta
    assert ep["return"] == pytest.approx(ret, rel=1e-12)
    assert ep["termination"] == str(info["termination"]) and ep["success"] == info["is_success"]


def test_a_labelling_travels_to_the_workers():
    labelling = Labelling("hunt", "dagger:/tmp/s.zip", 0.25, 11)
    assert pickle.loads(pickle.dumps(labelling)) == labelling
    assert labelling.name == "label:hunt+dagger:/tmp/s.zip@beta=0.25,coin=11"
    with pytest.raises(ValueError, match=r"beta must be in \[0, 1\], got 1.5"):
        Labelling("hunt", beta=1.5)


def test_the_episode_data_reaches_the_record_only_from_a_policy_that_has_it():
    kwargs = {"time_limit": 1.0, "depth": False}
    plain = run_episode(EpisodeSpec("HuntForest-v0", "hover", 5, kwargs))
    assert plain["status"] == "ok" and "episode_data" not in plain
    assert plain["key"] == json.dumps(
        ["HuntForest-v0", kwargs, "hover", False, 5], sort_keys=True, separators=(",", ":")
    )
    labelling = Labelling("hover")
    record = run_episode(EpisodeSpec("HuntForest-v0", labelling.name, 5, kwargs, policy_factory=labelling))
    assert record["status"] == "ok" and record["policy"] == "label:hover"
    data = record["episode_data"]
    n = record["metrics"]["steps"]
    assert data["obs"].shape == (n, 26) and data["obs"].dtype == np.float32
    assert data["actions"].shape == (n, 4) and np.all(data["expert_acted"] == 1)
    # The labels are what flew: the same episode as the plain hover policy.
    assert record["metrics"]["return"] == plain["metrics"]["return"]


def test_a_policy_that_raises_mid_episode_is_a_failed_episode_left_out(tmp_path, capsys):
    out = str(tmp_path)  # in a worker process: the labelling travels there
    hist = main(
        [
            "--expert", f"{__name__}:FailingExpert", "--env-kwargs", json.dumps({**SHORT, "depth": False}),
            "--episodes", "2", "--workers", "1", "--out", out, "--name", "f", "--no-progress",
        ]
    )  # fmt: skip
    assert hist["episodes"] == 1 and hist["failed"] == 1
    arrays, _ = load_dataset(str(tmp_path / "f_data.npz"))
    np.testing.assert_array_equal(arrays["ep_seed"], [0])  # seed 1 failed
    assert "episode seed 1 failed and is left out: policy.act at step 4: RuntimeError: expert bug at step 5" in (
        capsys.readouterr().err
    )


def test_an_all_failed_round_zero_stops_the_run_saying_why(tmp_path):
    with pytest.raises(SystemExit, match="no expert episode completed; the first failure: .*expert bug at step 5"):
        main(
            [
                "--expert", f"{__name__}:FailingExpert", "--env-kwargs", json.dumps({**SHORT, "depth": False}),
                "--episodes", "1", "--seed-offset", "1", "--workers", "0", "--out", str(tmp_path), "--no-progress",
            ]
        )  # fmt: skip


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="Ray is installed")
def test_backend_ray_without_ray_says_how_to_install_it(tmp_path):
    with pytest.raises(RuntimeError, match=r"--backend ray needs Ray, which is not installed: pip install"):
        main(["--backend", "ray", "--episodes", "1", "--out", str(tmp_path), "--no-progress"])

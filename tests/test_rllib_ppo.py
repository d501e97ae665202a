"""train.rllib_ppo: PPO on RLlib's new API stack with two EnvRunners on a local Ray, its
SB3 export (the same action as RLlib's module, as ``policies.load`` and as
``PPO.load(...).predict``), the curriculum's callback, and the outputs of a run."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

pytest.importorskip("ray.rllib")

import gymnasium as gym
import ray
import torch as th
from conftest import assert_sb3_agrees

import hunt_env
from train import rllib_ppo
from train.curriculum import CurriculumConfig, CurriculumLevels

ENV = "HuntTraverse-v0"
#: Two runners of 64 steps, one epoch of one minibatch: an iteration is 128 steps.
TINY = [
    "--env", ENV, "--env-kwargs", json.dumps({"time_limit": 2}), "--num-env-runners", "2", "--n-steps", "64",
    "--batch-size", "128", "--n-epochs", "1", "--curve-bin", "64", "--no-progress-bar",
]  # fmt: skip


@pytest.fixture(scope="module")
def local_ray():
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def run_dir(local_ray, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("rllib_run"))
    return out, rllib_ppo.main([*TINY, "--total-timesteps", "256", "--out", out])


@pytest.fixture(scope="module")
def trained(local_ray, tmp_path_factory):
    """Two iterations on two runners, the export, and what RLlib's own pieces compute on
    a flight's observations (the filter, the runners' module, the learner's critic); the
    algorithm is stopped before the tests (its runners hold the two CPUs)."""
    from ray.rllib.core import DEFAULT_MODULE_ID

    from eval.rollout import make_env

    out = str(tmp_path_factory.mktemp("rllib_export"))
    args = rllib_ppo.parse_args(rllib_ppo.Args, [*TINY, "--total-timesteps", "256", "--out", out])
    os.makedirs(out, exist_ok=True)
    probe = make_env(ENV, args.gym_kwargs)
    algorithm = rllib_ppo.build_algorithm(args, probe)
    try:
        initial = _weights(algorithm.get_module())
        steps, _ = rllib_ppo.train(args, algorithm)
        path = os.path.join(out, "model.zip")
        _, meta = rllib_ppo.export_policy(algorithm, args, probe, {"test": True}, path, steps)
        raw = _flight_observations(args.gym_kwargs)
        normalised = _rllib_filter(algorithm)(raw, update=False).astype(np.float32)
        module = algorithm.get_module()
        with th.no_grad():
            inputs = module.forward_inference({"obs": th.as_tensor(normalised)})["action_dist_inputs"]
            deterministic = module.get_inference_action_dist_cls().from_logits(inputs).to_deterministic()
            mean = deterministic.sample().numpy()

        def critic(learner):
            with th.no_grad():
                return learner.module[DEFAULT_MODULE_ID].compute_values({"obs": th.as_tensor(normalised)}).numpy()

        (call,) = algorithm.learner_group.foreach_learner(critic)
        stats = rllib_ppo.observation_statistics(algorithm)
        data = {
            "args": args, "path": path, "meta": meta, "initial": initial, "after": _weights(module),
            "steps": steps, "raw": raw, "mean": mean, "log_std": inputs[:, 4:].numpy(),
            "values": np.ravel(call.get()), "stats": stats,
        }  # fmt: skip
    finally:
        algorithm.stop()
        probe.close()
    return data


def _weights(module) -> dict:
    return {k: v.detach().numpy().copy() for k, v in module.state_dict().items()}


def _flight_observations(env_kwargs: dict, n: int = 60) -> np.ndarray:
    """Flattened observations of ``n`` steps of HuntTraverse-v0 under random hover-centred
    actions (resetting at episode ends)."""
    env = hunt_env.FlattenHuntObservation(gym.make(ENV, **env_kwargs))
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=5)
    rows = []
    for _ in range(n):
        rows.append(obs)
        obs, _, term, trunc, _ = env.step(np.clip(rng.normal(0.0, 0.3, 4), -1, 1).astype(np.float32))
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return np.asarray(rows, np.float32)


def _rllib_filter(algorithm):
    """The driver's EnvRunner's own MeanStdFilter (the runners' merged statistics)."""
    from ray.rllib.connectors.env_to_module import MeanStdFilter

    (connector,) = [c for c in algorithm.env_runner._env_to_module.connectors if isinstance(c, MeanStdFilter)]
    (filt,) = connector._filters.values()
    return filt


def test_the_module_starts_from_sb3s_initial_policy(trained):
    """SB3's MlpPolicy drawn with the run's seed: its weights, log std -1, the critic too."""
    args = trained["args"]
    th.manual_seed(args.seed)
    sb3 = rllib_ppo._sb3_policy(args, int(trained["meta"]["obs_dim"]))
    want = rllib_ppo.sb3_to_rllib_state(sb3.state_dict())
    got = trained["initial"]
    for key, value in got.items():  # the runners' inference module: actor, head, log std
        if key in want:
            np.testing.assert_array_equal(value, want[key], err_msg=key)
    np.testing.assert_array_equal(got["pi.log_std"], np.full(4, -1.0, np.float32))
    assert {k for k in want if k.startswith("encoder.actor")} <= set(got)


def test_two_iterations_on_two_runners_train_the_module(trained):
    assert trained["steps"] == 256  # 2 iterations x 2 runners x 64 steps
    after, initial = trained["after"], trained["initial"]
    moved = max(float(np.abs(after[k] - initial[k]).max()) for k in after if k.endswith("weight"))
    assert moved > 1e-6  # the updates reached the runners' module
    mean, std = trained["stats"]
    assert mean.shape == (int(trained["meta"]["obs_dim"]),) and np.all(std >= 0) and float(std.max()) > 0


def test_sb3_export_acts_as_the_rllib_module(trained):
    """On the same observations: the SB3 policy's Gaussian mean before the offset equals
    RLlib's module's deterministic action on RLlib's normalised observations, and SB3's
    deterministic predict (normalisation and offset inside) equals it clipped to the Box
    plus the offset, to 1e-5; the critics and log stds agree too."""
    from stable_baselines3 import PPO

    raw, rllib_mean = trained["raw"], trained["mean"]
    offset = np.asarray(trained["meta"]["action_offset"], np.float32)
    rllib_action = np.clip(np.clip(rllib_mean, -1, 1) + offset, -1, 1)
    assert float(np.abs(rllib_mean).max()) > 1e-3  # not a trivial zero action

    sb3 = PPO.load(trained["path"], device="cpu")
    policy = sb3.policy
    with th.no_grad():
        x = th.as_tensor(raw)
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(x, policy.pi_features_extractor))
        sb3_mean = policy.action_net.linear(latent).numpy()
        sb3_values = policy.predict_values(x).numpy()[:, 0]
    np.testing.assert_allclose(sb3_mean, rllib_mean, atol=1e-5)
    action, _ = sb3.predict(raw, deterministic=True)
    np.testing.assert_allclose(action, rllib_action, atol=1e-5)
    np.testing.assert_allclose(np.broadcast_to(policy.log_std.detach().numpy(), raw[:, :4].shape), trained["log_std"])
    np.testing.assert_allclose(sb3_values, trained["values"], atol=1e-5)


def test_policies_load_flies_the_export_as_sb3_predicts(trained):
    """policies.load flies the zip for an episode on HuntTraverse-v0, its every action SB3's
    predict on the same observation; the zip's hunt_gym.json records the run."""
    from stable_baselines3 import PPO

    import policies

    meta = trained["meta"]
    assert meta["student"]["policy_class"] == "HuntNormalizedMlpPolicy" and meta["obs_norm"] is None
    assert meta["train"]["backend"] == "rllib" and meta["train"]["num_timesteps"] == 256
    env = gym.make(ENV, **trained["args"].gym_kwargs)
    try:
        ours = policies.load(f"ppo:{trained['path']}", env)
        steps = assert_sb3_agrees(ours, PPO.load(trained["path"], device="cpu"), env, seed=11, steps=2000, atol=1e-5)
    finally:
        env.close()
    assert 1 <= steps <= 100  # the whole episode: 2 s at 50 Hz at most


def test_a_run_writes_its_outputs(run_dir):
    from train.ppo import binned_episodes

    out, result = run_dir
    assert result["num_timesteps"] == 256 and result["num_env_runners"] == 2
    assert result["steps_per_s"] == pytest.approx(256 / result["train_s"])
    assert result["steps_per_s_per_runner"] == pytest.approx(result["steps_per_s"] / 2)
    assert 0 < result["train_s"] < result["wall_s"]
    for name in ("config.json", "model.zip", "episodes.csv", "learning_curve.csv", "result.json"):
        assert os.path.exists(os.path.join(out, name)), name
    assert not [f for f in os.listdir(out) if f.startswith(".")]  # no temp files
    assert json.load(open(os.path.join(out, "config.json")))["total_timesteps"] == 256
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(rllib_ppo.EPISODE_COLUMNS)
    # 2 s episodes (100 steps) on two runners of 128 steps each: at least one each
    assert 2 <= len(rows) == result["training"]["episodes"]
    assert all(0 < int(r["timesteps"]) <= 256 and 1 <= int(r["length"]) <= 100 for r in rows)
    assert sum(b["episodes"] for b in binned_episodes(os.path.join(out, "episodes.csv"), 64)) == len(rows)


class _FakeRunner:
    """An EnvRunner's ``env`` as RLlib holds it: a vector env of recorded environments."""

    def __init__(self, envs):
        self.env = gym.wrappers.vector.DictInfoToList(gym.vector.SyncVectorEnv([lambda e=e: e for e in envs]))


class _FakeGroup:
    def __init__(self, runners):
        self.runners = runners

    def foreach_env_runner(self, fn, local_env_runner=True):
        return [fn(r) for r in self.runners]


class _Recorded(gym.Env):
    """Episodes of two steps, successful or not as told."""

    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self):
        self.success, self.levels_set, self.t = True, [], 0

    def set_curriculum(self, speed, density):
        self.levels_set.append((density, speed))

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t < 2:
            return np.zeros(1, np.float32), 0.0, False, False, {}
        info = {"episode": {"r": 1.0, "l": 2, "t": 0.0}, "is_success": self.success}
        info["termination"] = "success" if self.success else "collision"
        return np.zeros(1, np.float32), 0.0, True, False, info


def test_episode_recorder_keeps_the_info_from_rllibs_episodes():
    """RLlib's episodes get an empty info at every step and reset (the recorder still
    records the finished episode from it); ``pass_info`` passes the environment's on."""
    recorder = rllib_ppo.EpisodeRecorder(_Recorded())
    assert recorder.reset()[1] == {}
    assert recorder.step(0)[4] == {} and recorder.step(0)[4] == {}
    (row,) = recorder.pop_episodes()
    assert (row["return"], row["length"], row["termination"]) == (1.0, 2, "success")
    passing = rllib_ppo.EpisodeRecorder(_Recorded(), pass_info=True)
    passing.reset()
    passing.step(0)
    assert passing.step(0)[4]["termination"] == "success"


def test_callback_moves_the_level_on_every_runner_and_skips_old_episodes(tmp_path):
    """Two runners, two-step episodes, a window of 4: the first iteration's 4 successes (2
    per runner) move the level up and every environment gets it; in the next iteration
    the episode each runner had begun at the old level does not count, the next does."""
    levels = CurriculumLevels(CurriculumConfig(window=4))
    args = rllib_ppo.Args(env=ENV, num_env_runners=2, n_steps=2, batch_size=4, out=str(tmp_path))
    callbacks = type("Cb", (rllib_ppo.HuntCallbacks,), {"run": rllib_ppo._Run(args, {}, levels)})()
    inner = [_Recorded(), _Recorded()]
    runners = [_FakeRunner([rllib_ppo.EpisodeRecorder(e)]) for e in inner]
    algorithm = type("Algo", (), {"env_runner_group": _FakeGroup(runners)})()
    callbacks.run.begin(algorithm)  # the log and the start level, before the first reset
    assert [e.levels_set for e in inner] == [[(0.02, 1.0)], [(0.02, 1.0)]]

    def iteration(vector_steps: int, lifetime: int):
        for r in runners:
            for _ in range(vector_steps):
                r.env.step(np.zeros((1, 1), np.float32))
        callbacks.on_train_result(
            algorithm=algorithm, result={"env_runners": {"num_env_steps_sampled_lifetime": lifetime}}
        )

    for r in runners:
        r.env.reset(seed=0)
    # step, step (ends), autoreset, step, step (ends), autoreset, step (in flight)
    iteration(7, 100)
    assert levels.level == 1 and levels.changes == 1 and len(levels.window) == 0
    assert [e.levels_set[-1] for e in inner] == [(0.05, 1.5), (0.05, 1.5)]
    for e in inner:
        e.success = False
    iteration(4, 200)  # step (ends the old level's episode), autoreset, step, step (ends)
    assert levels.level == 1 and list(levels.window) == [False, False]
    with open(tmp_path / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["timesteps"]) for r in rows] == [4, 4, 8, 8, 12, 12, 16, 16]  # runner steps x 2 runners
    assert [r["termination"] for r in rows] == ["success"] * 4 + ["collision"] * 4
    with open(tmp_path / "curriculum.csv") as fh:
        assert [(r["timesteps"], r["level"], r["success"]) for r in csv.DictReader(fh)] == [
            ("0", "0", ""),
            ("8", "1", "1.000"),
        ]


def test_bad_arguments_name_themselves(capsys):
    for argv, message in (
        (["--num-env-runners", "-1"], "--num-env-runners"),
        (["--batch-size", "4096", "--n-steps", "1024"], "--batch-size 4096 exceeds"),
        (["--action-centre", "cruise"], "--action-centre cruise needs --action-type velocity"),
        (["--curriculum-levels", "0.02:1"], "--curriculum-levels needs --curriculum"),
    ):
        with pytest.raises(SystemExit):
            rllib_ppo.main(argv)
        assert message in capsys.readouterr().err, argv


def test_bench_times_rllib_beside_sb3s_worker_rollouts(local_ray):
    """train.bench --backend sb3,rllib: both rates from the same run, the ratio of RLlib's
    to SB3's worker rollouts, and RLlib's rate per runner."""
    from train import bench

    out = bench.main(
        ["--env", ENV, "--env-kwargs", json.dumps({"time_limit": 1.0}), "--steps", "128", "--n-steps", "64",
         "--batch-size", "64", "--n-epochs", "1", "--n-envs", "2", "--single-steps", "20", "--rollouts", "workers",
         "--backend", "sb3,rllib", "--num-env-runners", "2", "--json"]
    )  # fmt: skip
    rllib, workers = out["rllib"], out["by_rollouts"]["workers"]
    assert out["backend"] == ["sb3", "rllib"] and rllib["ppo_steps"] == 128 and workers["ppo_steps"] == 128
    assert rllib["ppo_steps_per_s"] == pytest.approx(128 / rllib["ppo_wall_s"])
    assert rllib["per_runner_steps_per_s"] == pytest.approx(rllib["ppo_steps_per_s"] / 2)
    assert rllib["ratio_to_ideal"] == pytest.approx(rllib["ppo_steps_per_s"] / (2 * out["single_env_steps_per_s"]))
    assert out["rllib_to_sb3_workers"] == pytest.approx(rllib["ppo_steps_per_s"] / workers["ppo_steps_per_s"])


def test_bench_refuses_an_unknown_backend(capsys):
    from train import bench

    with pytest.raises(SystemExit):
        bench.main(["--backend", "sb3,jax"])
    assert "--backend must be sb3 and/or rllib, got 'jax'" in capsys.readouterr().err


def test_environments_of_a_runner_fly_their_own_training_seeds(monkeypatch):
    """RLlib gives every environment of a runner the same context: the second runner's
    two environments are ranks 2 and 3, the training seeds of train.common.env_factory's."""
    from train.common import env_factory

    monkeypatch.setattr(rllib_ppo, "_ENVS_MADE", 0)
    args = rllib_ppo.Args(env=ENV, env_kwargs={"time_limit": 1}, num_env_runners=2, num_envs_per_runner=2, n_steps=64,
                          batch_size=64)  # fmt: skip
    context = type("Context", (), {"worker_index": 2})()
    seeds = []
    for rank in (2, 3):
        ours, theirs = rllib_ppo.make_training_env(args, context), env_factory(ENV, args.gym_kwargs, rank, 0, "t")()
        try:
            ours.reset()
            theirs.reset()
            seeds.append((ours.get_wrapper_attr("last_seed"), theirs.get_wrapper_attr("last_seed")))
        finally:
            ours.close()
            theirs.close()
    assert seeds[0][0] == seeds[0][1] and seeds[1][0] == seeds[1][1] and seeds[0][0] != seeds[1][0]

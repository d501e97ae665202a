"""train.rollouts: rollouts flown inside the workers fill PPO's buffer as SB3's lock-step
collection does (where action sampling cannot make them differ), their stored values and
log-probabilities are the learner's own for the stored observations, and the callbacks
see every step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from train.rollouts import NumpyMlpPolicy, RolloutWorker, WorkerPPO, normalise_obs

N_STEPS = 16


class Clock(gym.Env):
    """Deterministic and blind to its actions: observation and reward follow the step
    count; ``end`` terminates at that step (``None``: only the time limit ends it)."""

    observation_space = spaces.Box(-50.0, 50.0, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, end: int | None = None):
        self.end, self.t = end, 0

    def _obs(self):
        return np.array([self.t / 5.0, np.sin(self.t), 1.0 + 0.3 * self.t**2], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, np.float32)), action  # clipped before the step
        self.t += 1
        done = self.end is not None and self.t == self.end
        return self._obs(), 0.5 * self.t - 1.0, done, False, {"is_success": done}


def _clock(end, rank):
    def thunk():
        return RolloutWorker(Monitor(TimeLimit(Clock(end), max_episode_steps=7), info_keywords=("is_success",)), rank)

    return thunk


class Record(BaseCallback):
    """Every step's step count, dones and finished episodes, as the callbacks see them."""

    def __init__(self):
        super().__init__()
        self.steps: list[tuple] = []
        self.rollout_ends = 0

    def _on_step(self) -> bool:
        episodes = [
            (i, info["episode"]["r"], info["episode"]["l"])
            for i, info in enumerate(self.locals["infos"])
            if "episode" in info
        ]
        self.steps.append((self.num_timesteps, tuple(bool(d) for d in self.locals["dones"]), tuple(episodes)))
        return True

    def _on_rollout_end(self) -> None:
        self.rollout_ends += 1


def _collected(cls, norm_obs: bool, subproc: bool = False, activation=th.nn.Tanh):
    """``cls`` after one rollout of N_STEPS on two clocks (time limit; terminal at 4)."""
    fns = [_clock(None, 0), _clock(4, 1)]
    venv = SubprocVecEnv(fns, start_method="spawn") if subproc else DummyVecEnv(fns)
    venv = VecNormalize(venv, norm_obs=norm_obs, norm_reward=True, gamma=0.9)
    model = cls(
        "MlpPolicy",
        venv,
        n_steps=N_STEPS,
        batch_size=N_STEPS,
        gamma=0.9,
        seed=0,
        device="cpu",
        policy_kwargs={"activation_fn": activation},
    )
    record = Record()
    _, callback = model._setup_learn(10 * N_STEPS, record)
    callback.on_training_start(locals(), globals())
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, N_STEPS)
    return model, record, venv


@pytest.fixture(scope="module")
def pair():
    lock, worker = _collected(PPO, norm_obs=False), _collected(WorkerPPO, norm_obs=False)
    yield lock, worker
    for _, _, venv in (lock, worker):
        venv.close()


def test_buffer_matches_lockstep_where_sampling_cannot_differ(pair):
    """Without observation normalisation the clocks fly the same episodes whatever the
    actions: observations, episode starts, the normalised rewards with the time-limit
    bootstrap, values, returns and advantages are PPO's own."""
    (lock, _, _), (worker, _, _) = pair
    a, b = lock.rollout_buffer, worker.rollout_buffer
    assert a.full and b.full
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.episode_starts, b.episode_starts)
    assert a.episode_starts[:, 0].sum() == 3 and a.episode_starts[:, 1].sum() == 4  # starts at 0, 7, 14; every 4
    np.testing.assert_allclose(b.values, a.values, atol=1e-6)
    np.testing.assert_allclose(b.rewards, a.rewards, atol=1e-6)
    np.testing.assert_allclose(b.returns, a.returns, atol=1e-5)
    np.testing.assert_allclose(b.advantages, a.advantages, atol=1e-5)
    assert not np.allclose(a.actions, b.actions)  # each drew its own actions
    v_lock, v_worker = lock.get_vec_normalize_env(), worker.get_vec_normalize_env()
    np.testing.assert_allclose(v_worker.ret_rms.var, v_lock.ret_rms.var, rtol=1e-12)
    np.testing.assert_array_equal(v_worker.returns, v_lock.returns)
    assert worker.num_timesteps == lock.num_timesteps == 2 * N_STEPS


def _flown(end):
    """One RolloutWorker's own answer to ``collect`` (N_STEPS, no normalisation)."""
    import io

    model = PPO("MlpPolicy", DummyVecEnv([_clock(end, 0)]), n_steps=8, batch_size=8, seed=0, device="cpu")
    buf = io.BytesIO()
    th.save(model.policy, buf)
    env = _clock(end, 0)()
    env.reset(seed=0)
    weights = {k: v.numpy() for k, v in model.policy.state_dict().items()}
    return model.policy, env.collect(N_STEPS, weights, None, buf.getvalue())


def test_truncation_is_bootstrapped_with_the_terminal_value():
    """At the time limit (steps 7 and 14) the worker returns V(terminal observation) for
    the learner to add as gamma * V; at a termination it returns nothing; the episode
    then restarts from the reset observation."""
    policy, out = _flown(None)
    assert sorted(out["infos"]) == [6, 13] and out["infos"][6]["TimeLimit.truncated"]
    terminal = th.as_tensor(np.array([[7 / 5, np.sin(7), 1 + 0.3 * 49]], np.float32))
    with th.no_grad():
        v7 = float(policy.predict_values(terminal))
    assert abs(v7) > 1e-4 and out["bootstrap"][6] == pytest.approx(v7, abs=1e-6)
    assert np.count_nonzero(out["bootstrap"]) == 2
    np.testing.assert_array_equal(out["obs"][7], Clock()._obs())  # the reset after step 7
    assert out["obs"].shape == (N_STEPS + 1, 3) and out["episode_starts"][[0, 7, 14]].all()
    _, ended = _flown(4)
    assert sorted(ended["infos"]) == [3, 7, 11, 15] and not ended["infos"][3]["TimeLimit.truncated"]
    assert not ended["bootstrap"].any() and ended["next_episode_start"]


def test_callbacks_see_every_step_and_episode(pair):
    (_, rec_lock, _), (_, rec_worker, _) = pair
    assert rec_worker.steps == rec_lock.steps
    assert [s[0] for s in rec_worker.steps] == list(range(2, 2 * N_STEPS + 1, 2))
    episodes = [e for s in rec_worker.steps for e in s[2]]
    assert (0, sum(0.5 * t - 1 for t in range(1, 8)), 7) in [(i, round(r, 6), n) for i, r, n in episodes]
    assert sum(1 for i, _, _ in episodes if i == 1) == 4  # env 1 ends every 4 steps
    assert rec_worker.rollout_ends == rec_lock.rollout_ends == 1


@pytest.mark.parametrize("activation, numpy_path", [(th.nn.Tanh, True), (th.nn.LeakyReLU, False)])
def test_stored_log_probs_and_values_are_the_learners_for_the_stored_obs(activation, numpy_path):
    """With observation normalisation: what the worker computed on its normalised
    observations is what the learner computes on the buffer's, so PPO's ratio starts at 1
    (in numpy for an MlpPolicy of Tanh layers, in torch for one it does not mirror); the
    statistics end as lock-step PPO's (the same observations, in another order)."""
    worker, _, venv = _collected(WorkerPPO, norm_obs=True, activation=activation)
    lock, _, venv_lock = _collected(PPO, norm_obs=True, activation=activation)
    assert (NumpyMlpPolicy.of(worker.policy) is not None) == numpy_path
    try:
        b = worker.rollout_buffer
        obs = th.as_tensor(b.observations.reshape(-1, 3))
        with th.no_grad():
            values, log_prob, _ = worker.policy.evaluate_actions(obs, th.as_tensor(b.actions.reshape(-1, 2)))
        np.testing.assert_allclose(values.numpy().ravel(), b.values.ravel(), atol=1e-5)
        np.testing.assert_allclose(log_prob.numpy(), b.log_probs.ravel(), atol=1e-5)
        np.testing.assert_allclose(venv.obs_rms.mean, venv_lock.obs_rms.mean, rtol=1e-6)  # float32 batch means
        np.testing.assert_allclose(venv.obs_rms.var, venv_lock.obs_rms.var, rtol=1e-6)
        assert venv.obs_rms.count == venv_lock.obs_rms.count
        # the first step was normalised with the statistics of the rollout's start (the reset)
        assert np.abs(b.observations).max() <= venv.clip_obs
    finally:
        venv.close()
        venv_lock.close()


def test_workers_in_subprocesses_fill_the_same_buffer(pair):
    """SubprocVecEnv workers: the same buffer as in-process ones (actions aside: each
    worker's sampling is seeded by its rank, the same in both)."""
    _, (in_process, _, _) = pair
    sub, _, venv = _collected(WorkerPPO, norm_obs=False, subproc=True)
    try:
        np.testing.assert_array_equal(sub.rollout_buffer.observations, in_process.rollout_buffer.observations)
        np.testing.assert_array_equal(sub.rollout_buffer.actions, in_process.rollout_buffer.actions)
        np.testing.assert_allclose(sub.rollout_buffer.log_probs, in_process.rollout_buffer.log_probs, atol=1e-6)
    finally:
        venv.close()


def test_numpy_policy_is_the_torch_policy():
    """NumpyMlpPolicy's mean, log-std and value are SB3's for a ReLU MlpPolicy of 32-16."""
    venv = DummyVecEnv([_clock(None, 0)])
    model = PPO(
        "MlpPolicy",
        venv,
        seed=3,
        device="cpu",
        policy_kwargs={"net_arch": [32, 16], "activation_fn": th.nn.ReLU, "log_std_init": -0.7},
    )
    fast = NumpyMlpPolicy.of(model.policy)
    fast.load({k: v.numpy() for k, v in model.policy.state_dict().items()})
    x = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    with th.no_grad():
        gauss = model.policy.get_distribution(th.as_tensor(x)).distribution
        v = model.policy.predict_values(th.as_tensor(x)).numpy().ravel()
    for i in range(5):
        mean, log_std = fast.distribution(x[i])
        np.testing.assert_allclose(mean, gauss.mean[i].numpy(), atol=1e-6)
        np.testing.assert_allclose(np.exp(log_std), gauss.stddev[i].numpy(), rtol=1e-6)
        assert fast.value(x[i]) == pytest.approx(float(v[i]), abs=1e-6)
    assert abs(float(v[0])) > 1e-3 and np.exp(log_std)[0] == pytest.approx(np.exp(-0.7), rel=1e-6)
    venv.close()


def test_normalise_obs_is_vecnormalizes_formula():
    venv = VecNormalize(DummyVecEnv([_clock(None, 0)]), clip_obs=2.0)
    venv.obs_rms.mean, venv.obs_rms.var = np.array([1.0, 0.0, 3.0]), np.array([4.0, 0.25, 1.0])
    raw = np.array([[3.0, 1.0, 10.0], [-1.0, -0.1, 3.0]], np.float32)
    stats = (venv.obs_rms.mean, venv.obs_rms.var, venv.epsilon, venv.clip_obs)
    np.testing.assert_array_equal(normalise_obs(raw, stats), venv.normalize_obs(raw).astype(np.float32))
    np.testing.assert_allclose(normalise_obs(raw, stats), [[1.0, 2.0, 2.0], [-1.0, -0.2, 0.0]], atol=1e-6)
    assert normalise_obs(raw, None).dtype == np.float32
    venv.close()


def test_worker_ppo_needs_rollout_workers():
    venv = DummyVecEnv([lambda: Monitor(TimeLimit(Clock(), 7))])
    model = WorkerPPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu")
    with pytest.raises(ValueError, match="RolloutWorker as their outermost wrapper"):
        model.learn(8)
    trained = WorkerPPO("MlpPolicy", DummyVecEnv([_clock(None, 0)]), n_steps=8, batch_size=8, device="cpu")
    trained.learn(8)
    assert trained._workers_have_policy
    trained.set_env(DummyVecEnv([_clock(None, 1)]))  # fresh workers: the policy goes again
    assert not trained._workers_have_policy
    trained.learn(8, reset_num_timesteps=False)
    assert trained.num_timesteps == 16
    with pytest.raises(RuntimeError, match="first call must pass the policy"):
        RolloutWorker(Clock()).collect(4, {}, None)

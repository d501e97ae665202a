"""PPO whose rollouts are flown inside the environment workers, not in lock step.

SB3's PPO steps its ``SubprocVecEnv`` in lock step: at every step the learner runs the
policy on all the observations, sends each worker its action and waits for the slowest
worker's answer.  On two cores that leaves a core idle during the learner's forward pass
and whenever one environment's step (a depth frame, a reset) is slower than the other's
(the figures: ``docs/benchmarks.md``, ``python -m train.bench``).  :class:`WorkerPPO`
sends every worker the policy's weights and the observation statistics once per
rollout; each worker flies its ``n_steps`` with its own copy of the policy
(:class:`RolloutWorker`, the outermost wrapper of its environment) and returns the
rollout; the learner fills SB3's ``RolloutBuffer``, replays the steps to the callbacks
and trains as PPO does.  No maintained library collects SB3 rollouts inside the
``SubprocVecEnv`` workers, hence this module.

What differs from PPO's own collection:

* **Observation statistics** (``VecNormalize``): the rollout is normalised with the
  statistics of its start; they are updated at its end with every observation the
  environments returned in it (the running mean and variance of PPO's step by step update,
  up to float32 rounding; PPO also normalises each step with the statistics of that step).
* **Rewards**: ``VecNormalize``'s running return and its normalisation are replayed step
  by step in the learner, exactly as PPO's ``VecNormalize`` does them; a time-limit
  truncation is bootstrapped with the value of the terminal observation, as PPO does.
* **Callbacks** see every step, with its ``dones`` and ``infos`` (every finished
  episode's info; empty dicts for the steps in between), after the rollout was flown: a
  callback that changes the environments takes effect from the next rollout
  (:class:`train.curriculum.CurriculumCallback` knows it:
  ``levels_between_rollouts``).  Stopping from a callback stops at the step it returns
  ``False``.
* **Sampling**: each worker draws its actions from a generator of its own, seeded from
  the run's seed and its rank.  For SB3's ``MlpPolicy`` (flattened input, Linear / Tanh /
  ReLU layers) the worker runs the network in numpy (:class:`NumpyMlpPolicy`: a
  batch-of-one forward there costs a fraction of torch's per-call overhead); any other
  policy runs in torch.

The saved model is an ordinary PPO zip: ``PPO.load`` reads it.  Box actions only, no
gSDE, no recurrent policy.
"""

from __future__ import annotations

import io

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["ROLLOUT_MODES", "NumpyMlpPolicy", "RolloutWorker", "WorkerPPO", "normalise_obs"]

#: ``train.ppo --rollouts``: SB3's lock-step collection, or :class:`WorkerPPO`'s.
ROLLOUT_MODES = ("lockstep", "workers")


def normalise_obs(obs: np.ndarray, stats: tuple | None) -> np.ndarray:
    """``VecNormalize``'s observation normalisation with ``stats = (mean, var, epsilon,
    clip)`` (``None``: unnormalised), cast to float32 as the rollout buffer stores it: the
    worker and the learner compute the same numbers."""
    if stats is None:
        return np.asarray(obs, dtype=np.float32)
    mean, var, epsilon, clip = stats
    return np.clip((obs - mean) / np.sqrt(var + epsilon), -clip, clip).astype(np.float32)


class NumpyMlpPolicy:
    """The Gaussian mean, log-std and value of an SB3 ``MlpPolicy`` in numpy, for one
    observation at a time; :meth:`of` gives ``None`` for any other policy."""

    _ACTIVATIONS = {th.nn.Tanh: np.tanh, th.nn.ReLU: lambda x: np.maximum(x, 0.0)}

    def __init__(self, pi_layers: list, vf_layers: list):
        self._pi_layers, self._vf_layers = pi_layers, vf_layers  # ("mlp_extractor.policy_net.0", fn) ...
        self._w: dict[str, np.ndarray] = {}

    @classmethod
    def of(cls, policy) -> NumpyMlpPolicy | None:
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor

        if type(policy) is not ActorCriticPolicy or not isinstance(policy.action_dist, DiagGaussianDistribution):
            return None
        if not all(
            isinstance(f, FlattenExtractor) for f in (policy.pi_features_extractor, policy.vf_features_extractor)
        ):
            return None
        layers = []
        for name in ("policy_net", "value_net"):
            seq, plan = getattr(policy.mlp_extractor, name), []
            for i, module in enumerate(seq):
                if isinstance(module, th.nn.Linear):
                    plan.append((f"mlp_extractor.{name}.{i}", None))
                elif type(module) in cls._ACTIVATIONS:
                    plan.append((None, cls._ACTIVATIONS[type(module)]))
                else:
                    return None
            layers.append(plan)
        return cls(*layers)

    def load(self, weights: dict) -> None:
        """The policy's ``state_dict`` as numpy arrays."""
        self._w = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}

    def _latent(self, x: np.ndarray, plan: list) -> np.ndarray:
        for name, fn in plan:
            x = x @ self._w[f"{name}.weight"].T + self._w[f"{name}.bias"] if name is not None else fn(x)
        return x

    def distribution(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, log_std)`` of the action for the flat observation ``x``."""
        latent = self._latent(np.ravel(x).astype(np.float32), self._pi_layers)
        return latent @ self._w["action_net.weight"].T + self._w["action_net.bias"], self._w["log_std"]

    def value(self, x: np.ndarray) -> float:
        latent = self._latent(np.ravel(x).astype(np.float32), self._vf_layers)
        return float((latent @ self._w["value_net.weight"].T + self._w["value_net.bias"])[0])


class RolloutWorker(gym.Wrapper):
    """The outermost wrapper of a training environment: remembers the last observation
    and flies whole rollouts with a copy of the learner's policy (:meth:`collect`, called
    through ``VecEnv.env_method``).

    :param seed: seed of this worker's action sampling (torch).
    """

    def __init__(self, env: gym.Env, seed: int = 0):
        super().__init__(env)
        self.sample_seed = int(seed)
        self._policy = self._fast = None
        self._rng = np.random.default_rng(self.sample_seed)
        self._generator: th.Generator | None = None
        self._obs: np.ndarray | None = None
        self._episode_start = True

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs, self._episode_start = obs, True
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._obs, self._episode_start = obs, bool(terminated or truncated)
        return obs, reward, terminated, truncated, info

    def _torch_step(self, x: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Action, its log-probability and the value for ``x``, by the torch policy."""
        with th.no_grad():
            x = th.as_tensor(x[None])
            gauss = self._policy.get_distribution(x).distribution  # a Normal (WorkerPPO checks)
            a = gauss.mean + gauss.stddev * th.randn(gauss.mean.shape, generator=self._generator)
            return a.numpy(), float(gauss.log_prob(a).sum()), float(self._policy.predict_values(x))

    def _value(self, x: np.ndarray) -> float:
        if self._fast is not None:
            return self._fast.value(x)
        with th.no_grad():
            return float(self._policy.predict_values(th.as_tensor(x[None])))

    def collect(self, n_steps: int, weights: dict, obs_stats: tuple | None, policy: bytes | None = None) -> dict:
        """Fly ``n_steps`` steps from the last observation with the policy of
        ``weights`` (numpy arrays of its ``state_dict``), resetting at every episode's
        end as ``SubprocVecEnv`` does.

        :param obs_stats: ``(mean, var, epsilon, clip)`` of the observation
            normalisation (``None``: none).
        :param policy: the pickled policy (``torch.save``), needed at the first call.
        :return: per step the raw observation seen (``obs``, ``n_steps + 1`` rows: the
            last is the next rollout's first), the unclipped ``actions``, raw
            ``rewards``, ``episode_starts``, ``values``, ``log_probs``, ``dones``,
            ``bootstrap`` (the terminal observation's value at a time-limit truncation,
            else 0), and ``infos`` (``{step: info}`` of the finished episodes).
        """
        if policy is not None:
            self._policy = th.load(io.BytesIO(policy), weights_only=False)
            self._fast = NumpyMlpPolicy.of(self._policy)
            self._generator = th.Generator().manual_seed(self.sample_seed)
            self._rng = np.random.default_rng(self.sample_seed)
        if self._policy is None:
            raise RuntimeError("RolloutWorker.collect: the first call must pass the policy")
        if self._obs is None:
            raise RuntimeError("RolloutWorker.collect: reset the environment first")
        pi, fast = self._policy, self._fast
        if fast is not None:
            fast.load(weights)
        else:
            pi.load_state_dict({k: th.as_tensor(v) for k, v in weights.items()})
            pi.set_training_mode(False)
        box = self.action_space
        n_act = int(np.prod(box.shape))
        obs_rows, actions, rewards = [self._obs], np.zeros((n_steps, n_act), np.float32), np.zeros(n_steps)
        starts, dones = np.zeros(n_steps, bool), np.zeros(n_steps, bool)
        values, log_probs, bootstrap = np.zeros(n_steps, np.float32), np.zeros(n_steps, np.float32), np.zeros(n_steps)
        infos = {}
        for t in range(n_steps):
            x = normalise_obs(self._obs, obs_stats)
            if fast is not None:
                mean, log_std = fast.distribution(x)
                std = np.exp(log_std)
                a = mean + std * self._rng.standard_normal(mean.shape).astype(np.float32)
                log_probs[t] = np.sum(-0.5 * ((a - mean) / std) ** 2 - log_std - 0.5 * np.log(2.0 * np.pi))
                values[t] = fast.value(x)
            else:
                a, log_probs[t], values[t] = self._torch_step(x)
            a = np.asarray(a, np.float32).reshape(box.shape)
            actions[t] = a.reshape(-1)
            starts[t] = self._episode_start
            obs, reward, terminated, truncated, info = self.env.step(np.clip(a, box.low, box.high))
            rewards[t] = reward
            if terminated or truncated:
                dones[t] = True
                info = dict(info, **{"TimeLimit.truncated": bool(truncated and not terminated)})
                if truncated and not terminated:
                    bootstrap[t] = self._value(normalise_obs(obs, obs_stats))
                infos[t] = info
                obs, _ = self.env.reset()
            self._obs, self._episode_start = obs, bool(dones[t])
            obs_rows.append(obs)
        last_value = self._value(normalise_obs(self._obs, obs_stats))
        return {
            "obs": np.asarray(obs_rows),
            "actions": actions,
            "rewards": rewards,
            "episode_starts": starts,
            "values": values,
            "log_probs": log_probs,
            "dones": dones,
            "bootstrap": bootstrap,
            "infos": infos,
            "last_value": last_value,
            "next_episode_start": self._episode_start,
        }


class WorkerPPO(PPO):
    """SB3's PPO with :meth:`collect_rollouts` flown inside the workers (see the module
    docstring).  Its environments must each have :class:`RolloutWorker` outermost
    (``train.common.env_factory(..., worker_rollouts=True)``)."""

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy.action_dist, DiagGaussianDistribution) or self.use_sde:
            raise ValueError("WorkerPPO flies a diagonal Gaussian policy on Box actions (no gSDE)")
        self._workers_have_policy = False

    def set_env(self, env, force_reset: bool = True) -> None:
        """SB3's ``set_env``; new environments' workers get the whole policy again."""
        super().set_env(env, force_reset)
        self._workers_have_policy = False

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        if not env.has_attr("collect"):
            raise ValueError("WorkerPPO: the environments need RolloutWorker as their outermost wrapper")
        self.policy.set_training_mode(False)
        vn = self.get_vec_normalize_env()
        stats = None
        if vn is not None and vn.norm_obs:
            stats = (vn.obs_rms.mean.copy(), vn.obs_rms.var.copy(), vn.epsilon, vn.clip_obs)
        weights = {k: v.detach().cpu().numpy() for k, v in self.policy.state_dict().items()}
        policy = None
        if not getattr(self, "_workers_have_policy", False):
            buf = io.BytesIO()
            th.save(self.policy, buf)
            policy = buf.getvalue()
        rollout_buffer.reset()
        callback.on_rollout_start()
        parts = env.env_method("collect", n_rollout_steps, weights, stats, policy)
        self._workers_have_policy = True
        per_step = ("obs", "actions", "rewards", "episode_starts", "values", "log_probs", "dones", "bootstrap")
        stack = {k: np.stack([p[k] for p in parts], axis=1) for k in per_step}  # (step, env, ...)
        last_value = np.array([p["last_value"] for p in parts], dtype=np.float32)
        next_start = np.array([p["next_episode_start"] for p in parts], dtype=bool)
        raw_obs = stack["obs"]  # (n_steps + 1, n_envs, ...)
        seen = normalise_obs(raw_obs, stats)
        rewards = stack["rewards"].astype(np.float64)
        if vn is not None and vn.training and vn.norm_obs:
            vn.obs_rms.update(raw_obs[1:].reshape(-1, *raw_obs.shape[2:]))
        for t in range(n_rollout_steps):
            dones = stack["dones"][t]
            infos = [p["infos"].get(t, {}) for p in parts]
            r = rewards[t]
            if vn is not None:
                if vn.training:
                    vn.returns = vn.returns * vn.gamma + r
                    vn.ret_rms.update(vn.returns)
                r = vn.normalize_reward(r).astype(np.float64)
                vn.returns[dones] = 0
            self.num_timesteps += env.num_envs
            callback.update_locals({"infos": infos, "dones": dones, "rewards": r, "new_obs": seen[t + 1]})
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            r = r + self.gamma * stack["bootstrap"][t]
            rollout_buffer.add(
                seen[t],
                stack["actions"][t],
                r,
                stack["episode_starts"][t],
                th.as_tensor(stack["values"][t]),
                th.as_tensor(stack["log_probs"][t]),
            )
        self._last_obs = seen[-1]
        self._last_episode_starts = next_start
        rollout_buffer.compute_returns_and_advantage(last_values=th.as_tensor(last_value), dones=next_start)
        callback.on_rollout_end()
        return True

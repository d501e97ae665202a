"""Shared pieces of the training entry points: environments, seeds, atomic files, the
policy zip (SB3 PPO zip plus ``hunt_gym.json``) and evaluation on validation seeds.

``train.ppo`` and ``train.distill`` each read top to bottom in their own file; what they
both need lives here, once.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from policies.learned import FORMAT, META_NAME, hover_offset

__all__ = [
    "TaskOptions",
    "HoverOffsetAction",
    "TrainSeeds",
    "hover_offset",
    "make_env",
    "env_factory",
    "atomic_path",
    "write_json",
    "policy_meta",
    "obs_norm_dict",
    "write_policy_zip",
    "ppo_for_spaces",
    "evaluate",
    "summarise",
    "set_torch_threads",
]


@dataclass
class TaskOptions:
    """The task a training or evaluation command flies: the command-line options
    ``train.ppo``, ``train.distill`` and ``train.evaluate`` share (their ``Args`` derive
    from it)."""

    env: str = "HuntForest-v0"
    """environment id"""
    action_type: str = "ctbr"
    """thrusts or ctbr"""
    env_kwargs: dict = field(default_factory=dict)
    """further gym.make keywords, a JSON object, e.g. {"time_limit": 2}"""

    def __post_init__(self):
        import hunt_env

        if self.env not in hunt_env.ENV_IDS:
            raise ValueError(f"--env must be one of {', '.join(hunt_env.ENV_IDS)}, got {self.env!r}")
        if self.action_type not in ("thrusts", "ctbr"):
            raise ValueError(f"--action-type must be thrusts or ctbr, got {self.action_type!r}")
        if "action_type" in self.env_kwargs:
            raise ValueError("give the action type with --action-type, not in --env-kwargs")

    @property
    def gym_kwargs(self) -> dict:
        """``gym.make`` keywords: ``env_kwargs`` with the action type."""
        return {**self.env_kwargs, "action_type": self.action_type}


class HoverOffsetAction(gym.ActionWrapper):
    """``env.step(clip(a + hover_offset, -1, 1))``: a learner's zero action hovers.

    PPO's initial Gaussian is centred on zero; centred on the raw action space it would
    command half of full thrust (two g) and leave through the ceiling.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.offset = hover_offset(env.unwrapped.published)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def action(self, action):
        return np.clip(np.asarray(action, dtype=np.float32) + self.offset, -1.0, 1.0)


class TrainSeeds(gym.Wrapper):
    """Every ``reset`` without a seed draws one from a training suite (``eval.seeds``),
    so every training episode is a ``train`` seed; an explicit test seed is refused."""

    def __init__(self, env: gym.Env, rng_seed: int, suite: str = "train", caller: str = "training"):
        from eval.seeds import SUITES

        super().__init__(env)
        if suite == "test":
            raise ValueError(f"{caller} may not draw from the held-out 'test' suite")
        self.suite = SUITES[suite]
        self.caller = caller
        self._rng = np.random.default_rng(rng_seed)
        self.last_seed: int | None = None

    def reset(self, *, seed: int | None = None, options=None):
        from eval.seeds import check_training_seeds

        if seed is None:
            seed = int(self._rng.integers(self.suite.start, self.suite.stop))
        check_training_seeds([seed], self.caller)
        self.last_seed = int(seed)
        return self.env.reset(seed=int(seed), options=options)


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, hover_centred: bool = True):
    """``gym.make`` + :class:`HoverOffsetAction` (optional) +
    :class:`hunt_env.FlattenHuntObservation`."""
    import hunt_env

    env = gym.make(env_id, **dict(env_kwargs or {}))
    if hover_centred:
        env = HoverOffsetAction(env)
    return hunt_env.FlattenHuntObservation(env)


def env_factory(env_id: str, env_kwargs: Mapping[str, Any], rank: int, seed: int, caller: str) -> Callable[[], gym.Env]:
    """A picklable thunk for ``SubprocVecEnv``: flattened, hover-centred, training seeds,
    ``Monitor`` recording ``is_success`` and the termination reason."""

    def thunk():
        from stable_baselines3.common.monitor import Monitor

        env = make_env(env_id, env_kwargs)
        env = TrainSeeds(env, rng_seed=seed * 1000 + rank, caller=caller)
        return Monitor(env, info_keywords=("is_success", "termination"))

    return thunk


# --------------------------------------------------------------------------- files
@contextlib.contextmanager
def atomic_path(path: str, suffix: str | None = None) -> Iterator[str]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``
    (``os.replace``, atomic on one file system), on failure removed.  An interrupted
    write never leaves a half-written ``path``."""
    directory = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(directory, exist_ok=True)
    base = os.path.basename(path)
    ext = suffix if suffix is not None else os.path.splitext(base)[1]
    tmp = os.path.join(directory, f".{base}.tmp-{os.getpid()}-{time.monotonic_ns()}{ext}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_json(path: str, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(obj, fh, indent=2, sort_keys=True, default=_json_default)
            fh.write("\n")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    return str(o)


def obs_norm_dict(mean, var, epsilon: float = 1e-8, clip: float = 10.0) -> dict:
    """Observation statistics in the ``hunt_gym.json`` layout (VecNormalize's formula)."""
    return {
        "mean": np.asarray(mean, dtype=np.float64).tolist(),
        "var": np.asarray(var, dtype=np.float64).tolist(),
        "epsilon": float(epsilon),
        "clip": float(clip),
    }


def policy_meta(
    method: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    probe_env,
    net_arch: Mapping[str, Sequence[int]],
    activation: str,
    obs_norm: dict | None,
    train_config: Mapping[str, Any],
    log_std_init: float = 0.0,
) -> dict:
    """The ``hunt_gym.json`` of a policy (see :mod:`policies.learned`).

    :param probe_env: the Dict environment (for spaces and published parameters).
    """
    from policies.learned import flat_observation_info

    obs_dim, grid, action_type = flat_observation_info(probe_env)
    return {
        "format": FORMAT,
        "method": method,
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs),
        "action_type": action_type,
        "obs_dim": obs_dim,
        "depth_grid": list(grid) if grid else None,
        "action_dim": 4,
        "action_offset": hover_offset(probe_env.unwrapped.published).tolist(),
        "net_arch": {"pi": list(net_arch["pi"]), "vf": list(net_arch["vf"])},
        "activation": activation,
        "log_std_init": float(log_std_init),
        "obs_norm": obs_norm,
        "train": dict(train_config),
    }


def write_policy_zip(model, path: str, meta: dict) -> None:
    """``model.save`` plus ``hunt_gym.json`` inside the zip, written atomically."""
    if not path.endswith(".zip"):
        raise ValueError(f"policy path must end with .zip, got {path!r}")
    with atomic_path(path, suffix=".zip") as tmp:
        model.save(tmp)
        with zipfile.ZipFile(tmp, "a", compression=zipfile.ZIP_DEFLATED) as archive:
            archive.writestr(META_NAME, json.dumps(meta, indent=2, default=_json_default))


class _SpacesEnv(gym.Env):
    """Spaces only, for building an SB3 model without a simulator (saving a student)."""

    def __init__(self, obs_dim: int):
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):  # pragma: no cover - never stepped
        raise RuntimeError("_SpacesEnv is for building models only")


def ppo_for_spaces(obs_dim: int, net_arch, activation: str, log_std_init: float = 0.0, **ppo_kwargs):
    """An SB3 ``PPO`` on a flattened observation of length ``obs_dim`` with no simulator
    behind it: the container in which a distilled student is saved."""
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: _SpacesEnv(obs_dim)])
    return PPO(
        "MlpPolicy",
        venv,
        policy_kwargs=dict(
            net_arch=dict(net_arch),
            activation_fn={"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[activation],
            log_std_init=log_std_init,
        ),
        device="cpu",
        **ppo_kwargs,
    )


def set_torch_threads(n: int) -> None:
    import torch as th

    th.set_num_threads(max(1, int(n)))


# --------------------------------------------------------------------------- evaluation
def _init_eval_worker():
    import os as _os

    _os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch as th

    th.set_num_threads(1)
    from policies.learned import register

    register()


def _run_spec(spec):
    from eval.rollout import run_episode

    return run_episode(spec)


def evaluate(
    policy_spec: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    n_episodes: int,
    safety_filter: bool = False,
    workers: int = 2,
    offset: int = 0,
    timeout_s: float = 600.0,
) -> list[dict]:
    """Fly ``policy_spec`` on the first ``n_episodes`` *validation* seeds with the one
    rollout loop (:func:`eval.rollout.run_episode`) in ``workers`` processes.

    :return: the episode records (seed order).
    """
    import multiprocessing as mp

    from eval.rollout import EpisodeSpec
    from eval.seeds import training_seeds

    seeds = training_seeds(n_episodes, suite="validation", offset=offset, caller="train evaluation")
    specs = [
        EpisodeSpec(env_id, policy_spec, s, dict(env_kwargs), safety_filter=safety_filter, timeout_s=timeout_s)
        for s in seeds
    ]
    if workers <= 0:
        _init_eval_worker()
        records = [_run_spec(s) for s in specs]
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(specs)), initializer=_init_eval_worker) as pool:
            records = pool.map(_run_spec, specs, chunksize=1)
    return sorted(records, key=lambda r: r["seed"])


def summarise(records: Sequence[dict]) -> dict:
    """Success rate, collisions (tree/building/ground contact) and crashes of records."""
    n = len(records)
    ok = [r for r in records if r["status"] == "ok" and r["metrics"]]
    terms = [r["metrics"]["termination"] for r in ok]
    out = {
        "episodes": n,
        "failed": n - len(ok),
        "success_rate": sum(t == "success" for t in terms) / n if n else float("nan"),
        "collisions": sum(t in ("collision", "floor") for t in terms),
        "crashes": sum(t not in ("success", "timeout") for t in terms),
        "terminations": {t: terms.count(t) for t in sorted(set(map(str, terms)))},
        "mean_return": float(np.mean([r["metrics"]["return"] for r in ok])) if ok else float("nan"),
        "mean_duration_s": float(np.mean([r["metrics"]["duration_s"] for r in ok])) if ok else float("nan"),
    }
    rates = [r["metrics"].get("filter_intervention_rate") for r in ok]
    changes = [r["metrics"].get("filter_mean_action_change") for r in ok]
    if any(v is not None for v in rates):
        out["filter_intervention_rate"] = float(np.mean([v for v in rates if v is not None]))
        out["filter_mean_action_change"] = float(np.mean([v for v in changes if v is not None]))
    return out

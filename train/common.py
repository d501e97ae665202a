"""Shared pieces of the training entry points: their common options, the training
environment and its seeds, the policy zip (SB3 PPO zip plus ``hunt_gym.json``) and
evaluation on validation seeds through the one rollout loop (:mod:`eval.rollout`).

``train.ppo``, ``train.distill`` and ``train.student`` each read top to bottom in their
own file; what several of them need lives here, once.  Files are written with
:mod:`eval.io`'s atomic writers.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from eval.io import dumps, write_bytes_atomic
from eval.metrics import MOVING_SPEED
from eval.rollout import EpisodeSpec, RolloutOptions, make_env
from hunt_env.actions import action_type, hover_action
from hunt_env.camera import course_outside_view
from hunt_env.validation import check_at_least, check_choice
from policies.learned import FORMAT, META_NAME

__all__ = [
    "TaskOptions",
    "TrainOptions",
    "ACTION_CENTRES",
    "centre_action",
    "HoverOffsetAction",
    "FilterPenalty",
    "FILTER_INFO_KEYS",
    "Shaping",
    "REWARDS",
    "ShapingPenalty",
    "episode_info_keys",
    "TrainSeeds",
    "training_env",
    "env_factory",
    "policy_meta",
    "obs_norm_dict",
    "write_policy_zip",
    "write_vecnormalize",
    "evaluate",
    "summarise",
    "set_torch_threads",
]

ACTIVATIONS = ("relu", "tanh")


@dataclass
class TaskOptions:
    """The task a training or evaluation command flies: the command-line options
    ``train.ppo``, ``train.distill`` and ``train.evaluate`` share (their ``Args`` derive
    from it)."""

    env: str = "HuntForest-v0"
    """environment id"""
    action_type: str = "ctbr"
    """thrusts, ctbr or velocity"""
    env_kwargs: dict = field(default_factory=dict)
    """further gym.make keywords, a JSON object, e.g. {"time_limit": 2}"""

    def __post_init__(self):
        import hunt_env

        post_init = getattr(super(), "__post_init__", None)
        if post_init is not None:  # the other options of a command deriving from several
            post_init()
        if self.env not in hunt_env.ENV_IDS:
            raise ValueError(f"--env must be one of {', '.join(hunt_env.ENV_IDS)}, got {self.env!r}")
        action_type(self.action_type, what="--action-type")
        if "action_type" in self.env_kwargs:
            raise ValueError("give the action type with --action-type, not in --env-kwargs")

    @property
    def gym_kwargs(self) -> dict:
        """``gym.make`` keywords: ``env_kwargs`` with the action type."""
        return {**self.env_kwargs, "action_type": self.action_type}


@dataclass
class TrainOptions(TaskOptions):
    """What ``train.ppo`` takes beyond the task: the network, the seed, the outputs and
    the final validation."""

    net_arch: tuple[int, ...] = (64, 64)
    """actor hidden layers"""
    vf_arch: tuple[int, ...] = (64, 64)
    """critic hidden layers"""
    activation: str = "tanh"
    """relu or tanh"""
    batch_size: int = 256
    """minibatch size"""
    seed: int = 0
    """seed of the learner and of its random draws"""
    out: str = "runs"
    """output folder"""
    torch_threads: int = 1
    """torch threads of the learner"""
    eval_episodes: int = 0
    """evaluate the final policy on this many validation seeds at the end (0: skip)"""

    def __post_init__(self):
        super().__post_init__()
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"--activation must be relu or tanh, got {self.activation!r}")
        check_at_least("--batch-size", self.batch_size, 1)
        check_at_least("--eval-episodes", self.eval_episodes, 0)


#: What a learner's zero action flies (``--action-centre``): ``hover`` (every action type)
#: or ``cruise`` (``velocity`` only: straight ahead at the task's commanded speed).
ACTION_CENTRES = ("hover", "cruise")


def centre_action(env: gym.Env, centre: str = "hover") -> np.ndarray:
    """The normalised action (4,) float32 a learner's zero action stands for.

    ``hover``: the action type's hover action (:func:`hunt_env.actions.hover_action`).
    ``cruise`` (``velocity`` only): forward at the task's commanded speed ``v^loiter`` in
    the heading frame, level, no yaw rate, the start Aerial Gym's depth-navigation PPO
    flies from; the policy learns the deviations (dodging, climbing, turning).  A
    curriculum that changes the commanded speed leaves this offset at the task's own.
    """
    if centre not in ACTION_CENTRES:
        raise ValueError(f"action centre must be one of {ACTION_CENTRES}, got {centre!r}")
    published = env.unwrapped.published
    if centre == "hover":
        return hover_action(published.action_type, published.vehicle)
    if published.action_type != "velocity":
        raise ValueError(f"the cruise action centre needs the velocity action type, got {published.action_type!r}")
    speed = float(env.unwrapped.spec_task.speed)
    cruise = action_type("velocity").from_command(published.vehicle, ((speed, 0.0, 0.0), 0.0))
    if abs(cruise[0]) > 1.0:
        raise ValueError(f"the task's speed {speed} m/s exceeds the velocity action's full scale")
    return cruise.astype(np.float32)


class HoverOffsetAction(gym.ActionWrapper):
    """Steps the environment with ``clip(a + offset, -1, 1)``: a learner's zero action
    hovers (``hunt_env.actions.hover_action``), or with ``centre="cruise"`` flies ahead at
    the commanded speed (:func:`centre_action`).

    PPO's initial Gaussian is centred on zero; centred on the raw action space it would
    command half of full thrust (two g) and leave through the ceiling.
    """

    def __init__(self, env: gym.Env, centre: str = "hover"):
        super().__init__(env)
        self.offset = centre_action(env, centre)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def action(self, action):
        return np.clip(np.asarray(action, dtype=np.float32) + self.offset, -1.0, 1.0)


#: What :class:`FilterPenalty` adds to every step's ``info`` (the episode's counts so far),
#: and so what ``Monitor`` records at an episode's end.
FILTER_INFO_KEYS = ("filter_changed", "filter_infeasible", "filter_penalty")


class FilterPenalty(gym.Wrapper):
    """Safe RL's reward: ``reward - penalty * change`` of a
    :class:`policies.safety_filter.SafetyFilterWrapper` inside it, where ``change`` is
    ``|executed - proposed|_2`` in normalised action units (0 when the proposal passed).

    The learner is paid for proposing what the filter admits, so that it does not lean on
    the filter.  ``info`` carries the episode's counts so far (:data:`FILTER_INFO_KEYS`),
    read from the filter's own ``filter_stats``: steps it changed (every status but
    ``pass``), steps it found infeasible (the brake flew), and the penalty paid.
    """

    def __init__(self, env: gym.Env, penalty: float):
        from policies.safety_filter import SafetyFilterWrapper

        super().__init__(env)
        check_at_least("filter penalty", penalty, 0.0)
        inner = env
        while not isinstance(inner, SafetyFilterWrapper):
            if not isinstance(inner, gym.Wrapper):
                raise TypeError("FilterPenalty needs a SafetyFilterWrapper inside it")
            inner = inner.env
        self.safety_filter_env = inner
        self.penalty = float(penalty)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        stats = self.safety_filter_env.filter_stats
        counts = {
            "filter_changed": float(stats["steps"] - stats["pass"]),
            "filter_infeasible": float(stats["infeasible"]),
            "filter_penalty": self.penalty * stats["action_change_sum"],
        }
        cost = self.penalty * float(info["safety_filter"]["change"])
        return obs, float(reward) - cost, terminated, truncated, {**info, **counts}


@dataclass(frozen=True)
class Shaping:
    """Training-only shaping weights (:class:`ShapingPenalty`), each per metre flown."""

    clearance: float = 0.0
    """reward lost per metre flown at an obstacle's surface, falling linearly to 0 at ``margin``"""
    margin: float = 1.0
    """clearance [m] from the body centre below which the clearance term starts"""
    view: float = 0.0
    """reward lost per metre flown (faster than :data:`eval.metrics.MOVING_SPEED`) in a
    horizontal direction outside the depth camera's horizontal field of view"""
    cap: float = 5.0
    """the most an episode loses to the shaping in all"""

    def __post_init__(self):
        for name in ("clearance", "view", "cap"):
            check_at_least(f"shaping {name}", getattr(self, name), 0.0)
        if not self.margin > 0.0:
            raise ValueError(f"shaping margin must be > 0 m, got {self.margin!r}")

    @property
    def active(self) -> bool:
        return self.cap > 0.0 and (self.clearance > 0.0 or self.view > 0.0)

    def check_cap(self, task) -> None:
        """Raise ``ValueError`` unless ``cap`` is below the smallest gap between the return
        ranges of ``task``'s crash, timeout and success
        (:meth:`hunt_env.tasks._Task.return_bounds`): what the shaping may take from an
        episode without reordering them."""
        b = task.return_bounds()
        gap = min(b["timeout"][0] - b["crash"][1], b["success"][0] - b["timeout"][1])
        if not self.cap < gap:
            raise ValueError(
                f"shaping cap {self.cap} must be below {gap:.2f}, the gap between this task's "
                "crash, timeout and success returns"
            )


class ShapingPenalty(gym.Wrapper):
    """Training-only shaping on ground truth the learner never observes: each step the
    reward loses ``dt * (clearance * max(0, 1 - d / margin) * |v| + view * out_of_view *
    |v_xy|)``, where ``d`` is ``info["nearest_obstacle"]`` (metres from the body centre to
    the nearest obstacle surface), ``v`` the true velocity and ``out_of_view`` 1 when the
    horizontal velocity ``v_xy`` is faster than :data:`eval.metrics.MOVING_SPEED` and
    outside the depth camera's horizontal field of view (the board's ``blind_course_share``
    counts the same steps).

    Both are paid per metre flown: per second of flight they would pay the learner to
    rush to the goal (the episode ends sooner, with less paid), and as a share of the
    time limit, like the environment's own shaping terms, they are too faint beside the
    crash penalty to teach avoidance.  The same path costs the same at any speed and
    control rate.  The episode's total is capped at ``cap``, below the gap between the
    task's crash, timeout and success returns (:meth:`Shaping.check_cap`), so every
    success still out-earns every timeout and every timeout every crash.  The
    environment's reward and every leaderboard figure stay as they are;
    ``info["shaping_penalty"]`` is the episode's total so far.
    """

    def __init__(self, env: gym.Env, shaping: Shaping):
        super().__init__(env)
        shaping.check_cap(env.unwrapped.task)
        self.shaping = shaping
        self._fov_h = env.unwrapped.camera.fov_h
        self._dt = env.unwrapped.ctrl_dt
        self._total = 0.0

    def reset(self, **kwargs):
        self._total = 0.0
        return self.env.reset(**kwargs)

    def terms(self, info: Mapping[str, Any]) -> tuple[float, float]:
        """``(closeness, out_of_view)`` of a step's ``info``, each in [0, 1]
        (:func:`hunt_env.camera.course_outside_view`)."""
        closeness = max(0.0, 1.0 - float(info["nearest_obstacle"]) / self.shaping.margin)
        out = float(course_outside_view(info["v_W"], info["q_W"], self._fov_h, MOVING_SPEED))
        return closeness, out

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        s = self.shaping
        closeness, out = self.terms(info)
        v = np.asarray(info["v_W"], dtype=float)
        per_second = s.clearance * closeness * float(np.linalg.norm(v)) + s.view * out * float(np.hypot(v[0], v[1]))
        cost = min(per_second * self._dt, s.cap - self._total)
        self._total += cost
        return obs, float(reward) - cost, terminated, truncated, {**info, "shaping_penalty": self._total}


def episode_info_keys(safety_filter: bool, shaping: bool) -> tuple[str, ...]:
    """The per-episode counts a training environment adds to ``Monitor``'s record: the
    filter's (:data:`FILTER_INFO_KEYS`) and the shaping's total."""
    return (FILTER_INFO_KEYS if safety_filter else ()) + (("shaping_penalty",) if shaping else ())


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


#: The rewards a learner may train on: the task's, or the learned adversary's.
REWARDS = ("task", "adversary")


def training_env(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    filter_penalty: float | None = None,
    hover_offset: bool = True,
    centre: str = "hover",
    shaping: Shaping | None = None,
    reward: str = "task",
) -> gym.Env:
    """What a learner steps: :func:`eval.rollout.make_env` + :class:`HoverOffsetAction` +
    :class:`hunt_env.FlattenHuntObservation`; with ``filter_penalty`` (safe RL) the safety
    filter on the actions (:class:`policies.safety_filter.SafetyFilterWrapper`) and
    :class:`FilterPenalty` between them, so that the filter sees the action flown.

    ``hover_offset=False`` leaves out :class:`HoverOffsetAction`: for a policy that adds
    the hover action itself (a self-contained student, :class:`policies.students.OffsetHead`),
    whose output is already the environment's action.  ``centre``: what the learner's zero
    action flies (:func:`centre_action`).  ``shaping``: :class:`ShapingPenalty` on the
    reward, next to the environment's own.  ``reward``: ``task`` (the environment's) or
    ``adversary`` (:class:`train.adversary.AdversaryReward`: paid to crash)."""
    import hunt_env

    check_choice("reward", reward, REWARDS)
    env = make_env(env_id, env_kwargs)
    if reward == "adversary":
        from train.adversary import AdversaryReward

        env = AdversaryReward(env)
    if shaping is not None and shaping.active:
        env = ShapingPenalty(env, shaping)
    if filter_penalty is not None:
        from policies.safety_filter import SafetyFilterWrapper

        env = FilterPenalty(SafetyFilterWrapper(env), filter_penalty)
    return hunt_env.FlattenHuntObservation(HoverOffsetAction(env, centre) if hover_offset else env)


def env_factory(
    env_id: str,
    env_kwargs: Mapping[str, Any],
    rank: int,
    seed: int,
    caller: str,
    filter_penalty: float | None = None,
    hover_offset: bool = True,
    centre: str = "hover",
    shaping: Shaping | None = None,
    worker_rollouts: bool = False,
    reward: str = "task",
) -> Callable[[], gym.Env]:
    """A picklable thunk for ``SubprocVecEnv``: :func:`training_env` on training seeds,
    ``Monitor`` recording ``is_success`` and the termination reason (and, with the filter,
    its counts :data:`FILTER_INFO_KEYS`); with ``worker_rollouts``
    :class:`train.rollouts.RolloutWorker` outermost, for :class:`train.rollouts.WorkerPPO`
    (its sampling seeded from ``seed`` and ``rank``)."""

    def thunk():
        from stable_baselines3.common.monitor import Monitor

        inner = training_env(env_id, env_kwargs, filter_penalty, hover_offset, centre, shaping, reward)
        env = TrainSeeds(inner, rng_seed=seed * 1000 + rank, caller=caller)
        extra = episode_info_keys(filter_penalty is not None, shaping is not None and shaping.active)
        env = Monitor(env, info_keywords=("is_success", "termination", *extra))
        if worker_rollouts:
            from train.rollouts import RolloutWorker

            env = RolloutWorker(env, seed=seed * 1000 + rank)
        return env

    return thunk


# --------------------------------------------------------------------------- the policy zip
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
    centre: str = "hover",
) -> dict:
    """The ``hunt_gym.json`` of a policy (see :mod:`policies.learned`).

    :param probe_env: the Dict environment (for spaces and published parameters).
    :param centre: what the policy's zero action flies; its :func:`centre_action` is the
        ``action_offset``.
    """
    from policies.learned import flat_observation_info

    obs_dim, grid, action_name = flat_observation_info(probe_env)
    return {
        "format": FORMAT,
        "method": method,
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs),
        "action_type": action_name,
        "obs_dim": obs_dim,
        "depth_grid": list(grid) if grid else None,
        "action_dim": 4,
        "action_offset": centre_action(probe_env, centre).tolist(),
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
    buffer = io.BytesIO()
    model.save(buffer)
    with zipfile.ZipFile(buffer, "a", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(META_NAME, dumps(meta, indent=2))
    write_bytes_atomic(path, buffer.getvalue())


def write_vecnormalize(venv, path: str) -> None:
    """SB3's ``VecNormalize.save`` (a pickle of the wrapper, without the environments it
    wraps), written atomically; ``VecNormalize.load`` reads it."""
    write_bytes_atomic(path, pickle.dumps(venv))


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


def set_torch_threads(n: int) -> None:
    import torch as th

    th.set_num_threads(max(1, int(n)))


# --------------------------------------------------------------------------- evaluation
def evaluate(
    policy_spec: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    n_episodes: int,
    safety_filter: bool = False,
    options: RolloutOptions | None = None,
    offset: int = 0,
) -> list[dict]:
    """Fly ``policy_spec`` on the first ``n_episodes`` *validation* seeds through the one
    rollout loop (:func:`eval.rollout.run_episodes`).

    :param options: workers, backend, per-episode timeout, progress bar (default
        :class:`eval.rollout.RolloutOptions`).
    :return: the episode records (seed order); a failed episode is a record with
        ``status="failed"``.
    """
    from eval.seeds import training_seeds

    options = options or RolloutOptions()
    seeds = training_seeds(n_episodes, suite="validation", offset=offset, caller="train evaluation")
    specs = [
        EpisodeSpec(
            env_id, policy_spec, s, dict(env_kwargs), safety_filter=safety_filter, timeout_s=options.episode_timeout
        )
        for s in seeds
    ]
    desc = f"validation {policy_spec}" + (" + filter" if safety_filter else "")
    return sorted(options.run(specs, desc=desc), key=lambda r: r["seed"])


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

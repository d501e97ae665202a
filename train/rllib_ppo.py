"""PPO on RLlib's new API stack (RLModule, Learner, EnvRunner, ConnectorV2) on the
flattened observation of a ``Hunt*-v0`` environment, exported to an SB3 PPO zip.

::

    python -m train.rllib_ppo --env HuntTraverse-v0 --num-env-runners 2 --total-timesteps 300000 \
        --out runs/rllib_traverse
    ray start --head --num-cpus 2 --include-dashboard false    # or a cluster of several machines
    python -m train.rllib_ppo --env HuntTraverse-v0 --num-env-runners 2 --address auto \
        --total-timesteps 300000 --out runs/rllib_traverse
    ray stop
    python -m train.rllib_ppo ... --curriculum --action-type velocity --action-centre cruise

The environments are :mod:`train.ppo`'s (:func:`train.common.env_factory`: hover- or
cruise-centred actions, :class:`hunt_env.FlattenHuntObservation`, training seeds only,
``Monitor``, the shaping of ``--clearance-penalty`` / ``--view-penalty``), one per
EnvRunner (``--num-env-runners``, each a Ray actor with one CPU; 0: the driver samples;
``--num-envs-per-runner`` more, stepped in turn by the runner).
What ``train.ppo`` gets from ``VecNormalize`` comes here from RLlib's own pieces and
gymnasium's wrappers:

* **observations**: RLlib's :class:`~ray.rllib.connectors.env_to_module.MeanStdFilter`
  connector, ``clip((x - mean) / (std + 1e-6), -10, 10)``, its statistics merged over the
  runners after every iteration;
* **rewards** (``--norm-reward``): gymnasium's ``NormalizeReward`` (VecNormalize's
  running discounted-return scaling, per runner instead of shared) and a clip to +-10,
  outside ``Monitor``, so ``episodes.csv`` has the task's own returns.

PPO is RLlib's (``PPOConfig().training``; ``Algorithm.train`` per iteration) with
``train.ppo``'s defaults where they map: ``--n-steps`` steps per environment per
iteration (``rollout_fragment_length``; the train batch is that times the environments), minibatches of
``--batch-size``, ``--n-epochs``, Adam at ``--learning-rate``, ``--gamma``,
``--gae-lambda``, ``--clip-range``, ``--ent-coef``, SB3's value coefficient 0.5 and
gradient clip 0.5 (global norm), no KL penalty and no value clipping (SB3 has neither).
The network is SB3's ``MlpPolicy``: separate actor and critic MLPs (``--net-arch``,
``--vf-arch``, ``--activation``, default 64-64 tanh), a linear action head and a free
log standard deviation, all initialised from an SB3 ``MlpPolicy`` seeded with ``--seed``
(SB3's orthogonal initialisation, log std ``--log-std-init``).  Differences that remain:
RLlib standardises the advantages over the whole train batch (SB3 per minibatch), its
Adam uses torch's epsilon, and its observation filter updates while the rollout is
flown.

``--curriculum`` is :mod:`train.curriculum`'s (:class:`train.curriculum.CurriculumLevels`,
the ``--curriculum-*`` options of ``train.ppo``): :class:`HuntCallbacks` (an RLlib
callback) collects the finished episodes of every runner after each iteration
(``on_train_result``), feeds those flown at the current level to the level logic and,
when it moves, sets the level on every runner's environments (from each one's next
episode on).  Every episode is tagged with the level it began at
(:class:`EpisodeRecorder`), so an episode in flight across a change counts for neither.

Outputs in ``--out``: ``config.json`` (this run's arguments), ``model.zip`` (an SB3 PPO zip
with ``hunt_gym.json``: :class:`policies.students.HuntNormalizedMlpPolicy`, the observation
statistics and the action offset inside the network, so ``policies.load("ppo:<out>/model.zip")``
and ``stable_baselines3.PPO.load(zip).predict(flat_obs, deterministic=True)`` give the same
action; :func:`export_policy`), ``episodes.csv`` (every training episode, ``train.ppo``'s
columns), ``learning_curve.csv`` / ``.png`` (:func:`train.ppo.learning_curve`),
``curriculum.csv`` with ``--curriculum``, and ``result.json`` (steps, wall time, training
steps per second, the training episodes' summary).  Every file is written atomically.

An episode's ``timesteps`` in ``episodes.csv`` is its environment's step count at its end
times the number of environments (every one samples ``--n-steps`` per iteration), the step
of ``train.ppo``'s lock step at which it would have ended.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import logging
import os
import time
from dataclasses import dataclass
from functools import partial

import gymnasium as gym
import numpy as np

try:
    from ray.rllib.callbacks.callbacks import RLlibCallback
except ImportError as exc:  # the optional extra
    raise ImportError('train.rllib_ppo needs Ray with RLlib: pip install -e ".[rllib]"') from exc

from eval.io import write_json_atomic
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least
from train.common import ACTION_CENTRES, TrainOptions, env_factory, episode_info_keys, obs_norm_dict
from train.ppo import EPISODE_COLUMNS  # episodes.csv's columns, then the shaping's total
from train.ppo import Args as PPOArgs

__all__ = [
    "Args",
    "EpisodeRecorder",
    "HuntCallbacks",
    "make_training_env",
    "build_config",
    "build_algorithm",
    "train",
    "sb3_to_rllib_state",
    "rllib_to_sb3_state",
    "observation_statistics",
    "export_policy",
    "main",
]

#: The name the training environment is registered under with Ray (``register_env``).
ENV_NAME = "hunt-train"
#: VecNormalize's reward clip.
REWARD_CLIP = 10.0
#: The observation filter's clip (VecNormalize's ``clip_obs``).
OBS_CLIP = 10.0


@dataclass
class Args(TrainOptions):
    total_timesteps: int = 100_000
    """environment steps in all (whole iterations: the last may pass it), train.ppo's spelling"""
    num_env_runners: int = 2
    """RLlib EnvRunners, one environment and one CPU each (0: the driver samples)"""
    num_envs_per_runner: int = 1
    """environments per EnvRunner, stepped one after the other (gymnasium's SyncVectorEnv): the
    runner's per-step work (connectors, the module's forward pass) is shared by them"""
    address: str | None = None
    """Ray cluster to join (auto: the one `ray start` began on this machine; none: a local Ray)"""
    n_steps: int = 1024
    """rollout steps per runner and iteration (rollout_fragment_length)"""
    n_epochs: int = 10
    """epochs per iteration"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss coefficient (SB3's vf_coef)"""
    max_grad_norm: float = 0.5
    """gradient clip by global norm (SB3's max_grad_norm)"""
    log_std_init: float = -1.0
    """initial log standard deviation of the Gaussian (std 0.37)"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (VecNormalize's rule)"""
    curve_bin: int = 5_000
    """steps per learning-curve bin"""
    out: str = "runs/rllib_ppo"
    """output folder"""
    progress_bar: bool = True
    """a tqdm bar over the steps"""
    curriculum: bool = False
    """raise forest density and commanded speed with the training success rate (train.curriculum)"""
    curriculum_window: int = 50
    """finished training episodes per curriculum decision"""
    curriculum_promote: float = 0.7
    """move one level up when the window's success is at least this"""
    curriculum_demote: float = 0.3
    """move one level down when the window's success falls below this (0: never down)"""
    curriculum_levels: tuple[str, ...] = ()
    """the curriculum's levels as density:speed pairs (none: train.curriculum.DEFAULT_LEVELS)"""
    clearance_penalty: float = 0.0
    """training-only shaping (train.common.ShapingPenalty): reward lost per metre flown at an
    obstacle's surface, falling linearly to 0 at --clearance-margin (0: off)"""
    clearance_margin: float = 1.0
    """with --clearance-penalty: the clearance [m] from the body centre below which it starts"""
    view_penalty: float = 0.0
    """training-only shaping: reward lost per metre flown in a direction the depth camera does not see"""
    shaping_cap: float = 5.0
    """the most an episode loses to the shaping"""
    action_centre: str = "hover"
    """what the learner's zero action flies: hover, or cruise (velocity only); saved in the policy"""

    def __post_init__(self):
        super().__post_init__()
        for name in ("total_timesteps", "n_steps", "n_epochs", "curve_bin", "curriculum_window"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 1)
        check_at_least("--num-env-runners", self.num_env_runners, 0)
        check_at_least("--num-envs-per-runner", self.num_envs_per_runner, 1)
        for name in ("learning_rate", "clip_range", "max_grad_norm"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(self, name)!r}")
        for name in ("ent_coef", "vf_coef", "clearance_penalty", "view_penalty", "shaping_cap"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 0.0)
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"--gamma must lie in (0, 1], got {self.gamma!r}")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"--gae-lambda must lie in [0, 1], got {self.gae_lambda!r}")
        if not self.clearance_margin > 0.0:
            raise ValueError(f"--clearance-margin must be > 0 m, got {self.clearance_margin}")
        if self.batch_size > self.n_steps * self.n_envs:
            raise ValueError(
                f"--batch-size {self.batch_size} exceeds an iteration's batch (--n-steps {self.n_steps} x "
                f"{self.n_envs} environments)"
            )
        if self.action_centre not in ACTION_CENTRES:
            raise ValueError(f"--action-centre must be one of {', '.join(ACTION_CENTRES)}, got {self.action_centre!r}")
        if self.action_centre == "cruise" and self.action_type != "velocity":
            raise ValueError("--action-centre cruise needs --action-type velocity")
        if self.curriculum_levels and not self.curriculum:
            raise ValueError("--curriculum-levels needs --curriculum")
        if self.curriculum:
            self.curriculum_config()  # checked here, before Ray starts

    @property
    def runners(self) -> int:
        """Processes sampling: the runners, or the driver alone."""
        return max(1, self.num_env_runners)

    @property
    def n_envs(self) -> int:
        """Training environments in all."""
        return self.runners * self.num_envs_per_runner

    # The same options build the same shaping and curriculum as train.ppo's.
    shaping = PPOArgs.shaping
    curriculum_config = PPOArgs.curriculum_config


# --------------------------------------------------------------------------- the environments
class EpisodeRecorder(gym.Wrapper):
    """The outermost wrapper of a runner's training environment: counts its steps, keeps
    a row per finished episode (``Monitor``'s return, length and time, ``is_success``,
    ``termination``, the shaping's total, the runner's step at the end, and the
    curriculum level the episode began at) until :meth:`pop_episodes` takes them, and
    takes curriculum levels (:meth:`set_curriculum`).

    Its ``info`` stays with it: RLlib's episodes get an empty dict at every step and reset
    (``pass_info`` passes it on).  PPO reads no info, and an episode keeps every step's
    info (here a dict of small arrays), which the runner pickles, and the driver
    unpickles, with every sample.

    :param extra_keys: further ``info`` keys recorded at an episode's end.
    :param pass_info: return the environment's ``info`` instead of ``{}``.
    """

    def __init__(self, env: gym.Env, extra_keys: tuple[str, ...] = (), pass_info: bool = False):
        super().__init__(env)
        self.extra_keys = tuple(extra_keys)
        self.pass_info = bool(pass_info)
        self.steps = 0
        self.level = 0
        self._episode_level = 0
        self._rows: list[dict] = []

    def set_curriculum(self, *, speed: float, density: float | None, level: int) -> None:
        """:meth:`hunt_env.env.HuntEnv.set_curriculum` (from the next episode on), and the
        level index that the next episodes are tagged with."""
        self.env.unwrapped.set_curriculum(speed=speed, density=density)
        self.level = int(level)

    def reset(self, **kwargs):
        self._episode_level = self.level
        obs, info = self.env.reset(**kwargs)
        return obs, (info if self.pass_info else {})

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if terminated or truncated:
            ep = info["episode"]
            row = {
                "runner_steps": self.steps,
                "return": float(ep["r"]),
                "length": int(ep["l"]),
                "is_success": int(bool(info.get("is_success"))),
                "termination": info.get("termination"),
                "wall_s": float(ep["t"]),
                "level": self._episode_level,
            }
            row.update({k: float(info[k]) for k in self.extra_keys})
            self._rows.append(row)
        return obs, reward, terminated, truncated, (info if self.pass_info else {})

    def pop_episodes(self) -> list[dict]:
        """The rows of the episodes finished since the last call."""
        rows, self._rows = self._rows, []
        return rows


_ENVS_MADE = 0  # training environments this process has made


def make_training_env(args: Args, context) -> gym.Env:
    """A training environment of a runner (the creator given to ``register_env``):
    :func:`train.common.env_factory`'s environment of rank ``(worker_index - 1) x
    num_envs_per_runner + i`` for the runner's ``i``-th (its training seeds), with
    ``--norm-reward`` gymnasium's ``NormalizeReward`` and a clip to +-:data:`REWARD_CLIP`
    outside ``Monitor``, and :class:`EpisodeRecorder` outermost."""
    global _ENVS_MADE
    # RLlib hands every environment of a runner the same context: they are made one after
    # the other in the runner's process, so the count made so far tells them apart.
    rank = max(int(getattr(context, "worker_index", 0)) - 1, 0) * args.num_envs_per_runner
    rank += _ENVS_MADE % args.num_envs_per_runner
    _ENVS_MADE += 1
    shaping = args.shaping()
    env = env_factory(
        args.env, args.gym_kwargs, rank, args.seed, "train.rllib_ppo", None, True, args.action_centre, shaping
    )()
    if args.norm_reward:
        env = gym.wrappers.NormalizeReward(env, gamma=args.gamma, epsilon=1e-8)
        env = gym.wrappers.ClipReward(env, -REWARD_CLIP, REWARD_CLIP)
    return EpisodeRecorder(env, episode_info_keys(False, shaping is not None))


def _pop_runner_episodes(runner) -> list[dict]:
    """Every finished episode of one EnvRunner's environments (none on a driver without)."""
    if getattr(runner, "env", None) is None:
        return []
    return [row for rows in runner.env.unwrapped.call("pop_episodes") for row in rows]


def _runner_module_eval(runner) -> None:
    """The runner's module in eval mode for good: its ``forward_exploration`` sets eval mode
    for each call and, from train mode, sets train mode back after it (a walk over every
    submodule twice a step; the default PPO module has no dropout or batch norm, so the
    mode changes nothing it computes)."""
    module = getattr(runner, "module", None)
    if module is not None:
        module.eval()


def _set_runner_level(runner, speed: float, density: float | None, level: int) -> None:
    if getattr(runner, "env", None) is not None:
        runner.env.unwrapped.call("set_curriculum", speed=speed, density=density, level=level)


# --------------------------------------------------------------------------- the callbacks
class HuntCallbacks(RLlibCallback):
    """The driver's side of a run: after every iteration (``on_train_result``) the
    finished episodes of every runner go to ``episodes.csv`` and, with a curriculum, to
    :class:`train.curriculum.CurriculumLevels`, whose moves are set on every runner's
    environments.  At the start (``on_algorithm_init``) the module takes SB3's initial
    weights and the runners the curriculum's first level.  RLlib builds its callbacks
    without arguments: the run is the class attribute ``run`` (a :class:`_Run`) of the
    subclass :func:`build_config` makes; without one the callbacks do nothing."""

    run = None

    def on_algorithm_init(self, *, algorithm, **kwargs) -> None:
        if self.run is not None:
            self.run.start(algorithm)

    def on_train_result(self, *, algorithm, result, **kwargs) -> None:
        if self.run is not None:
            self.run.after_iteration(algorithm, result)


class _Run:
    """What the driver keeps of a run: the episode log, the curriculum and the initial
    weights (the state of :class:`HuntCallbacks`)."""

    def __init__(self, args: Args, initial_state: dict, levels=None, extra_keys: tuple[str, ...] = ()):
        self.args = args
        self.initial_state = initial_state
        self.levels = levels
        self.extra_keys = tuple(extra_keys)
        self.episodes_csv = os.path.join(args.out, "episodes.csv")
        self.curriculum_csv = os.path.join(args.out, "curriculum.csv")
        self.episodes = 0

    def _apply_level(self, algorithm) -> None:
        lv = self.levels
        algorithm.env_runner_group.foreach_env_runner(
            partial(_set_runner_level, speed=lv.speed, density=lv.density, level=lv.level), local_env_runner=True
        )

    def start(self, algorithm) -> None:
        """The initial weights on the learner and the runners, the runners' modules in eval
        mode (:func:`_runner_module_eval`), then :meth:`begin`."""
        from ray.rllib.core import DEFAULT_MODULE_ID

        algorithm.learner_group.set_weights({DEFAULT_MODULE_ID: self.initial_state})
        algorithm.env_runner_group.sync_weights(from_worker_or_learner_group=algorithm.learner_group)
        algorithm.env_runner_group.foreach_env_runner(_runner_module_eval, local_env_runner=True)
        self.begin(algorithm)

    def begin(self, algorithm) -> None:
        """A fresh ``episodes.csv`` and the runners at the curriculum's first level."""
        with open(self.episodes_csv, "w", newline="") as fh:
            csv.writer(fh).writerow([*EPISODE_COLUMNS, *self.extra_keys])
        if self.levels is not None:  # before the first reset: the first episodes fly the start level
            self._apply_level(algorithm)
            self.levels.append_row(self.curriculum_csv, 0, None)

    def after_iteration(self, algorithm, result: dict) -> None:
        from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

        steps = int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])
        per_runner = algorithm.env_runner_group.foreach_env_runner(_pop_runner_episodes, local_env_runner=True)
        rows = sorted((r for rows in per_runner for r in rows), key=lambda r: r["runner_steps"])
        with open(self.episodes_csv, "a", newline="") as fh:
            w = csv.writer(fh)
            for r in rows:
                r["timesteps"] = min(r["runner_steps"] * self.args.n_envs, steps)
                w.writerow(
                    [
                        r["timesteps"],
                        f"{r['return']:.3f}",
                        r["length"],
                        r["is_success"],
                        r["termination"],
                        f"{r['wall_s']:.1f}",
                        *(f"{r[k]:.3f}" for k in self.extra_keys),
                    ]
                )
        self.episodes += len(rows)
        if self.levels is None:
            return
        for r in rows:
            if r["level"] != self.levels.level:  # began at another level (a move is one per iteration)
                continue
            if self.levels.record(r["termination"] == "success"):
                self._apply_level(algorithm)
                self.levels.append_row(self.curriculum_csv, r["timesteps"], self.levels.move_rate)


# --------------------------------------------------------------------------- the weights
def _sb3_policy(args: Args, obs_dim: int):
    """SB3's ``MlpPolicy`` of ``args``' network (untrained)."""
    from policies.learned import build_sb3_policy

    meta = {
        "obs_dim": obs_dim,
        "net_arch": {"pi": list(args.net_arch), "vf": list(args.vf_arch)},
        "activation": args.activation,
        "log_std_init": args.log_std_init,
    }
    return build_sb3_policy(meta)


#: SB3 ``MlpPolicy`` state-dict prefixes -> RLlib's default PPO module's (separate actor
#: and critic encoders, linear heads, free log std).  Both put a Linear at every even index
#: of their ``Sequential`` (Linear, activation, Linear, ...), so the indices carry over.
_PREFIXES = (
    ("mlp_extractor.policy_net.", "encoder.actor_encoder.net.mlp."),
    ("mlp_extractor.value_net.", "encoder.critic_encoder.net.mlp."),
    ("action_net.", "pi.net.mlp.0."),
    ("value_net.", "vf.net.mlp.0."),
    ("log_std", "pi.log_std"),
)


def sb3_to_rllib_state(sb3_state: dict) -> dict:
    """An SB3 ``MlpPolicy``'s ``state_dict`` under the RLlib PPO module's names (numpy)."""
    out = {}
    for key, value in sb3_state.items():
        for sb3, rllib in _PREFIXES:
            if key.startswith(sb3):
                out[rllib + key[len(sb3) :]] = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
                break
        else:
            raise KeyError(f"SB3 MlpPolicy weight {key!r} has no place in RLlib's PPO module")
    return out


def rllib_to_sb3_state(rllib_state: dict) -> dict:
    """The RLlib PPO module's weights (actor, critic, heads, log std; its constant
    ``log_std_clip_param_const`` left out) under SB3 ``MlpPolicy``'s names (torch)."""
    import torch as th

    out = {}
    for key, value in rllib_state.items():
        if key.endswith("log_std_clip_param_const"):
            continue
        for sb3, rllib in _PREFIXES:
            if key.startswith(rllib):
                out[sb3 + key[len(rllib) :]] = th.as_tensor(np.asarray(value), dtype=th.float32)
                break
        else:
            raise KeyError(f"RLlib PPO module weight {key!r} has no place in SB3's MlpPolicy")
    return out


def observation_statistics(algorithm) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, std)`` of the runners' merged :class:`MeanStdFilter` (the driver's copy,
    synchronised after every iteration)."""
    from ray.rllib.utils.filter import RunningStat

    pipeline = algorithm.env_runner.get_state()["env_to_module_connector"]
    (agent,) = pipeline["MeanStdFilter"].values()  # one agent (single-agent: keyed None)
    stats = RunningStat.from_state(agent["running_stats"][0])
    return np.asarray(stats.mean, np.float64), np.asarray(stats.std, np.float64)


def export_policy(algorithm, args: Args, probe, config: dict, path: str, num_timesteps: int, curriculum=None):
    """``model.zip`` of the run: the learner's module copied into SB3's ``MlpPolicy`` (same
    architecture), then made self-contained by :func:`train.convert.self_contained_model`
    (:class:`policies.students.HuntNormalizedMlpPolicy`: the filter's statistics and the
    action offset inside), written with ``hunt_gym.json`` (:func:`train.common.write_policy_zip`).

    The filter's ``(x - mean) / (std + 1e-6)`` is VecNormalize's formula with ``var = (std +
    1e-6)^2`` and ``epsilon = 0``.  Returns ``(SB3 PPO model, hunt_gym.json)``.
    """
    from ray.rllib.core import DEFAULT_MODULE_ID
    from ray.rllib.utils.numpy import SMALL_NUMBER

    from train.common import policy_meta, write_policy_zip
    from train.convert import self_contained_model

    mean, std = observation_statistics(algorithm)
    norm = obs_norm_dict(mean, (std + SMALL_NUMBER) ** 2, epsilon=0.0, clip=OBS_CLIP)
    net_arch = {"pi": list(args.net_arch), "vf": list(args.vf_arch)}
    train_config = {**config, "num_timesteps": int(num_timesteps), "backend": "rllib"}
    if curriculum is not None:
        train_config["curriculum"] = curriculum.state()
    meta = policy_meta(
        "ppo", args.env, args.gym_kwargs, probe, net_arch, args.activation, norm, train_config,
        log_std_init=args.log_std_init, centre=args.action_centre,
    )  # fmt: skip
    weights = algorithm.learner_group.get_weights([DEFAULT_MODULE_ID])[DEFAULT_MODULE_ID]
    sb3 = _sb3_policy(args, int(meta["obs_dim"]))
    sb3.load_state_dict(rllib_to_sb3_state(weights))
    model, meta = self_contained_model(meta, sb3.state_dict())
    write_policy_zip(model, path, meta)
    return model, meta


# --------------------------------------------------------------------------- the algorithm
def build_config(args: Args, initial_state: dict, levels=None):
    """RLlib's ``PPOConfig`` of ``args`` (module docstring), its callbacks holding the
    run (:class:`HuntCallbacks`)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import MeanStdFilter
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    if tuple(args.net_arch) == () or tuple(args.vf_arch) == ():
        raise ValueError("--net-arch and --vf-arch need at least one hidden layer each")
    callbacks = type("HuntRunCallbacks", (HuntCallbacks,), {"run": _Run(args, initial_state, levels, _extra(args))})
    config = (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .environment(env=ENV_NAME, disable_env_checking=True)
        .env_runners(
            num_env_runners=args.num_env_runners,
            num_envs_per_env_runner=args.num_envs_per_runner,
            rollout_fragment_length=args.n_steps,
            batch_mode="truncate_episodes",
            env_to_module_connector=lambda env, spaces=None, device=None: MeanStdFilter(clip_by_value=OBS_CLIP),
        )
        .learners(num_learners=0)
        .training(
            train_batch_size_per_learner=args.n_steps * args.n_envs,
            minibatch_size=args.batch_size,
            num_epochs=args.n_epochs,
            lr=args.learning_rate,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip_range,
            entropy_coeff=args.ent_coef,
            vf_loss_coeff=args.vf_coef,
            use_kl_loss=False,
            vf_clip_param=float("inf"),
            grad_clip=args.max_grad_norm,
            grad_clip_by="global_norm",
        )
        .rl_module(
            model_config=DefaultModelConfig(
                fcnet_hiddens=list(args.net_arch),
                fcnet_activation=args.activation,
                vf_share_layers=False,
                free_log_std=True,
                log_std_clip_param=float("inf"),
            )
        )
        .callbacks(callbacks)
        .debugging(seed=args.seed, log_level="ERROR")
    )
    return config


def build_algorithm(args: Args, probe, levels=None):
    """RLlib's PPO of ``args`` on a running Ray: the training environment registered
    (:data:`ENV_NAME`, :func:`make_training_env`), the module initialised from SB3's
    ``MlpPolicy`` seeded with ``--seed``, the runners at the curriculum's first level
    (``levels``: a :class:`train.curriculum.CurriculumLevels`, or ``None``).

    :param probe: the task's Dict environment (for the observation's length).
    """
    import torch as th
    from ray.tune.registry import register_env

    from policies.learned import flat_observation_info

    th.manual_seed(args.seed)  # SB3's initial weights, as train.ppo's PPO(seed=...) draws them
    initial = sb3_to_rllib_state(_sb3_policy(args, flat_observation_info(probe)[0]).state_dict())
    register_env(ENV_NAME, partial(make_training_env, args))
    return build_config(args, initial, levels).build_algo()


def _extra(args: Args) -> tuple[str, ...]:
    return episode_info_keys(False, args.shaping() is not None)


def _init_ray(args: Args) -> bool:
    """Start (or join, ``--address``) Ray unless it runs; whether this call started it."""
    import ray

    if ray.is_initialized():
        return False
    if args.address:
        ray.init(address=args.address, logging_level=logging.WARNING)
    else:
        # Ray starts its workers niced; the EnvRunners are this run's environments, and
        # train.ppo's run at the normal priority.
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(num_cpus=max(2, args.num_env_runners), include_dashboard=False, logging_level=logging.WARNING)
    return True


def train(args: Args, algorithm, progress: bool = False) -> tuple[int, float]:
    """``algorithm.train()`` until ``--total-timesteps``: ``(steps, seconds of training)``
    (the clock starts at the first iteration; building the runners is not in it)."""
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

    bar = None
    if progress and importlib.util.find_spec("tqdm"):
        from tqdm import tqdm

        bar = tqdm(total=args.total_timesteps, unit="step", desc="rllib ppo")
    steps, t0 = 0, time.perf_counter()
    try:
        while steps < args.total_timesteps:
            result = algorithm.train()
            now = int(result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME])
            if bar is not None:
                bar.update(now - steps)
            steps = now
    finally:
        if bar is not None:
            bar.close()
    return steps, time.perf_counter() - t0


# --------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.rllib_ppo")
    from eval.rollout import RolloutOptions, make_env
    from train.common import evaluate, set_torch_threads, summarise
    from train.curriculum import CurriculumLevels, check_forest_levels
    from train.ppo import learning_curve, training_summary

    set_torch_threads(args.torch_threads)
    t_start = time.perf_counter()
    config = to_config(args)
    probe = make_env(args.env, args.gym_kwargs)
    try:
        if args.shaping() is not None:
            try:
                args.shaping().check_cap(probe.unwrapped.task)
            except ValueError as exc:
                raise SystemExit(f"--shaping-cap: {exc}") from None
        levels = None
        if args.curriculum:
            cc = args.curriculum_config()
            if probe.unwrapped.spec_task.scene != "forest":
                cc = cc.speeds_only()
            check_forest_levels(cc, [probe.unwrapped.spec_task])
            levels = CurriculumLevels(cc)
        os.makedirs(args.out, exist_ok=True)
        write_json_atomic(os.path.join(args.out, "config.json"), config)
        started = _init_ray(args)
        try:
            algorithm = build_algorithm(args, probe, levels)
            try:
                steps, train_s = train(args, algorithm, args.progress_bar)
                final = os.path.join(args.out, "model.zip")
                export_policy(algorithm, args, probe, config, final, steps, levels)
            finally:
                algorithm.stop()
        finally:
            if started:
                import ray

                ray.shutdown()
    finally:
        probe.close()
    episodes_csv = os.path.join(args.out, "episodes.csv")
    result = {
        "model": final,
        "num_timesteps": steps,
        "wall_s": time.perf_counter() - t_start,
        "train_s": train_s,
        "steps_per_s": steps / train_s,
        "num_env_runners": args.num_env_runners,
        "num_envs_per_runner": args.num_envs_per_runner,
        "steps_per_s_per_runner": steps / train_s / args.runners,
        "address": args.address,
    }
    if levels is not None:
        result["curriculum"] = levels.state()
    curve = learning_curve(
        episodes_csv, args.curve_bin, os.path.join(args.out, "learning_curve.csv"),
        os.path.join(args.out, "learning_curve.png"),
    )  # fmt: skip
    result["curve_end"] = curve[-1] if curve else None
    result["training"] = training_summary(episodes_csv)
    if args.eval_episodes:
        options = RolloutOptions(workers=args.runners, progress=args.progress_bar)
        spec = f"ppo:{os.path.abspath(final)}"
        result["validation"] = summarise(evaluate(spec, args.env, args.gym_kwargs, args.eval_episodes, options=options))
    write_json_atomic(os.path.join(args.out, "result.json"), result)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    main()

"""Benchmark: PPO training throughput against the environments' own stepping rate.

::

    python -m train.bench --json
    python -m train.bench --env HuntTraverse-v0 --action-type ctbr --steps 16384 --n-envs 2
    python -m train.bench --rollouts workers --json   # one collection only

In one run, on the training stack of :mod:`train.ppo` (:func:`train.common.env_factory`:
hover-centred actions, the flattened observation, ``Monitor``, training seeds;
``VecNormalize``; SB3's PPO with ``train.ppo``'s defaults):

* ``single_env_steps_per_s``: one such environment stepped in this process, no learner
  (the rate an environment can give), with the actions of PPO's initial policy
  (``--single-actions policy``: zero-mean Gaussian of standard deviation
  ``exp(LOG_STD_INIT)`` on the hover-centred action, clipped to [-1, 1] as SB3 clips them),
  so that its episodes end and reset as often as the learner's do; ``uniform`` draws
  uniform random actions instead, which crash within about a second;
* ``ppo_steps_per_s``: environment steps per second of ``PPO.learn`` over ``--steps``
  steps with ``--n-envs`` environments (``SubprocVecEnv``), start-up excluded (the clock
  starts at the first rollout), collected as ``--rollouts`` says (``train.ppo
  --rollouts``: ``lockstep``, SB3's PPO, or ``workers``, :class:`train.rollouts.WorkerPPO`;
  several, comma-separated, are timed one after the other in the same run: the first
  gives the top-level figures, all of them are under ``by_rollouts``);
* ``ratio_to_ideal``: ``ppo_steps_per_s / (n_envs * single_env_steps_per_s)``: the share
  of the environments' own rate that training keeps (target >= 0.75 with 2 environments);
* ``rollout_s`` / ``update_s``: the learner's wall time collecting rollouts and updating
  (SB3's callback hooks), so a shortfall says which side costs;
* ``learner_rollout_cpu_s``: CPU time of the learner's own process during the rollouts
  (inference, ``VecNormalize``, the pipes): the rest of ``rollout_s`` it spends waiting
  for the environments.

``--backend sb3,rllib`` also times :mod:`train.rllib_ppo` (PPO on RLlib's new API stack,
``--num-env-runners`` EnvRunners on a local Ray, ``--num-envs-per-runner`` environments
each; ``pip install
"ray[rllib]"``) in the same run, after the SB3 rows: ``rllib`` holds its steps per second
over ``--steps`` (whole iterations of ``--n-steps`` per runner; the clock starts at the
first ``Algorithm.train`` call, Ray's start and the runners' construction excluded), the
same per runner (``per_runner_steps_per_s``), its ``ratio_to_ideal`` (to ``runners x
single_env_steps_per_s``), and ``rllib_to_sb3_workers``: its rate over that of
``--rollouts workers`` (timed in the same run; ``None`` without it)::

    python -m train.bench --env HuntTraverse-v0 --rollouts workers --backend sb3,rllib --json

Targets (2 cores, depth on): >= 1200 PPO steps per second with 2 environments and a ratio
>= 0.75.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from hunt_env.cli import parse_args
from hunt_env.validation import check_at_least
from train.common import TaskOptions, env_factory, set_torch_threads, training_env
from train.rollouts import ROLLOUT_MODES

__all__ = ["Args", "LOG_STD_INIT", "BACKENDS", "single_env_rate", "ppo_rate", "rllib_rate", "main"]

#: ``log_std_init`` of the timed PPO policy (and of the single environment's actions).
LOG_STD_INIT = -1.0
SINGLE_ACTIONS = ("policy", "uniform")
#: ``--backend``: SB3's PPO (:mod:`train.ppo`) or RLlib's (:mod:`train.rllib_ppo`).
BACKENDS = ("sb3", "rllib")


@dataclass
class Args(TaskOptions):
    steps: int = 8192
    """PPO environment steps timed (a multiple of n_envs * n_steps is exact)"""
    single_steps: int = 2000
    """steps of the single-environment rate"""
    single_actions: str = "policy"
    """actions of the single environment: policy (PPO's initial Gaussian) or uniform"""
    n_envs: int = 2
    """PPO environments (SubprocVecEnv; 1: DummyVecEnv)"""
    n_steps: int = 1024
    """PPO rollout steps per environment and update"""
    batch_size: int = 256
    """PPO minibatch size"""
    n_epochs: int = 10
    """PPO epochs per update"""
    rollouts: tuple[str, ...] = ("workers", "lockstep")
    """rollout collection(s) timed, comma-separated, one after the other: workers
    (train.rollouts.WorkerPPO, train.ppo's default for a feed-forward policy) and/or
    lockstep (SB3's PPO); the first gives the top-level figures"""
    backend: tuple[str, ...] = ("sb3",)
    """training stacks timed, comma-separated: sb3 (train.ppo, each --rollouts) and/or rllib
    (train.rllib_ppo on --num-env-runners EnvRunners)"""
    num_env_runners: int = 2
    """with --backend rllib: its EnvRunners"""
    num_envs_per_runner: int = 1
    """with --backend rllib: environments per EnvRunner"""
    torch_threads: int = 1
    """torch threads of the learner"""
    json: bool = False
    """one JSON object"""

    def __post_init__(self):
        super().__post_init__()
        for name in ("steps", "single_steps", "n_envs", "n_steps", "batch_size", "n_epochs"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 1)
        for mode in self.rollouts:
            if mode not in ROLLOUT_MODES:
                raise ValueError(f"--rollouts must be {' and/or '.join(ROLLOUT_MODES)}, got {mode!r}")
        if not self.rollouts:
            raise ValueError("--rollouts needs at least one of lockstep, workers")
        for backend in self.backend:
            if backend not in BACKENDS:
                raise ValueError(f"--backend must be {' and/or '.join(BACKENDS)}, got {backend!r}")
        if not self.backend:
            raise ValueError("--backend needs at least one of sb3, rllib")
        check_at_least("--num-env-runners", self.num_env_runners, 1)
        check_at_least("--num-envs-per-runner", self.num_envs_per_runner, 1)
        if self.single_actions not in SINGLE_ACTIONS:
            raise ValueError(f"--single-actions must be policy or uniform, got {self.single_actions!r}")


def single_env_rate(env_id: str, env_kwargs: dict, steps: int, seed: int = 0, actions: str = "policy") -> float:
    """Steps per second of one training environment.

    :param actions: ``"policy"``: PPO's initial policy, ``clip(N(0, exp(LOG_STD_INIT)), -1,
        1)`` per component on the hover-centred action; ``"uniform"``: the action space's
        uniform samples.
    """
    if actions not in SINGLE_ACTIONS:
        raise ValueError(f"actions must be policy or uniform, got {actions!r}")
    env = training_env(env_id, env_kwargs)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    std = math.exp(LOG_STD_INIT)

    def draw():
        if actions == "uniform":
            return env.action_space.sample()
        return np.clip(rng.normal(0.0, std, 4), -1.0, 1.0).astype(np.float32)

    env.reset(seed=seed)
    try:
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(draw())
            if term or trunc:
                env.reset()
        return steps / (time.perf_counter() - t0)
    finally:
        env.close()


class _Clock(BaseCallback):
    """Wall time of rollouts and of updates inside ``learn``, from the first rollout."""

    def __init__(self):
        super().__init__()
        self.rollout_s = self.update_s = self.rollout_cpu_s = 0.0
        self.start = self._mark = None
        self._cpu_mark = 0.0
        self.steps_at_start = 0

    def _on_rollout_start(self) -> None:
        now = time.perf_counter()
        if self.start is None:
            self.start, self.steps_at_start = now, self.num_timesteps
        else:
            self.update_s += now - self._mark
        self._mark = now
        self._cpu_mark = time.process_time()

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        self.rollout_s += now - self._mark
        self.rollout_cpu_s += time.process_time() - self._cpu_mark
        self._mark = now

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.update_s += time.perf_counter() - self._mark


def ppo_rate(args: Args, rollouts: str = "lockstep") -> dict:
    """``PPO.learn`` over ``args.steps`` steps, its rollouts collected as ``rollouts``
    says: steps per second and the time split."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    from train.rollouts import WorkerPPO

    workers = rollouts == "workers"
    fns = [
        env_factory(args.env, args.gym_kwargs, rank, 0, "train.bench", worker_rollouts=workers)
        for rank in range(args.n_envs)
    ]
    venv = SubprocVecEnv(fns, start_method="spawn") if args.n_envs > 1 else DummyVecEnv(fns)
    try:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0)
        model = (WorkerPPO if workers else PPO)(
            "MlpPolicy",
            venv,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            n_epochs=args.n_epochs,
            seed=0,
            device="cpu",
            policy_kwargs={"log_std_init": LOG_STD_INIT},
        )
        clock = _Clock()
        model.learn(total_timesteps=args.steps, callback=clock)
        wall = time.perf_counter() - clock.start
        steps = model.num_timesteps - clock.steps_at_start
    finally:
        venv.close()
    return {
        "ppo_steps": int(steps),
        "ppo_wall_s": wall,
        "ppo_steps_per_s": steps / wall,
        "rollout_s": clock.rollout_s,
        "update_s": clock.update_s,
        "learner_rollout_cpu_s": clock.rollout_cpu_s,
    }


def rllib_rate(args: Args, single: float) -> dict:
    """:mod:`train.rllib_ppo`'s PPO over ``args.steps`` steps on ``args.num_env_runners``
    EnvRunners of a local Ray (its own ``--n-steps``, ``--batch-size``, ``--n-epochs``;
    ``log_std_init`` :data:`LOG_STD_INIT`): steps per second from the first iteration,
    per runner, and the ratio to ``runners x single``."""
    import tempfile

    from eval.rollout import make_env
    from train import rllib_ppo

    with tempfile.TemporaryDirectory() as out:
        ppo_args = rllib_ppo.Args(
            env=args.env, action_type=args.action_type, env_kwargs=dict(args.env_kwargs),
            num_env_runners=args.num_env_runners, num_envs_per_runner=args.num_envs_per_runner,
            n_steps=args.n_steps, batch_size=args.batch_size,
            n_epochs=args.n_epochs, total_timesteps=args.steps, log_std_init=LOG_STD_INIT, out=out,
            progress_bar=False,
        )  # fmt: skip
        probe = make_env(args.env, args.gym_kwargs)
        started = rllib_ppo._init_ray(ppo_args)
        try:
            algorithm = rllib_ppo.build_algorithm(ppo_args, probe)
            try:
                steps, wall = rllib_ppo.train(ppo_args, algorithm)
            finally:
                algorithm.stop()
        finally:
            probe.close()
            if started:
                import ray

                ray.shutdown()
    rate = steps / wall
    return {
        "ppo_steps": int(steps),
        "ppo_wall_s": wall,
        "ppo_steps_per_s": rate,
        "num_env_runners": args.num_env_runners,
        "num_envs_per_runner": args.num_envs_per_runner,
        "per_runner_steps_per_s": rate / args.num_env_runners,
        "ratio_to_ideal": rate / (args.num_env_runners * single),
    }


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.bench")
    set_torch_threads(args.torch_threads)
    single = single_env_rate(args.env, args.gym_kwargs, args.single_steps, actions=args.single_actions)
    by_mode = {}
    if "sb3" in args.backend:
        for mode in args.rollouts:
            rate = ppo_rate(args, mode)
            by_mode[mode] = {**rate, "ratio_to_ideal": rate["ppo_steps_per_s"] / (args.n_envs * single)}
    rllib = rllib_rate(args, single) if "rllib" in args.backend else None
    ppo = by_mode[args.rollouts[0]] if by_mode else rllib
    out = {
        "env": args.env,
        "action_type": args.action_type,
        "env_kwargs": dict(args.env_kwargs),
        "n_envs": args.n_envs,
        "single_actions": args.single_actions,
        "single_env_steps_per_s": single,
        "rollouts": args.rollouts[0] if by_mode else None,
        **ppo,
        "by_rollouts": by_mode,
        "backend": list(args.backend),
        "torch_threads": args.torch_threads,
        "machine": f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}",
    }
    if rllib is not None:
        workers = by_mode.get("workers")
        out["rllib"] = rllib
        out["rllib_to_sb3_workers"] = rllib["ppo_steps_per_s"] / workers["ppo_steps_per_s"] if workers else None
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            if k == "by_rollouts":
                for mode, rate in v.items():
                    print(f"{mode:24s} {rate['ppo_steps_per_s']:.4g} steps/s, ratio {rate['ratio_to_ideal']:.3f}")
            elif k == "rllib":
                print(
                    f"{'rllib':24s} {v['ppo_steps_per_s']:.4g} steps/s ({v['per_runner_steps_per_s']:.4g} per runner "
                    f"of {v['num_env_runners']}), ratio {v['ratio_to_ideal']:.3f}"
                )
            else:
                print(f"{k:24s} {v:.4g}" if isinstance(v, float) else f"{k:24s} {v}")
    return out


if __name__ == "__main__":
    main()

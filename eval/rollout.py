"""The one rollout loop, and running many episodes on a backend (:mod:`eval.backends`).

:func:`run_episode` flies one episode described by an :class:`EpisodeSpec` (environment
id and keywords, policy spec, seed, safety filter) and returns its record::

    {"key", "env", "env_kwargs", "policy", "safety_filter", "seed",
     "status": "ok" | "failed", "error": None | one line, "traceback": None | text,
     "metrics": eval.metrics.episode_metrics(...), "wall_s",
     "trajectory": {name: array} (only with record_trajectory; the writer stores it),
     "episode_data": policy.episode_data() and the loop's "rewards" (only when the
                     policy has one and the episode ended normally)}

A policy that gathers data while it flies (``train.labelling``: the expert's labels for
distillation) hands it out through an ``episode_data()`` method, found on the policy or
on what it wraps; the loop stays the one loop.  What only the loop sees goes to such a
policy too: when the episode ends normally, an ``observe_final(observation)`` method
(found the same way, optional) receives the observation after the last step, and the
record's ``episode_data`` gains ``"rewards"``, the per-step rewards ((steps,) float32,
one per ``env.step``).  Records of policies without ``episode_data()`` are unchanged.

It never raises for what a policy does: an exception in loading, ``reset`` or ``act``,
a non-finite or misshaped action, or running past the per-episode wall-time limit ends
the episode as ``status="failed"`` with the error message; its partial metrics are kept
(outcome ``None``) and the run goes on.

:func:`run_episodes` runs many specs with a progress bar on a backend:

* ``process`` (default): persistent ``spawn`` worker processes, one episode at a time
  each, talking over their own pipe.  A worker that dies (a segfaulting or exiting
  policy) or overruns the wall-time limit by a grace period is killed and replaced; its
  episode is recorded as failed.  ``workers=0`` runs in this process (debugging only:
  no isolation).
* ``ray``: the same :func:`run_episode` as Ray tasks (``pip install ray``), at most
  ``workers`` in flight, on a local instance or the cluster at ``ray_address``.

Results do not depend on the backend or on which worker ran what: a worker keeps its
environments between episodes (``reset(seed)`` makes an episode a function of the seed)
but builds the policy afresh for every episode, so no controller state carries over.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eval.trajectory import Trace, policy_mode, scene_arrays
from hunt_env.validation import check_at_least, check_choice, check_positive
from policies.base import unwrap_attr

__all__ = [
    "EpisodeSpec",
    "EpisodeTimeout",
    "run_episode",
    "run_episodes",
    "make_env",
    "build_policy",
    "require_ray",
    "BACKENDS",
    "DEFAULT_EPISODE_TIMEOUT_S",
    "RolloutOptions",
]

BACKENDS = ("process", "ray")
DEFAULT_EPISODE_TIMEOUT_S = 600.0


@dataclass
class RolloutOptions:
    """Where and how episodes run: the command-line options ``eval.run`` and
    ``eval.leaderboard`` share (their ``Args`` derive from it)."""

    workers: int = 2
    """parallel episodes (worker processes or Ray tasks); 0 runs them in this process"""
    backend: str = "process"
    """where episodes run: process (local worker processes) or ray"""
    ray_address: str | None = None
    """Ray cluster address for --backend ray (default: start a local instance)"""
    episode_timeout: float = DEFAULT_EPISODE_TIMEOUT_S
    """per-episode wall-time limit [s]; an episode past it is recorded as failed"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        post_init = getattr(super(), "__post_init__", None)
        if post_init is not None:  # the other options of a command deriving from several
            post_init()
        check_choice("--backend", self.backend, BACKENDS)
        check_at_least("--workers", self.workers, 0)
        check_positive("--episode-timeout", self.episode_timeout, unit="s")

    def run(self, specs: Iterable[EpisodeSpec], desc: str = "episodes") -> Iterator[dict]:
        """:func:`run_episodes` with these options."""
        return run_episodes(
            specs,
            workers=self.workers,
            backend=self.backend,
            ray_address=self.ray_address,
            progress=self.progress,
            desc=desc,
        )


_ENV_CACHE_SIZE = 2


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run.

    :param env_id: a registered environment id (``hunt_env.ENV_IDS``).
    :param policy: a ``policies.load`` spec (``hunt``, ``hover``, ``module:Class``, ...).
    :param seed: the episode seed (``env.reset(seed=seed)`` and ``policy.reset(seed)``).
    :param env_kwargs: keyword arguments of ``gym.make`` (e.g. ``{"speed": 4.0}``).
    :param safety_filter: wrap the policy in ``policies.safety_filter.SafePolicy``.
    :param timeout_s: per-episode wall-time limit [s].
    :param record_trajectory: return the per-step trace and the scene for plots.
    :param policy_factory: builds the policy, ``policy_factory(env)``, in place of
        ``policies.load(policy, env)``; ``policy`` then only names it (in the record and
        the key).  It travels to the worker that runs the episode, so it must pickle: a
        module-level function or an instance of a module-level class.
    """

    env_id: str
    policy: str
    seed: int
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    safety_filter: bool = False
    timeout_s: float = DEFAULT_EPISODE_TIMEOUT_S
    record_trajectory: bool = False
    policy_factory: Callable[[Any], Any] | None = None

    def __post_init__(self):
        if self.policy_factory is not None and not callable(self.policy_factory):
            raise ValueError(f"EpisodeSpec.policy_factory must be callable, got {self.policy_factory!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"EpisodeSpec.seed must be a non-negative integer, got {self.seed!r}")
        check_positive("EpisodeSpec.timeout_s", self.timeout_s)
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))

    @property
    def key(self) -> str:
        """Identity of the episode's result: env, keywords, policy, filter, seed."""
        return json.dumps(
            [self.env_id, self.env_kwargs, self.policy, bool(self.safety_filter), int(self.seed)],
            sort_keys=True,
            separators=(",", ":"),
        )


class EpisodeTimeout(BaseException):
    """The per-episode wall-time limit ran out (a BaseException: a policy's
    ``except Exception`` cannot swallow it)."""


# --------------------------------------------------------------------------- building
def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None):
    """``gym.make(env_id, **env_kwargs)`` with the ids registered."""
    import gymnasium as gym

    import hunt_env

    check_choice("env", env_id, hunt_env.ENV_IDS)
    return gym.make(env_id, **dict(env_kwargs or {}))


def build_policy(spec: str, env, safety_filter: bool = False, factory: Callable[[Any], Any] | None = None):
    """``policies.load(spec, env)`` (or ``factory(env)`` when given), wrapped in the
    safety filter when asked."""
    import policies

    policy = policies.as_policy(factory(env), name=spec) if factory is not None else policies.load(spec, env)
    return policies.with_safety_filter(policy, env) if safety_filter else policy


_ENVS: OrderedDict[str, Any] = OrderedDict()


def _cached_env(spec: EpisodeSpec):
    key = json.dumps([spec.env_id, spec.env_kwargs], sort_keys=True)
    if key in _ENVS:
        _ENVS.move_to_end(key)
        return key, _ENVS[key]
    env = make_env(spec.env_id, spec.env_kwargs)
    _ENVS[key] = env
    while len(_ENVS) > _ENV_CACHE_SIZE:
        _, old = _ENVS.popitem(last=False)
        old.close()
    return key, env


def _drop_env(key: str) -> None:
    env = _ENVS.pop(key, None)
    if env is not None:
        with contextlib.suppress(Exception):
            env.close()


@contextlib.contextmanager
def _alarm(seconds: float):
    """Raise :class:`EpisodeTimeout` after ``seconds`` of wall time (main thread only;
    elsewhere the loop's own deadline check stands in)."""
    usable = hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    if not usable:
        yield
        return

    def expire(signum, frame):
        raise EpisodeTimeout()

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# --------------------------------------------------------------------------- one episode
def _check_action(action, space, step: int) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    if a.shape != space.shape:
        raise ValueError(f"policy returned an action of shape {a.shape} at step {step}, expected {space.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"policy returned a non-finite action at step {step}: action[{int(bad[0])}] = {a[bad[0]]!r}")
    return a.astype(space.dtype)


def run_episode(spec: EpisodeSpec) -> dict:
    """Fly one episode; never raises for a policy's fault (see the module docstring).

    :param spec: what to run.
    :return: the episode record.
    """
    from eval.metrics import episode_metrics

    t_start = time.perf_counter()
    infos: list[dict] = []
    rewards: list[float] = []
    step_ms: list[float] = []
    trace = Trace() if spec.record_trajectory else None
    policy = env = env_key = episode_data = None
    stage = "making the environment"
    error = tb = None
    try:
        with _alarm(spec.timeout_s):
            env_key, env = _cached_env(spec)
            stage = "loading the policy"
            policy = build_policy(spec.policy, env, spec.safety_filter, spec.policy_factory)
            stage = "env.reset"
            obs, info = env.reset(seed=int(spec.seed))
            infos.append(info)
            stage = "policy.reset"
            policy.reset(int(spec.seed))
            deadline = t_start + spec.timeout_s
            action = None
            while True:
                step = len(step_ms)
                if trace is not None:
                    trace.add(obs, info, policy_mode(policy, info["phase"]), rewards[-1] if rewards else 0.0, action)
                stage = f"policy.act at step {step}"
                t0 = time.perf_counter()
                raw = policy.act(obs)
                step_ms.append(1e3 * (time.perf_counter() - t0))
                action = _check_action(raw, env.action_space, step)
                stage = f"env.step at step {step}"
                obs, reward, terminated, truncated, info = env.step(action)
                infos.append(info)
                rewards.append(float(reward))
                if terminated or truncated:
                    if trace is not None:
                        trace.add(obs, info, policy_mode(policy, info["phase"]), rewards[-1], action)
                    break
                if time.perf_counter() > deadline:
                    raise EpisodeTimeout()
            gather = unwrap_attr(policy, "episode_data")
            if callable(gather):  # a policy that gathers data: hand it what only the loop saw
                observe = unwrap_attr(policy, "observe_final")
                if callable(observe):
                    stage = "policy.observe_final"
                    observe(obs)
                stage = "policy.episode_data"
                episode_data = _with_rewards(gather(), rewards)
    except EpisodeTimeout:
        t_sim = infos[-1]["t"] if infos else 0.0
        error = (
            f"exceeded the per-episode wall-time limit of {spec.timeout_s:g} s ({stage}, simulated t = {t_sim:.2f} s)"
        )
    except (Exception, SystemExit) as exc:  # a policy's fault is a failed episode, not a failed run
        error = f"{stage}: {type(exc).__name__}: {exc}"
        tb = traceback.format_exc(limit=-8)[-4000:]
    if error is not None and env_key is not None:
        _drop_env(env_key)  # interrupted mid-step: do not reuse that simulator
    metrics = None
    if infos:
        metrics = episode_metrics(
            infos,
            env.unwrapped.spec_task,
            rewards=rewards,
            step_ms=step_ms,
            policy_stats=_copy(unwrap_attr(policy, "stats")),
            filter_stats=_copy(unwrap_attr(policy, "filter_stats")),
        )
    record = _record(spec, metrics, error, tb, time.perf_counter() - t_start)
    if trace is not None and infos:
        command = np.asarray(env.unwrapped.spec_task.command, dtype=float)  # altitude, speed, d_xy, d_z
        record["trajectory"] = {**trace.arrays(), **scene_arrays(env.unwrapped.scene), "command": command}
    if episode_data is not None:
        record["episode_data"] = episode_data
    return record


def _with_rewards(data, rewards: list[float]):
    """What the policy gathered (``episode_data()``) with the loop's per-step
    ``rewards`` ((steps,) float32), or ``None`` where it gathered nothing."""
    if data is None:
        return None
    if not isinstance(data, Mapping):
        raise TypeError(f"episode_data() returned a {type(data).__name__}, expected a dict of arrays")
    return {**data, "rewards": np.asarray(rewards, np.float32)}


def _copy(d):
    return dict(d) if isinstance(d, dict) else None


def _record(spec: EpisodeSpec, metrics, error, tb, wall_s) -> dict:
    return {
        "key": spec.key,
        "env": spec.env_id,
        "env_kwargs": dict(spec.env_kwargs),
        "policy": spec.policy,
        "safety_filter": bool(spec.safety_filter),
        "seed": int(spec.seed),
        "status": "ok" if error is None else "failed",
        "error": error,
        "traceback": tb,
        "metrics": metrics,
        "wall_s": float(wall_s),
    }


def failed_record(spec: EpisodeSpec, error: str, wall_s: float = math.nan) -> dict:
    """The record of an episode whose worker was lost (killed, crashed)."""
    return _record(spec, None, error, None, wall_s)


# --------------------------------------------------------------------------- many episodes
def require_ray():
    """Import Ray, or raise ``RuntimeError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "--backend ray needs Ray, which is not installed: pip install 'hunt-gym[ray]' (or pip install ray)"
        ) from None
    return ray


def run_episodes(
    specs: Iterable[EpisodeSpec],
    *,
    workers: int = 2,
    backend: str = "process",
    ray_address: str | None = None,
    progress: bool = True,
    desc: str = "episodes",
) -> Iterator[dict]:
    """Run episodes in parallel; yield their records as they finish (completion order).

    :param specs: the episodes.
    :param workers: parallel episodes (processes, or Ray tasks in flight); ``0`` runs
        them in this process (no isolation; for debugging).
    :param backend: ``"process"`` or ``"ray"``.
    :param ray_address: a Ray cluster address (``"auto"``, ``"ray://host:10001"``);
        ``None`` starts a local instance with ``workers`` CPUs.
    :param progress: show a tqdm progress bar.
    :param desc: the progress bar's label.
    """
    from tqdm.auto import tqdm

    specs = list(specs)
    check_choice("backend", backend, BACKENDS)
    check_at_least("workers", workers, 0)
    if backend == "ray":
        require_ray()
    if not specs:
        return
    if backend == "ray":
        from eval.backends import ray_backend

        source = ray_backend(specs, workers, ray_address)
    elif workers == 0:
        source = (run_episode(s) for s in specs)
    else:
        from eval.backends import process_backend

        source = process_backend(specs, workers)
    counts = {"success": 0, "crash": 0, "timeout": 0, "failed": 0}
    with tqdm(total=len(specs), desc=desc, disable=not progress, unit="ep", dynamic_ncols=True) as bar:
        for record in source:
            m = record.get("metrics") or {}
            outcome = "failed" if record["status"] == "failed" else m.get("outcome") or "failed"
            counts[outcome] += 1
            bar.set_postfix(counts, refresh=False)
            bar.update(1)
            yield record

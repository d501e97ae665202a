"""Benchmark: student inference vs the expert's step on the same observations, and the
safety filter's QP.

::

    python -m policies.bench --json
    python -m policies.bench --student checkpoints/dagger_all_ctbr/model.zip --steps 400 --json
    python -m policies.bench --realism field --json      # the filter's replay under field realism

One process, torch single-threaded (``torch.set_num_threads(1)``).  The observations are
those of one episode flown by the expert (``HuntForest-v0``, the student's action type),
recorded first; then, on exactly those observations:

* ``expert_step_ms``: ``HuntExpert.act`` (UKFs, obstacles, NMPC-CBF), replayed in order
  so its filters see a consistent stream;
* ``student_infer_ms``: the student's network, batch 1, on the flattened observation:
  ``StudentPolicy.step`` with the LSTM state carried from step to step (a student of
  :mod:`policies.students`), or ``LearnedPolicy.policy_action`` on the normalised
  observation (the older MLP format);
* ``student_eager_infer_ms``: the same network through its eager modules
  (``StudentPolicy(traced=False)``), so that the trace's gain is a ratio of one run;
* ``student_act_ms``: the whole ``act`` (Dict -> flatten -> network -> action);
* ``onnx_infer_ms``: a :mod:`policies.students` student exported by
  :func:`policies.export.student_to_onnx`, run by onnxruntime (one intra-op thread) on the
  same flat observations with its state carried (only with onnx and onnxruntime installed,
  the ``onnx`` extra); ``onnx_max_abs_diff``: its largest action difference to torch there;
* ``expert_to_student_ratio``: ``expert_step_ms / student_infer_ms``;
* ``filter_replay``: the safety filter on the expert's own ``ctbr`` flight (its native
  interface, whatever the student's type; :func:`replay_filter`: the recorded observations
  and the expert's actions through :class:`policies.safety_filter.ObservationFilter`, open
  loop): the count of each status (``pass``, ``filtered``, ``infeasible``,
  ``solver_failed``), the share of steps changed and infeasible, the whole filter step's
  median and the QP's; ``filter_replay_by_action_type``: the same per action type flown
  (``ctbr`` and the student's).  Open loop, a flight that comes nearer an obstacle than
  ``r_safe`` stays there: the expert through ``velocity`` does (``docs/benchmarks.md``);
* ``filter_median_ms``: the QP (OSQP update + solve, DAQP where OSQP stops short) of
  :class:`policies.safety_filter.SafetyFilter` (:func:`benchmark_filter`: states where
  braking after the proposal is marginal, most calls a QP);
  ``filter_step_median_ms``: the whole filter step there (look-ahead rows + QP).

Medians; ``*_p95_ms`` alongside.  Without a student zip a freshly initialised recurrent
student of the shipped architecture stands in (inference time does not depend on the
weights).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass

import numpy as np

from hunt_env import actions
from hunt_env.cli import parse_args
from hunt_env.validation import check_at_least

__all__ = ["Args", "run", "benchmark_filter", "replay_filter", "main"]

DEFAULT_STUDENT = os.path.join("checkpoints", "dagger_all_velocity", "model.zip")
#: The filter benchmark's proposals: pitching toward the points (ctbr), the rear motors
#: above the front ones (thrusts), 6 m/s ahead (velocity).
_FILTER_PROPOSALS = {
    "ctbr": (-0.5, 0.0, 0.3, 0.0),
    "thrusts": (-0.55, -0.45, -0.45, -0.55),
    "velocity": (0.6, 0.0, 0.0, 0.0),
}
#: The brake's rough reaction time [s] and deceleration [m/s^2] (g tan 35 deg), to place
#: the benchmark's points where braking is marginal.
_REACTION_S = 0.15
_BRAKE_DECELERATION = 6.9
#: Steps run before timing a network (allocator, caches).
_WARMUP = 20


def _ms(samples) -> tuple[float, float]:
    a = np.asarray(samples, dtype=float) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def _student(path: str | None, env):
    """The student at ``path``, else an untrained recurrent student of the shipped
    architecture (inference time does not depend on the weights)."""
    from policies.learned import flat_observation_info, load_learned
    from policies.students import StudentPolicy, build_student

    if path and os.path.exists(path):
        return load_learned(path, env), path
    obs_dim, grid, action_type = flat_observation_info(env)
    meta = {
        "obs_dim": obs_dim,
        "depth_grid": list(grid) if grid else None,
        "action_dim": 4,
        "action_type": action_type,
        "student": {
            "policy_class": "HuntRecurrentPolicy",
            "policy_kwargs": {
                "net_arch": {"pi": [128, 128], "vf": [64]},
                "activation": "relu",
                "lstm_hidden_size": 128,
                "action_offset": actions.hover_action(action_type, env.unwrapped.published.vehicle).tolist(),
                "features_extractor_kwargs": {"encoder": "cnn", "far": float(env.unwrapped.published.camera.far)},
            },
        },
    }
    return StudentPolicy(build_student(meta), meta, env), "untrained recurrent stand-in (CNN, LSTM 128, 128-128)"


def run(
    student: str | None = DEFAULT_STUDENT,
    steps: int = 400,
    action_type: str | None = None,
    seed: int = 1_000_000,
    realism: str = "ideal",
) -> dict:
    """Run the benchmark (module docstring) and return its figures; the recorded flights
    fly under the ``realism`` preset (``field``: the filter replays them with the
    published latency, delay and bounds)."""
    import gymnasium as gym
    import torch as th

    import hunt_env  # noqa: F401
    from policies.learned import read_meta
    from policies.safety_filter.qp import FILTERED_ACTION_TYPES

    th.set_num_threads(1)
    if action_type is None:
        meta = read_meta(student) if student and os.path.exists(student) else None
        action_type = (meta or {}).get("action_type", "ctbr")
    # The filter on the expert's own ctbr flight (its native interface, the filter's
    # minimal-intervention target), and on the student's action type where that differs.
    replays = {}
    if action_type != "ctbr":
        env = gym.make("HuntForest-v0", action_type="ctbr", realism=realism)
        try:
            ctbr_record, ctbr_actions, _ = _expert_flight(env, steps, seed)
            replays["ctbr"] = replay_filter(ctbr_record, ctbr_actions, env.unwrapped.published)
        finally:
            env.close()
    env = gym.make("HuntForest-v0", action_type=action_type, realism=realism)
    try:
        record, expert_actions, expert = _expert_flight(env, steps, seed)
        filtered = action_type in FILTERED_ACTION_TYPES
        if filtered:
            replays[action_type] = replay_filter(record, expert_actions, env.unwrapped.published)
        # Expert, replayed on the recorded stream.
        expert.reset(seed)
        t_expert = []
        for o in record:
            t0 = time.perf_counter()
            expert.act(o)
            t_expert.append(time.perf_counter() - t0)
        pol, student_desc = _student(student, env)
        flats = [pol.flatten(o) for o in record]
        t_infer, t_act = _time_student(pol, record, flats)
        t_eager = _time_eager(pol, flats)
        onnx = _time_onnx(pol, flats)
    finally:
        env.close()
    flt = benchmark_filter(action_type, n=400) if filtered else {}
    e_med, e_p95 = _ms(t_expert)
    s_med, s_p95 = _ms(t_infer)
    a_med, a_p95 = _ms(t_act)
    return {
        "realism": realism,
        "student_infer_ms": s_med,
        "student_infer_p95_ms": s_p95,
        "student_eager_infer_ms": _ms(t_eager)[0] if t_eager else None,
        "student_act_ms": a_med,
        "student_act_p95_ms": a_p95,
        "expert_step_ms": e_med,
        "expert_step_p95_ms": e_p95,
        "expert_to_student_ratio": e_med / s_med if s_med > 0 else None,
        **onnx,
        "filter_median_ms": flt.get("filter_median_ms"),
        "filter_p95_ms": flt.get("filter_p95_ms"),
        "filter_step_median_ms": flt.get("filter_step_median_ms"),
        "filter_statuses": flt.get("statuses"),
        "filter_replay": replays.get("ctbr"),
        "filter_replay_by_action_type": replays,
        "steps": len(record),
        "action_type": action_type,
        "student": student_desc,
        "torch_threads": th.get_num_threads(),
        "machine": (
            f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cpus, Python {sys.version.split()[0]}"
        ).strip(),
    }


def _expert_flight(env, steps: int, seed: int):
    """One expert episode of at most ``steps`` steps: ``(observations, actions, expert)``."""
    from controllers.hunt import HuntExpert

    expert = HuntExpert.for_env(env)
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    record, expert_actions = [], []
    for _ in range(steps):
        record.append(obs)
        expert_actions.append(np.asarray(expert.act(obs), dtype=float))
        obs, _, term, trunc, _ = env.step(expert_actions[-1])
        if term or trunc:
            break
    return record, expert_actions, expert


def _time_student(pol, record, flats) -> tuple[list[float], list[float]]:
    """Seconds per step of the network alone and of ``act``, on the recorded stream, after
    a warm-up; a recurrent student carries its state in both."""
    from policies.students import StudentPolicy

    if isinstance(pol, StudentPolicy):
        infer = pol.step
    else:  # the older MLP format: memoryless

        def infer(flat, state):
            return pol.policy_action(flat), None

    state = None
    for f in flats[:_WARMUP]:
        _, state = infer(f, state)
        pol.act(record[0])
    state = None
    pol.reset()
    t_infer, t_act = [], []
    for o, f in zip(record, flats):
        t0 = time.perf_counter()
        _, state = infer(f, state)
        t1 = time.perf_counter()
        pol.act(o)
        t2 = time.perf_counter()
        t_infer.append(t1 - t0)
        t_act.append(t2 - t1)
    return t_infer, t_act


def _time_eager(pol, flats) -> list[float]:
    """Seconds per step of a :mod:`policies.students` student's eager modules (``[]`` for
    the older MLP format)."""
    from policies.students import StudentPolicy

    if not isinstance(pol, StudentPolicy):
        return []
    return _time_steps(StudentPolicy(pol.sb3_policy, pol.meta, traced=False).step, flats)


def _time_steps(step, flats) -> list[float]:
    """Seconds per ``step(flat, state) -> (action, state)`` call over ``flats``, the state
    carried, after a warm-up."""
    state = None
    for f in flats[:_WARMUP]:
        _, state = step(f, state)
    state, times = None, []
    for f in flats:
        t0 = time.perf_counter()
        _, state = step(f, state)
        times.append(time.perf_counter() - t0)
    return times


def _time_onnx(pol, flats) -> dict:
    """``onnx_infer_ms`` (median, p95) and ``onnx_max_abs_diff`` of a
    :mod:`policies.students` student through onnxruntime, one intra-op thread; ``{}``
    for the older MLP format or without onnx / onnxruntime."""
    import importlib.util

    from policies.students import StudentPolicy

    if not isinstance(pol, StudentPolicy) or any(importlib.util.find_spec(m) is None for m in ("onnx", "onnxruntime")):
        return {}
    from policies.export import OnnxStudent, compare_onnx, student_to_onnx

    exporter = "dynamo" if importlib.util.find_spec("onnxscript") is not None else "torchscript"
    ox = OnnxStudent(student_to_onnx(pol.sb3_policy, pol.meta, exporter), threads=1)
    med, p95 = _ms(_time_steps(ox.step, flats))
    diff = compare_onnx(ox, pol, flats)
    return {"onnx_infer_ms": med, "onnx_infer_p95_ms": p95, "onnx_max_abs_diff": diff["action_max_abs_diff"]}


def replay_filter(observations, proposals, published, config=None) -> dict:
    """The safety filter on a recorded flight: each observation with its proposed action
    through :class:`policies.safety_filter.ObservationFilter` (open loop: the filter's
    output is not flown).

    :param observations: the recorded Dict observations, in order.
    :param proposals: the action proposed at each (the recorded policy's).
    :param published: the environment's published parameters.
    :param config: a :class:`policies.safety_filter.SafetyFilterConfig` (``None``: defaults).
    :return: ``{"steps", "statuses": {status: count}, "changed_fraction" (a change above
        ``change_tol`` or a brake), "infeasible_fraction", "step_median_ms" (estimate +
        rows + QP), "qp_median_ms" (over the steps that solved a QP; ``nan`` if none)}``.
    """
    from policies.safety_filter import SafetyFilterConfig
    from policies.safety_filter.policy import ObservationFilter

    cfg = config or SafetyFilterConfig()
    obs_filter = ObservationFilter(published, cfg)
    step_ms, qp_ms, statuses, changed = [], [], {}, 0
    for obs, proposal in zip(observations, proposals):
        t0 = time.perf_counter()
        r = obs_filter(obs, proposal)
        step_ms.append(1e3 * (time.perf_counter() - t0))
        statuses[r.status] = statuses.get(r.status, 0) + 1
        changed += int(r.change > cfg.change_tol or r.status in ("infeasible", "solver_failed"))
        if r.solve_ms > 0:
            qp_ms.append(r.solve_ms)
    n = max(len(step_ms), 1)
    return {
        "steps": len(step_ms),
        "statuses": statuses,
        "changed_fraction": changed / n,
        "infeasible_fraction": statuses.get("infeasible", 0) / n,
        "step_median_ms": float(np.median(step_ms)) if step_ms else float("nan"),
        "qp_median_ms": float(np.median(qp_ms)) if qp_ms else float("nan"),
    }


def benchmark_filter(action_type: str = "ctbr", n: int = 500, seed: int = 0, config=None) -> dict:
    """Median and p95 of the safety filter on random states near obstacles, where braking
    after the proposal is marginal (most calls solve a QP).

    :param config: a :class:`policies.safety_filter.SafetyFilterConfig` (``None``: defaults).
    :return: ``{"filter_median_ms" (the QP), "filter_p95_ms",
        "filter_step_median_ms" (rows + QP, the whole :meth:`SafetyFilter.filter`),
        "statuses": {status: count}}``.
    """
    from controllers.hunt.model import NX, Q_RB, V_RB
    from hunt_env.vehicle import VehicleParams
    from policies.safety_filter import SafetyFilter

    rng = np.random.default_rng(seed)
    flt = SafetyFilter(VehicleParams(), action_type, config)
    K = flt.n_points
    real = np.arange(K) < K - flt.config.n_unseen  # the unseen-space slots stay empty
    qp_ms, step_ms, statuses = [], [], {}
    for _ in range(n):
        x0 = np.zeros(NX)
        x0[V_RB] = [rng.uniform(1.5, 3.0), rng.normal(0, 0.3), rng.normal(0, 0.2)]
        x0[Q_RB] = [1.0, 0.0, 0.0, 0.0]
        # Points about where the brake stops (r_safe + reaction + v^2 / 2a), so that
        # braking after the proposal is marginal and most calls solve a QP.
        v = x0[V_RB][0]
        stop = 0.6 + _REACTION_S * v + v**2 / (2.0 * _BRAKE_DECELERATION)
        centre = np.array([stop * rng.uniform(1.0, 1.3), rng.normal(0, 0.3), 0.0])
        points = centre + rng.normal(0.0, 0.1, (K, 3))
        proposal = np.array(_FILTER_PROPOSALS[action_type]) + rng.normal(0, 0.03, 4)
        t0 = time.perf_counter()
        r = flt.filter(proposal, x0, points, real)
        step_ms.append(1e3 * (time.perf_counter() - t0))
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if r.solve_ms > 0:
            qp_ms.append(r.solve_ms)
    return {
        "filter_median_ms": float(np.median(qp_ms)) if qp_ms else float("nan"),
        "filter_p95_ms": float(np.percentile(qp_ms, 95)) if qp_ms else float("nan"),
        "filter_step_median_ms": float(np.median(step_ms)),
        "statuses": statuses,
    }


@dataclass
class Args:
    student: str = DEFAULT_STUDENT
    """student zip"""
    steps: int = 400
    """observations recorded and replayed"""
    action_type: str | None = None
    """thrusts, ctbr or velocity (default: the student's)"""
    realism: str = "ideal"
    """realism preset of the recorded flights (field: the filter replays them under the published latency,
    delay and bounds)"""
    json: bool = False
    """print one JSON object"""

    def __post_init__(self):
        from hunt_env.realism import PRESETS
        from hunt_env.validation import check_choice

        check_choice("--realism", self.realism, tuple(PRESETS))
        if self.action_type is not None:
            actions.action_type(self.action_type, what="--action-type")
        check_at_least("--steps", self.steps, 1)


def main(argv=None) -> dict:
    a = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m policies.bench")
    out = run(a.student, a.steps, a.action_type, realism=a.realism)
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:32s} {v}")
    return out


if __name__ == "__main__":
    main()

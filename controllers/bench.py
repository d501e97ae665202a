"""Speed benchmark of the HUNT expert (one core; measure, never assert in tests).

Usage::

    python -m controllers.bench            # a table
    python -m controllers.bench --json     # one JSON object

1. A closed-loop HuntForest-v0 episode is flown by the expert and its observations are
   recorded; a fresh expert then replays them (the expert is deterministic, so it takes
   the same decisions) and every part is timed: the UKF step (both filters), the
   obstacle points, the free-space heading on each recorded depth image, the NMPC-CBF
   solve (N = 10, K = 10 CBF rows per stage) and the whole expert step.
2. The closed loop at each ``--rates`` pair (control rate : depth/CBF refresh rate, the
   paper's 200 Hz NMPC with 60 Hz CBF rows beside the default 50 : 30): the expert flies
   HuntForest-v0 for ``--seconds`` of simulated time and the wall time of environment plus
   expert gives the real-time factor on one core (> 1: faster than real time).
3. :func:`controllers.bench_nmpc.bench_nmpc` times the NMPC on representative problems
   and solves the same problems with IPOPT for the cost gap of the real-time iteration
   and the speed-up over IPOPT, in the same run.

Targets: NMPC median <= 1 ms and p99 <= 3 ms, expert step median <= 2 ms, cost gap <= 5 %,
the closed loop at 200 Hz faster than real time.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args
from hunt_env.validation import check_at_least, check_positive


def record_observations(env_id: str = "HuntForest-v0", seed: int = 0, seconds: float = 15.0) -> list[dict]:
    """Fly the expert for ``seconds`` and return the observations it saw."""
    from controllers.hunt import HuntExpert
    from hunt_env.envs import ENV_CLASSES

    env = ENV_CLASSES[env_id]()
    expert = HuntExpert.for_env(env)
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    recorded = []
    for _ in range(int(seconds * env.ctrl_freq)):
        recorded.append({k: v.copy() for k, v in obs.items()})
        obs, _, term, trunc, _ = env.step(expert.act(obs))
        if term or trunc:
            break
    env.close()
    return recorded


def closed_loop(
    env_id: str = "HuntForest-v0",
    ctrl_freq: float = 50.0,
    depth_rate: float = 30.0,
    seconds: float = 15.0,
    seed: int = 0,
) -> dict:
    """Wall time of environment plus expert flying ``seconds`` of simulated time (a
    finished episode restarts on the next seed; the resets are outside the clock)."""
    from controllers.hunt import HuntExpert
    from hunt_env.envs import ENV_CLASSES

    env = ENV_CLASSES[env_id](ctrl_freq=ctrl_freq, depth_rate=depth_rate)
    expert = HuntExpert.for_env(env)
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    n, wall, act, resets = int(round(seconds * ctrl_freq)), 0.0, 0.0, 0
    for _ in range(n):
        t0 = time.perf_counter()
        a = expert.act(obs)
        t1 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(a)
        wall += time.perf_counter() - t0
        act += t1 - t0
        if term or trunc:
            resets += 1
            obs, _ = env.reset(seed=seed + resets)
            expert.reset(seed + resets)
    env.close()
    return {
        "ctrl_freq": ctrl_freq,
        "depth_rate": depth_rate,
        "steps": n,
        "real_time_factor": n / ctrl_freq / wall,
        "step_ms": 1e3 * wall / n,
        "expert_share": act / wall,
        "episodes_ended": resets,
    }


def replay(observations: list[dict], env_id: str = "HuntForest-v0") -> dict:
    """Time every part of the expert on recorded observations."""
    from controllers.hunt import HuntExpert
    from controllers.hunt.references import free_space_heading
    from hunt_env.envs import ENV_CLASSES

    env = ENV_CLASSES[env_id](depth=True)
    expert = HuntExpert.for_env(env)
    env.close()
    expert.reset(0)
    parts = {"ukf": [], "obstacles": [], "reference": [], "nmpc": [], "total": []}
    step = []
    for obs in observations:
        t = time.perf_counter()
        expert.act(obs)
        step.append(time.perf_counter() - t)
        for k in parts:
            parts[k].append(expert.timings_ms[k])
    fs = []
    for obs in observations[:: max(1, len(observations) // 300)]:
        t = time.perf_counter()
        free_space_heading(obs["depth"], expert.camera, obs["attitude"])
        fs.append(time.perf_counter() - t)
    ms = {k: np.asarray(v) for k, v in parts.items()}
    step_ms = np.asarray(step) * 1e3
    return {
        "steps": len(observations),
        "expert_step_median_ms": float(np.median(step_ms)),
        "expert_step_p99_ms": float(np.percentile(step_ms, 99)),
        "ukf_median_ms": float(np.median(ms["ukf"])),
        "obstacles_median_ms": float(np.median(ms["obstacles"])),
        "reference_median_ms": float(np.median(ms["reference"])),
        "nmpc_closed_loop_median_ms": float(np.median(ms["nmpc"])),
        "nmpc_closed_loop_p99_ms": float(np.percentile(ms["nmpc"], 99)),
        "free_space_median_ms": float(np.median(fs) * 1e3),
        "nmpc_failed": expert.stats["nmpc_failed"],
        "nmpc_slow": expert.stats["nmpc_slow"],
    }


@dataclass(frozen=True)
class Args:
    """Command line of ``python -m controllers.bench``."""

    json: bool = False
    """print one JSON object"""
    seconds: float = 15.0
    """length of the recorded closed-loop run [s]"""
    n: int = 400
    """NMPC solves per representative problem"""
    rates: tuple[str, ...] = ("50:30", "200:60")
    """closed-loop rate pairs, control Hz : depth (CBF refresh) Hz, comma-separated"""

    def __post_init__(self):
        check_positive("--seconds", self.seconds)
        check_at_least("--n", self.n, 1)
        for pair in self.rates:
            parse_rates(pair)


def parse_rates(pair: str) -> tuple[float, float]:
    """``"200:60"`` -> ``(200.0, 60.0)``; a clear error naming the pair otherwise."""
    try:
        ctrl, depth = (float(x) for x in pair.split(":"))
    except ValueError:
        raise ValueError(f"--rates takes control:depth pairs in Hz such as 200:60, got {pair!r}") from None
    if not (ctrl > 0 and 0 < depth <= ctrl):
        raise ValueError(f"--rates {pair!r}: needs 0 < depth rate <= control rate")
    return ctrl, depth


def main(argv=None) -> None:
    from controllers.bench_nmpc import bench_nmpc

    args = parse_args(Args, argv, description=__doc__, prog="python -m controllers.bench")

    observations = record_observations(seconds=args.seconds)
    out = replay(observations)
    for pair in args.rates:
        ctrl, depth = parse_rates(pair)
        loop = closed_loop(ctrl_freq=ctrl, depth_rate=depth, seconds=args.seconds)
        tag = f"{ctrl:g}hz"
        out[f"closed_loop_rtf_{tag}"] = loop["real_time_factor"]
        out[f"closed_loop_step_ms_{tag}"] = loop["step_ms"]
        out[f"closed_loop_expert_share_{tag}"] = loop["expert_share"]
    nmpc = bench_nmpc(n=args.n)
    out.update(
        {
            "nmpc_median_ms": nmpc["median_ms"],
            "nmpc_p99_ms": nmpc["p99_ms"],
            "ipopt_median_ms": nmpc["ipopt_median_ms"],
            "ipopt_speedup": nmpc["ipopt_median_ms"] / nmpc["median_ms"],
            "cost_gap": nmpc["cost_gap"],
            "qp_solver": nmpc["solver"],
            "compiled": nmpc["compiled"],
            "machine": f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}",
        }
    )
    if args.json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        print(f"{k:30s} {v:.3f}" if isinstance(v, float) else f"{k:30s} {v}")


if __name__ == "__main__":
    main()

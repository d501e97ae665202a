"""Environment benchmark: steps per second, real-time factor, reset time and memory.

Usage::

    python -m hunt_env.bench                 # every id, depth on and off, a table
    python -m hunt_env.bench --json          # one JSON object per line
    python -m hunt_env.bench --env HuntForest-v0 --seconds 20 --resets 1000
    python -m hunt_env.bench --env HuntForest-v0,HuntUrban-v0
    python -m hunt_env.bench --env HuntForest-v0 --realism ideal,field   # the cost of "field"
    python -m hunt_env.bench --env HuntTraverse-v0 --ctrl-freq 50,10      # deciding at 10 Hz

The vehicle hovers on the motors' hover thrust with sensor noise on (the camera sees a
steady view of the scene, as in flight; an episode that ends restarts on the same scene
with its reset outside the step clock); each configuration runs in its own process so
that resident memory is per environment.  Targets (one core): HuntForest-v0 with 64 x 48
depth at 30 Hz and 50 Hz control >= 15x real time, depth off >= 60x, reset <= 50 ms,
<= 300 MB resident per environment, and no memory growth over 1000 resets.  With
``--realism ideal,field`` every configuration runs under both and the ``field`` row
carries ``steps_ratio_to_ideal`` (its steps per second over the ideal row's, same run;
target >= 0.85).  ``--ctrl-freq`` times each configuration at each control rate, the
depth camera at the default 30 Hz or the control rate where that is lower (as a
learner deciding at 10 Hz trains, ``ctrl_freq=10, depth_rate=10``); the real-time factor
compares the rates on simulated flight per second.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import time
from dataclasses import dataclass

from hunt_env.cli import parse_args
from hunt_env.env import DEFAULT_CTRL_FREQ
from hunt_env.validation import check_at_least, check_in_range, check_positive


def _rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def measure(
    env_id: str, depth: bool, seconds: float, resets: int, ctrl_freq: float = DEFAULT_CTRL_FREQ, realism: str = "ideal"
) -> dict:
    """Time ``seconds`` of simulated flight and ``resets`` resets of one environment."""
    import numpy as np

    import hunt_env  # noqa: F401
    from hunt_env.actions import hover_action
    from hunt_env.env import DEFAULT_DEPTH_RATE, HuntEnv
    from hunt_env.envs import ENV_CLASSES

    rss_start = _rss_mb()
    env = ENV_CLASSES[env_id](
        depth=depth, ctrl_freq=ctrl_freq, depth_rate=min(DEFAULT_DEPTH_RATE, ctrl_freq), realism=realism
    )
    hover = hover_action(env.action_type, env.vehicle)
    env.reset(seed=0)
    n = int(seconds * ctrl_freq)
    # Steps only: an episode that ends (under "field" the open-loop hover drifts into the
    # floor or off the map) restarts on the same scene outside the clock, so both presets
    # time the same forest and reset cost stays in the reset figures below.
    elapsed, ended = 0.0, 0
    t0 = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc, _ = env.step(hover)
        if term or trunc:
            elapsed += time.perf_counter() - t0
            ended += 1
            env.reset(seed=0)
            t0 = time.perf_counter()
    elapsed += time.perf_counter() - t0
    reset_times = []
    rss_after_first = None
    for k in range(resets):
        t = time.perf_counter()
        env.reset(seed=1000 + k)
        reset_times.append(time.perf_counter() - t)
        if k == min(49, resets - 1):
            rss_after_first = _rss_mb()
    rss_end = _rss_mb()
    env.close()
    assert isinstance(env, HuntEnv)
    return {
        "env": env_id,
        "depth": depth,
        "depth_resolution": "64x48" if depth else None,
        "ctrl_freq": ctrl_freq,
        "realism": realism,
        "steps": n,
        "episodes_ended": ended,
        "steps_per_s": n / elapsed,
        "real_time_factor": n / ctrl_freq / elapsed,
        "reset_ms_median": 1e3 * float(np.median(reset_times)) if reset_times else None,
        "reset_ms_p95": 1e3 * float(np.percentile(reset_times, 95)) if reset_times else None,
        "resets": resets,
        "rss_mb": rss_end,
        "rss_env_mb": rss_end - rss_start,
        "rss_growth_mb": (rss_end - rss_after_first) if rss_after_first is not None else None,
    }


def _worker(args, queue):
    queue.put(measure(*args))


@dataclass
class Args:
    env: tuple[str, ...] = ()
    """environment ids, comma-separated (default: all)"""
    seconds: float = 10.0
    """simulated seconds per configuration"""
    resets: int = 100
    """resets timed after the flight"""
    json: bool = False
    """one JSON object per line"""
    realism: tuple[str, ...] = ("ideal",)
    """realism presets to time, comma-separated (ideal, field)"""
    ctrl_freq: tuple[float, ...] = (DEFAULT_CTRL_FREQ,)
    """control rates to time [Hz], comma-separated (depth at min(30, rate))"""

    def __post_init__(self):
        from hunt_env import ENV_IDS

        unknown = [e for e in self.env if e not in ENV_IDS]
        if unknown:
            raise ValueError(f"--env must name ids of {ENV_IDS}, got {unknown}")
        check_positive("--seconds", self.seconds)
        check_at_least("--resets", self.resets, 0)
        bad = [r for r in self.realism if r not in ("ideal", "field")]
        if bad or not self.realism:
            raise ValueError(f"--realism must name presets of ('ideal', 'field'), got {list(self.realism)}")
        if not self.ctrl_freq:
            raise ValueError("--ctrl-freq needs at least one rate")
        for rate in self.ctrl_freq:
            check_in_range("--ctrl-freq", rate, 10.0, 500.0)


def main(argv=None) -> None:
    from hunt_env import ENV_IDS

    args = parse_args(Args, argv, description=__doc__, prog="python -m hunt_env.bench")
    ctx = mp.get_context("spawn")
    rows = []
    for env_id in args.env or ENV_IDS:
        for rate in args.ctrl_freq:
            for depth in (True, False):
                ideal = None
                for realism in args.realism:
                    q = ctx.Queue()
                    p = ctx.Process(target=_worker, args=((env_id, depth, args.seconds, args.resets, rate, realism), q))
                    p.start()
                    row = q.get()
                    p.join()
                    row["machine"] = f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
                    if realism == "ideal":
                        ideal = row
                    elif ideal is not None:
                        row["steps_ratio_to_ideal"] = row["steps_per_s"] / ideal["steps_per_s"]
                    rows.append(row)
                    if args.json:
                        print(json.dumps(row), flush=True)
    if not args.json:
        head = ("Hz", "realism", "depth", "steps/s", "RTF", "reset ms", "RSS MB", "growth")
        widths = (4, 7, 5, 9, 7, 9, 7, 7)
        print(f"{'env':18s} " + " ".join(f"{h:>{w}s}" for h, w in zip(head, widths)))
        for r in rows:
            print(
                f"{r['env']:18s} {r['ctrl_freq']:4g} {r['realism']:>7s} {str(r['depth']):>5s} {r['steps_per_s']:9.0f} "
                f"{r['real_time_factor']:7.1f} {r['reset_ms_median']:9.1f} {r['rss_mb']:7.0f} {r['rss_growth_mb']:7.1f}"
            )


if __name__ == "__main__":
    main()

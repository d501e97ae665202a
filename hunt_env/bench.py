"""Environment benchmark: steps per second, real-time factor, reset time and memory.

Usage::

    python -m hunt_env.bench                 # every id, depth on and off, a table
    python -m hunt_env.bench --json          # one JSON object per line
    python -m hunt_env.bench --env HuntForest-v0 --seconds 20 --resets 1000
    python -m hunt_env.bench --env HuntForest-v0,HuntUrban-v0
    python -m hunt_env.bench --env HuntForest-v0 --realism ideal,field   # the cost of "field"
    python -m hunt_env.bench --env HuntTraverse-v0 --ctrl-freq 50,10      # deciding at 10 Hz
    python -m hunt_env.bench --env HuntForest-v0 --anchor pyflyt          # against PyFlyt

The vehicle hovers on the motors' hover thrust with sensor noise on (the camera sees a
steady view of the scene, as in flight; an episode that ends restarts on the same scene
with its reset outside the step clock); each configuration runs in its own process so
that resident memory is per environment.  Targets (one core): HuntForest-v0 with 64 x 48
depth at 30 Hz and 50 Hz control >= 15x real time, depth off >= 60x, reset <= 50 ms,
<= 300 MB resident per environment, and no memory growth over 1000 resets.  With
``--realism ideal,field`` every configuration runs under both and the ``field`` row
carries ``steps_ratio_to_ideal``: field's step rate over ideal's, measured by
:func:`paired_ratio` in a process of its own with both environments stepped alternately
(target >= 0.85), beside ``steps_ratio_to_ideal_sequential``, the ratio of the two rows.
``--ctrl-freq`` times each configuration at each control rate, the
depth camera at the default 30 Hz or the control rate where that is lower (as a
learner deciding at 10 Hz trains, ``ctrl_freq=10, depth_rate=10``); the real-time factor
compares the rates on simulated flight per second.

``--anchor pyflyt`` also times PyFlyt's ``PyFlyt/QuadX-Hover-v4`` (PyFlyt 0.29, on
PyBullet; its defaults: 40 Hz agent rate, 240 Hz physics, no camera) in the same run, in a
process of its own before the HUNT rows, on its hover action (zero body rates and the
hover thrust in its default rates-and-thrust mode, :data:`PYFLYT_HOVER_THRUST`).  Its real-time
factor is simulated seconds at its agent rate per wall second; every HUNT row then carries
``real_time_factor_ratio_to_pyflyt`` (its real-time factor over PyFlyt's; budget: HuntForest-v0
with depth off, like gym-pybullet-drones' empty world, >= 0.6).  PyFlyt 0.29 pins
``numpy<2`` but runs under numpy 2; install it beside this package without touching numpy::

    pip install --no-deps pyflyt==0.29.0   # numba, its other need, is a dependency of this package
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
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


def _hovering_env(env_id: str, depth: bool, ctrl_freq: float, realism: str):
    """A timed configuration: the environment (depth at min(30 Hz, the control rate)),
    reset on seed 0, and its hover action."""
    import hunt_env  # noqa: F401
    from hunt_env.actions import hover_action
    from hunt_env.env import DEFAULT_DEPTH_RATE
    from hunt_env.envs import ENV_CLASSES

    env = ENV_CLASSES[env_id](
        depth=depth, ctrl_freq=ctrl_freq, depth_rate=min(DEFAULT_DEPTH_RATE, ctrl_freq), realism=realism
    )
    hover = hover_action(env.action_type, env.vehicle)
    env.reset(seed=0)
    return env, hover


def measure(
    env_id: str, depth: bool, seconds: float, resets: int, ctrl_freq: float = DEFAULT_CTRL_FREQ, realism: str = "ideal"
) -> dict:
    """Time ``seconds`` of simulated flight and ``resets`` resets of one environment."""
    import numpy as np

    import hunt_env  # noqa: F401
    from hunt_env.env import HuntEnv

    rss_start = _rss_mb()
    env, hover = _hovering_env(env_id, depth, ctrl_freq, realism)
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


#: The anchors ``--anchor`` can time, with the Gymnasium id each one flies.
ANCHORS = {"pyflyt": "PyFlyt/QuadX-Hover-v4"}
#: How to install each anchor beside this package (``pyflyt==0.29.0`` pins ``numpy<2``, which
#: its hover environment does not need: ``--no-deps`` keeps this environment's numpy).
ANCHOR_INSTALL = {"pyflyt": "pip install numba && pip install --no-deps pyflyt==0.29.0"}
#: PyFlyt QuadX's hover action in its default flight mode 0 (body rates [rad/s], then a
#: normalised thrust in [0, 0.8]): zero rates and this thrust, within a few per cent of the
#: one that holds the height (its reset leaves the vehicle sinking at about 0.8 m/s; this
#: thrust arrests that and keeps it airborne for most of its 10 s episode).
PYFLYT_HOVER_THRUST = 0.3054


def check_anchor_available(anchor: str) -> None:
    """Raise ``RuntimeError`` saying how to install ``anchor`` when it cannot be imported."""
    module = {"pyflyt": "PyFlyt"}[anchor]
    if importlib.util.find_spec(module) is None:
        raise RuntimeError(
            f"--anchor {anchor} times {ANCHORS[anchor]}, which needs the {module} package (0.29), not "
            f"importable here; install it into this environment with: {ANCHOR_INSTALL[anchor]}"
        )


def measure_pyflyt(seconds: float) -> dict:
    """Time ``seconds`` of simulated hover of ``PyFlyt/QuadX-Hover-v4`` (steps only: an
    episode that ends, by its time limit or by drifting out of its dome, restarts outside
    the clock)."""
    import gymnasium as gym
    import numpy as np
    import PyFlyt.gym_envs  # noqa: F401  (registers the PyFlyt/ ids)

    rss_start = _rss_mb()
    env = gym.make(ANCHORS["pyflyt"])
    u = env.unwrapped
    hover = np.array([0.0, 0.0, 0.0, PYFLYT_HOVER_THRUST])
    env.reset(seed=0)  # builds the aviary (u.env)
    # One agent step is env_step_ratio steps of the drones' control loop.
    agent_hz = 1.0 / (u.env_step_ratio * u.env.drones[0].control_period)
    n = int(seconds * agent_hz)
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
    rss_end = _rss_mb()
    env.close()
    return {
        "env": ANCHORS["pyflyt"],
        "anchor": "pyflyt",
        "version": importlib.metadata.version("PyFlyt"),
        "depth": False,
        "ctrl_freq": agent_hz,
        "physics_freq": float(u.env.physics_hz),
        "steps": n,
        "episodes_ended": ended,
        "steps_per_s": n / elapsed,
        "real_time_factor": n / agent_hz / elapsed,
        "rss_mb": rss_end,
        "rss_env_mb": rss_end - rss_start,
    }


def _worker(args, queue):
    try:
        queue.put(measure(*args))
    except BaseException as e:  # the parent waits on the queue: tell it
        queue.put({"error": f"{type(e).__name__}: {e}"})
        raise


def _anchor_worker(args, queue):
    try:
        queue.put(measure_pyflyt(*args))
    except BaseException as e:
        queue.put({"error": f"{type(e).__name__}: {e}"})
        raise


#: Steps per chunk of :func:`paired_ratio`.
PAIR_CHUNK = 100


def paired_ratio(env_id: str, depth: bool, seconds: float, ctrl_freq: float = DEFAULT_CTRL_FREQ) -> dict:
    """The cost of ``field`` over ``ideal`` measured in one process: both environments
    hover side by side, stepped alternately in chunks of :data:`PAIR_CHUNK` steps, each
    chunk timed in CPU time (``time.process_time``; resets outside the clock, the first
    chunk of each a warm-up), so that both see the same machine from moment to moment.
    Two presets timed in two processes one after the other see whatever else the machine
    did meanwhile; on a shared machine that scatters their ratio by more than the
    difference it measures.

    :returns: ``{"steps": per preset, "cpu_us_per_step": {"ideal", "field"}, "ratio"}``
        with ``ratio`` the field rate over the ideal rate.
    """
    import hunt_env  # noqa: F401

    pair = {realism: _hovering_env(env_id, depth, ctrl_freq, realism) for realism in ("ideal", "field")}
    chunks = max(1, int(seconds * ctrl_freq / PAIR_CHUNK))
    cpu = dict.fromkeys(pair, 0.0)
    for c in range(chunks + 1):
        for realism, (env, hover) in pair.items():
            t, reset_s = time.process_time(), 0.0
            for _ in range(PAIR_CHUNK):
                _, _, term, trunc, _ = env.step(hover)
                if term or trunc:
                    t_reset = time.process_time()
                    env.reset(seed=0)
                    reset_s += time.process_time() - t_reset
            if c > 0:
                cpu[realism] += time.process_time() - t - reset_s
    for env, _ in pair.values():
        env.close()
    us = {k: 1e6 * v / (chunks * PAIR_CHUNK) for k, v in cpu.items()}
    return {"steps": chunks * PAIR_CHUNK, "cpu_us_per_step": us, "ratio": us["ideal"] / us["field"]}


def _paired_worker(args, queue):
    try:
        queue.put(paired_ratio(*args))
    except Exception as exc:  # reported by _in_process, not left waiting
        queue.put({"error": f"{type(exc).__name__}: {exc}"})


def _in_process(target, args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(args, q))
    p.start()
    row = q.get()
    p.join()
    if "error" in row:
        raise RuntimeError(f"the benchmark process of {args} failed: {row['error']}")
    row["machine"] = f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
    return row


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
    anchor: tuple[str, ...] = ()
    """other simulators to time in the same run, comma-separated (pyflyt)"""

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
        bad = [a for a in self.anchor if a not in ANCHORS]
        if bad:
            raise ValueError(f"--anchor must name anchors of {tuple(ANCHORS)}, got {list(self.anchor)}")


def main(argv=None) -> None:
    from hunt_env import ENV_IDS

    args = parse_args(Args, argv, description=__doc__, prog="python -m hunt_env.bench")
    for anchor in args.anchor:
        check_anchor_available(anchor)
    rows = []
    anchor_rtf = None
    if "pyflyt" in args.anchor:  # before the HUNT rows, which carry the ratio to it
        row = _in_process(_anchor_worker, (args.seconds,))
        anchor_rtf = row["real_time_factor"]
        rows.append(row)
        if args.json:
            print(json.dumps(row), flush=True)
    for env_id in args.env or ENV_IDS:
        for rate in args.ctrl_freq:
            for depth in (True, False):
                ideal = None
                for realism in args.realism:
                    row = _in_process(_worker, (env_id, depth, args.seconds, args.resets, rate, realism))
                    if anchor_rtf is not None:
                        row["real_time_factor_ratio_to_pyflyt"] = row["real_time_factor"] / anchor_rtf
                    if realism == "ideal":
                        ideal = row
                    elif ideal is not None:
                        pair = _in_process(_paired_worker, (env_id, depth, args.seconds, rate))
                        row["steps_ratio_to_ideal"] = pair["ratio"]
                        row["paired_cpu_us_per_step"] = pair["cpu_us_per_step"]
                        row["steps_ratio_to_ideal_sequential"] = row["steps_per_s"] / ideal["steps_per_s"]
                    rows.append(row)
                    if args.json:
                        print(json.dumps(row), flush=True)
    if not args.json:
        head = ("Hz", "realism", "depth", "steps/s", "RTF", "reset ms", "RSS MB", "growth", "/ideal")
        widths = (4, 7, 5, 9, 7, 9, 7, 7, 7)
        print(f"{'env':18s} " + " ".join(f"{h:>{w}s}" for h, w in zip(head, widths)))
        for r in rows:
            if "anchor" in r:
                continue
            print(
                f"{r['env']:18s} {r['ctrl_freq']:4g} {r['realism']:>7s} {str(r['depth']):>5s} {r['steps_per_s']:9.0f} "
                f"{r['real_time_factor']:7.1f} {r['reset_ms_median']:9.1f} {r['rss_mb']:7.0f} {r['rss_growth_mb']:7.1f}"
                + (f" {r['steps_ratio_to_ideal']:7.3f}" if "steps_ratio_to_ideal" in r else "")
            )

        for r in rows:
            if "anchor" in r:
                print(
                    f"{r['env']} (anchor, {r['ctrl_freq']:g} Hz): {r['steps_per_s']:.0f} steps/s, "
                    f"real-time factor {r['real_time_factor']:.1f}x"
                )
        for r in rows:
            if "real_time_factor_ratio_to_pyflyt" in r:
                print(
                    f"{r['env']} {r['realism']} depth {'on' if r['depth'] else 'off'}: real-time factor "
                    f"{r['real_time_factor_ratio_to_pyflyt']:.2f}x PyFlyt's"
                )


if __name__ == "__main__":
    main()

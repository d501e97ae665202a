"""The HUNT expert's closed-loop quality suite (the figures the paper reports).

Usage::

    python -m eval.expert_quality --out runs/quality                  # everything, test seeds
    python -m eval.expert_quality --out runs/quality --quick          # 5 episodes per item
    python -m eval.expert_quality --out runs/quality --realism field  # under field realism only
    python -m eval.expert_quality --out runs/quality --items forest,canopy  # some items only

Every item runs once per ``--realism`` preset (:mod:`hunt_env.realism`; default ``ideal``
and ``field``): ``ideal`` in ``<out>/<item>``, any other preset in
``<out>/<preset>/<item>``; ``quality.json`` holds one section per preset (a run of some
items or presets updates theirs and keeps the others).

Runs ``eval.run`` for each item (resumable: rerunning skips finished episodes) and then
reads the saved trajectories for the figures that need the expert's own mode:

* Forest Search (HuntForest-v0, 2 m/s): success and collisions over the episodes.
* Traverse (HuntTraverse-v0): collisions; a speed sweep at 2, 4, 6, 8 m/s.
* Urban Search (HuntUrban-v0, held 12 s): displacement error after the expert switches to
  tracking (from 3 s after the switch on): ``[horizontal distance - d_xy, height - d_z]``,
  its norm and each component against the paper's +-0.5 m; and the share within it once
  settled (from the first step within it: the approach done).
* Urban Pursuit (HuntPursuit-v0): lateral error while pursuing (the offset perpendicular
  to the target's direction of travel, target faster than 0.5 m/s, from 3 s after the
  switch on) against the paper's 1.2 m corridor (+-0.6 m).
* Canopy (HuntCanopy-v0, 4 m/s): mean ground speed, and heading error of the body yaw
  against the take-off heading (ground truth), against the paper's 4.1 m/s and 2 deg.
* Table I columns per mission (velocity, effort, pitch: mean and max) from the metrics.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

from eval.metrics import MOVING_SPEED
from eval.paper import TABLE_I_COLUMNS
from eval.run import main as run_main
from hunt_env.cli import parse_args
from hunt_env.frames import quat_yaw, wrap_angle
from hunt_env.validation import check_at_least, check_choice

#: Time after the expert's first switch to tracking before its errors count [s].
SETTLE_S = 3.0
#: The paper's displacement tolerance while tracking, per component [m].
DISPLACEMENT_TOLERANCE_M = 0.5
#: Half the paper's pursuit corridor (1.2 m wide) [m].
PURSUIT_HALF_CORRIDOR_M = 0.6
#: Canopy: time from the start in hover before the flight counts as steady [s].
CANOPY_STEADY_AFTER_S = 5.0
#: Episodes per item: (Forest and Traverse, every other item), full and ``--quick``.
EPISODES = (50, 10)
QUICK_EPISODES = (5, 5)
#: Commanded speeds of the Traverse sweep [m/s].
TRAVERSE_SWEEP_SPEEDS = (2, 4, 6, 8)
#: Urban Search keywords: hold the target 12 s (the displacement window) within 60 s.
URBAN_KWARGS = {"hold_time": 12.0, "time_limit": 60.0}
#: The items, in the order they run (``--items`` picks some).
ITEMS = ("forest", "traverse", "traverse_sweep", "urban", "pursuit", "canopy")


@dataclass
class Args:
    out: str = "runs/quality"
    """output directory (one eval.run folder per item, and quality.json)"""
    quick: bool = False
    """5 episodes per item"""
    workers: int = 2
    """parallel episodes of each eval.run"""
    realism: tuple[str, ...] = ("ideal", "field")
    """realism presets to run every item under, comma-separated (hunt_env.realism)"""
    items: tuple[str, ...] = ITEMS
    """items to run, comma-separated: forest, traverse, traverse_sweep, urban, pursuit, canopy"""

    def __post_init__(self):
        from hunt_env.realism import PRESETS

        check_at_least("--workers", self.workers, 0)
        if not self.realism:
            raise ValueError("--realism needs at least one preset")
        for name in self.realism:
            check_choice("--realism", name, tuple(PRESETS))
        if not self.items:
            raise ValueError("--items needs at least one item")
        for name in self.items:
            check_choice("--items", name, ITEMS)


def _run(out: str, env: str, episodes: int, env_kwargs: dict | None = None, workers: int = 2) -> dict:
    argv = [
        "--env",
        env,
        "--policy",
        "hunt",
        "--episodes",
        str(episodes),
        "--suite",
        "test",
        "--out",
        out,
        "--workers",
        str(workers),
        "--resume",
        "--no-progress",
    ]
    if env_kwargs:
        argv += ["--env-kwargs", json.dumps(env_kwargs)]
    run_main(argv)
    with open(os.path.join(out, "summary.json")) as f:
        return json.load(f)


def _episodes(out: str) -> list[dict]:
    with open(os.path.join(out, "episodes.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def _trajectories(out: str):
    for rec in _episodes(out):
        if rec.get("trajectory_file"):
            yield rec, np.load(os.path.join(out, rec["trajectory_file"]), allow_pickle=True)


def _after_switch(tr) -> np.ndarray:
    """Mask of steps at least SETTLE_S after the expert's first switch to tracking."""
    mode = np.asarray(tr["mode"]).astype(str)
    t = tr["t"]
    idx = np.flatnonzero(mode == "track")
    if not len(idx):
        return np.zeros(len(t), bool)
    return (t >= t[idx[0]] + SETTLE_S) & (mode == "track")


def displacement_errors(out: str) -> dict:
    return displacement_figures(tr for _, tr in _trajectories(out))


def displacement_figures(trajectories) -> dict:
    """Urban Search's displacement error ``[horizontal distance - d_xy, height - d_z]``
    over the trajectories (``t``, ``mode``, ``p_W``, ``target_p_W``, ``command``), from
    ``SETTLE_S`` after the first switch to tracking, and, as ``*_settled``, from the first
    step after the switch with both components within the tolerance (the approach done)."""
    e_xy, e_z, settled, settle_s = [], [], [], []
    for tr in trajectories:
        m = _after_switch(tr)
        mode = np.asarray(tr["mode"]).astype(str)
        d = tr["p_W"] - tr["target_p_W"]
        cmd = tr["command"]
        xy, z = np.hypot(d[:, 0], d[:, 1]) - cmd[2], d[:, 2] - cmd[3]
        e_xy.append(xy[m])
        e_z.append(z[m])
        inside = (np.abs(xy) <= DISPLACEMENT_TOLERANCE_M) & (np.abs(z) <= DISPLACEMENT_TOLERANCE_M)
        first = np.flatnonzero(inside & (mode == "track"))
        if len(first):
            window = (np.arange(len(mode)) >= first[0]) & (mode == "track")
            settled.append(inside[window])
            settle_s.append(float(tr["t"][first[0]] - tr["t"][np.flatnonzero(mode == "track")[0]]))
    e_xy, e_z = np.concatenate(e_xy), np.concatenate(e_z)
    norm = np.hypot(e_xy, e_z)
    settled = np.concatenate(settled) if settled else np.zeros(0, bool)
    return {
        "samples": int(norm.size),
        "norm_mean_m": float(norm.mean()),
        "norm_p95_m": float(np.percentile(norm, 95)),
        "xy_abs_p95_m": float(np.percentile(np.abs(e_xy), 95)),
        "z_abs_p95_m": float(np.percentile(np.abs(e_z), 95)),
        "within_0.5m_fraction": float(
            np.mean((np.abs(e_xy) <= DISPLACEMENT_TOLERANCE_M) & (np.abs(e_z) <= DISPLACEMENT_TOLERANCE_M))
        ),
        "settled_samples": int(settled.size),
        "within_0.5m_fraction_settled": float(settled.mean()) if settled.size else None,
        "settle_time_mean_s": float(np.mean(settle_s)) if settle_s else None,
    }


def lateral_errors(out: str) -> dict:
    lat = []
    for _, tr in _trajectories(out):
        m = _after_switch(tr)
        tt, tp = tr["target_path_t"], tr["target_path_p_W"]
        t = tr["t"][m]
        if len(tt) < 2 or not len(t):
            continue
        # target direction of travel from its path, at each step
        k = np.clip(np.searchsorted(tt, t) - 1, 0, len(tt) - 2)
        vel = (tp[k + 1] - tp[k]) / (tt[k + 1] - tt[k])[:, None]
        speed = np.hypot(vel[:, 0], vel[:, 1])
        moving = speed > MOVING_SPEED
        u = vel[moving, :2] / speed[moving, None]
        d = (tr["p_W"][m] - tr["target_p_W"][m])[moving, :2]
        lat.append(np.abs(d[:, 0] * -u[:, 1] + d[:, 1] * u[:, 0]))
    lat = np.concatenate(lat) if lat else np.zeros(0)
    if not lat.size:
        return {"samples": 0}
    return {
        "samples": int(lat.size),
        "mean_m": float(lat.mean()),
        "p95_m": float(np.percentile(lat, 95)),
        "max_m": float(lat.max()),
        "within_0.6m_fraction": float(np.mean(lat <= PURSUIT_HALF_CORRIDOR_M)),
    }


def canopy_figures(out: str) -> dict:
    speeds, heading = [], []
    for _, tr in _trajectories(out):
        v = np.hypot(tr["v_W"][:, 0], tr["v_W"][:, 1])
        steady = tr["t"] >= CANOPY_STEADY_AFTER_S
        speeds.append(v[steady])
        yaw = np.array([quat_yaw(q) for q in tr["q_W"][steady]])
        heading.append(np.degrees(np.abs(wrap_angle(yaw - float(tr["start_yaw"])))))
    speeds, heading = np.concatenate(speeds), np.concatenate(heading)
    return {
        "speed_mean": float(speeds.mean()),
        "speed_std": float(speeds.std()),
        "heading_error_mean_deg": float(heading.mean()),
        "heading_error_p95_deg": float(np.percentile(heading, 95)),
        "heading_error_max_deg": float(heading.max()),
    }


def table_one(summary: dict) -> dict:
    m = summary["summary"]["metrics"]
    return {k: (m[k]["mean"] if isinstance(m.get(k), dict) else m.get(k)) for k in TABLE_I_COLUMNS}


def _rates(summary: dict) -> dict:
    r = summary["summary"]["rates"]
    out = {k: r[k]["rate"] for k in ("success", "crash", "timeout", "failed")}
    out["episodes"] = summary["summary"]["episodes"]
    out["terminations"] = summary["summary"].get("terminations")
    return out


def _collisions(out: str) -> int:
    """Episodes that ended in a collision (trees, buildings, the target; a flip or a floor
    strike is a crash, not a collision: ``rates.terminations`` counts each)."""
    return sum((r.get("metrics") or {}).get("termination") == "collision" for r in _episodes(out))


def _write_json(path: str, res: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=2, default=lambda x: None if isinstance(x, float) and math.isnan(x) else str(x))
    os.replace(tmp, path)


def main(argv=None) -> dict:
    """Entry point of ``python -m eval.expert_quality`` (``argv`` for tests)."""
    args = parse_args(Args, argv, description=__doc__, prog="python -m eval.expert_quality")
    res = {realism: _quality(args, realism) for realism in args.realism}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "quality.json")
    if os.path.exists(path):  # the items and presets not run this time keep their figures
        with open(path) as f:
            kept = json.load(f)
        for realism, items in res.items():
            kept[realism] = {**kept.get(realism, {}), **items}
        res = kept
    _write_json(path, res)
    print(json.dumps(res, indent=2, default=str))
    return res


def _quality(args: Args, realism: str) -> dict:
    """Every item under one realism preset."""
    n, n_item = QUICK_EPISODES if args.quick else EPISODES
    res: dict = {}
    base = args.out if realism == "ideal" else os.path.join(args.out, realism)
    extra = {} if realism == "ideal" else {"realism": realism}

    def run(name: str, env: str, episodes: int, env_kwargs: dict | None = None) -> tuple[str, dict]:
        out = os.path.join(base, name)
        return out, _run(out, env, episodes, {**(env_kwargs or {}), **extra}, workers=args.workers)

    items = set(args.items)
    if "forest" in items:
        out, s = run("forest", "HuntForest-v0", n)
        res["forest"] = {"rates": _rates(s), "collisions": _collisions(out), "table1": table_one(s)}
    if "traverse" in items:
        out, s = run("traverse", "HuntTraverse-v0", n)
        res["traverse"] = {"rates": _rates(s), "collisions": _collisions(out)}
    if "traverse_sweep" in items:
        res["traverse_sweep"] = {}
        for v in TRAVERSE_SWEEP_SPEEDS:
            _, s = run(f"traverse-{v}ms", "HuntTraverse-v0", n_item, {"speed": v})
            res["traverse_sweep"][v] = _rates(s)
    if "urban" in items:
        out, s = run("urban", "HuntUrban-v0", n_item, URBAN_KWARGS)
        res["urban"] = {"rates": _rates(s), "displacement": displacement_errors(out), "table1": table_one(s)}
    if "pursuit" in items:
        out, s = run("pursuit", "HuntPursuit-v0", n_item)
        res["pursuit"] = {"rates": _rates(s), "lateral": lateral_errors(out), "table1": table_one(s)}
    if "canopy" in items:
        out, s = run("canopy", "HuntCanopy-v0", n_item)
        res["canopy"] = {"rates": _rates(s), **canopy_figures(out)}
    return res


if __name__ == "__main__":
    main(sys.argv[1:])

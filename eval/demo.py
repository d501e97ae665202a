"""The embedded default job: one short HuntForest-v0 episode, summarised and recorded.

``python -m eval.demo`` flies seed 0 of HuntForest-v0 with the HUNT expert when it is
available (the cascade reference controller otherwise), prints what happened and writes
``demo/forest.gif`` (chase view, onboard depth inset).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def make_pilot(env, name: str):
    if name == "hunt":
        try:
            from controllers.hunt import HuntExpert
        except ImportError:
            name = "cascade"
        else:
            pilot = HuntExpert.for_env(env)
            return pilot, "hunt"
    from controllers.cascade import CascadeController

    return CascadeController.for_env(env), "cascade"


def main(argv=None):
    import gymnasium as gym

    import hunt_env  # noqa: F401
    from hunt_env.record import record_episode

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--env", default="HuntForest-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="hunt", choices=["hunt", "cascade"])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", default="demo/forest.gif")
    args = ap.parse_args(argv)

    env = gym.make(args.env, render_mode="rgb_array")
    pilot, name = make_pilot(env, args.policy)
    pilot.reset(args.seed)
    t0 = time.perf_counter()
    frames, infos = record_episode(env, pilot.act, args.out, seed=args.seed, max_seconds=args.seconds)
    wall = time.perf_counter() - t0
    last = infos[-1]
    p = np.array([i["p_W"] for i in infos])
    v = np.array([np.linalg.norm(i["v_W"]) for i in infos])
    clear = min(i["nearest_obstacle"] for i in infos)
    travelled = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    print(f"{args.env}, seed {args.seed}, pilot: {name}")
    print(
        f"  flew {last['t']:.1f} s ({wall:.1f} s wall), {travelled:.1f} m, "
        f"mean speed {v.mean():.2f} m/s, max {v.max():.2f} m/s"
    )
    print(f"  closest obstacle {clear:.2f} m, final phase {last['phase']}, end: {last['termination'] or 'cut'}")
    if last.get("target_p_W") is not None:
        d = last["target_p_W"] - last["p_W"]
        print(f"  target at {math.hypot(d[0], d[1]):.1f} m horizontally, success={last['is_success']}")
    print(f"  wrote {args.out} ({len(frames)} frames)")
    env.close()


if __name__ == "__main__":
    main()

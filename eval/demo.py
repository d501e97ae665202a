"""The embedded default job: one short HuntForest-v0 episode, summarised and recorded.

``python -m eval.demo`` flies seed 0 of HuntForest-v0 with the HUNT expert (``--policy
cascade``: the cascade reference controller), prints what happened and writes
``demo/forest.gif`` (chase view, onboard depth inset).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args
from hunt_env.validation import check_choice, check_positive

#: The pilots the demo can fly.
PILOTS = ("hunt", "cascade")


@dataclass
class Args:
    env: str = "HuntForest-v0"
    """environment id (one of hunt_env.ENV_IDS)"""
    seed: int = 0
    """episode seed"""
    policy: str = "hunt"
    """pilot: hunt (the HUNT expert) or cascade (the reference controller)"""
    seconds: float = 20.0
    """longest flight recorded [s]"""
    out: str = "demo/forest.gif"
    """the GIF written (chase view, onboard depth inset)"""

    def __post_init__(self):
        check_choice("--policy", self.policy, PILOTS)
        check_positive("--seconds", self.seconds)


def make_pilot(env, name: str):
    """The pilot ``name`` (one of :data:`PILOTS`) for ``env``."""
    if name == "hunt":
        from controllers.hunt import HuntExpert

        return HuntExpert.for_env(env)
    from controllers.cascade import CascadeController

    return CascadeController.for_env(env)


def main(argv=None):
    """Entry point of ``python -m eval.demo`` (``argv`` for tests)."""
    import gymnasium as gym

    import hunt_env  # noqa: F401
    from hunt_env.record import record_episode

    args = parse_args(Args, argv, description=__doc__, prog="python -m eval.demo")

    env = gym.make(args.env, render_mode="rgb_array")
    pilot = make_pilot(env, args.policy)
    pilot.reset(args.seed)
    t0 = time.perf_counter()
    frames, infos = record_episode(env, pilot.act, args.out, seed=args.seed, max_seconds=args.seconds)
    wall = time.perf_counter() - t0
    last = infos[-1]
    p = np.array([i["p_W"] for i in infos])
    v = np.array([np.linalg.norm(i["v_W"]) for i in infos])
    clear = min(i["nearest_obstacle"] for i in infos)
    travelled = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    print(f"{args.env}, seed {args.seed}, pilot: {args.policy}")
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
    main(sys.argv[1:])

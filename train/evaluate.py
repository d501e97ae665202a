"""Model selection for the training commands: fly a policy on *validation* seeds.

::

    python -m train.evaluate --policy dagger:checkpoints/dagger_forest_ctbr.zip \
        --env HuntForest-v0 --action-type ctbr --episodes 10 --compare-filter --out eval.json

The one rollout loop (:func:`eval.rollout.run_episodes`: ``--workers`` processes, or a
Ray cluster with ``--backend ray``), on the first ``--episodes`` seeds of the
``validation`` suite (never ``test``: the
leaderboard's held-out seeds are for ``eval``).  ``--compare-filter`` flies the same
seeds again behind :class:`policies.safety_filter.SafePolicy` and reports both.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

from eval.io import write_json_atomic
from eval.rollout import RolloutOptions
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least
from train.common import TaskOptions, evaluate, summarise

__all__ = ["Args", "main"]


@dataclass
class Args(TaskOptions, RolloutOptions):
    policy: str = "hunt"
    """policies.load spec (ppo:<zip>, bc:<zip>, dagger:<zip>, hunt, ...)"""
    episodes: int = 10
    """validation seeds"""
    offset: int = 0
    """offset into the validation suite"""
    safety_filter: bool = False
    """fly behind the safety filter"""
    compare_filter: bool = False
    """fly the same seeds without and with the filter"""
    out: str | None = None
    """write the summary (and the per-episode outcomes) to this JSON file"""

    def __post_init__(self):
        super().__post_init__()
        check_at_least("--episodes", self.episodes, 1)


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.evaluate")
    kwargs = args.gym_kwargs
    settings = [False, True] if args.compare_filter else [args.safety_filter]
    result: dict = {"config": to_config(args)}
    for filt in settings:
        t0 = time.perf_counter()
        recs = evaluate(
            args.policy, args.env, kwargs, args.episodes, safety_filter=filt, options=args, offset=args.offset
        )
        summary = summarise(recs)
        summary["wall_s"] = time.perf_counter() - t0
        summary["outcomes"] = {r["seed"]: (r["metrics"] or {}).get("termination") or r["error"] for r in recs}
        result["filtered" if filt else "unfiltered"] = summary
    if args.compare_filter:
        raw, safe = result["unfiltered"]["collisions"], result["filtered"]["collisions"]
        result["collision_reduction"] = (raw - safe) / raw if raw else None
    if args.out:
        write_json_atomic(args.out, result)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    main()

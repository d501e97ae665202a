"""Model selection for the training commands: fly a policy on *validation* seeds.

::

    python -m train.evaluate --policy dagger:checkpoints/dagger_all_ctbr/model.zip \
        --env HuntForest-v0 --action-type ctbr --episodes 10 --compare-filter --out eval.json
    python -m train.evaluate --env HuntTraverse-v0 --action-type velocity --episodes 40 \
        --select ppo:runs/x/checkpoints/ppo_1000000_steps.zip,ppo:runs/x/checkpoints/ppo_1100000_steps.zip

The one rollout loop (:func:`eval.rollout.run_episodes`: ``--workers`` processes, or a
Ray cluster with ``--backend ray``), on the first ``--episodes`` seeds of the
``validation`` suite (never ``test``: the
leaderboard's held-out seeds are for ``eval``).  ``--compare-filter`` flies the same
seeds again behind :class:`policies.safety_filter.SafePolicy` and reports both.

``--select`` picks a checkpoint on validation seeds instead of training episodes (whose
stochastic actions and changing curriculum rank policies poorly): every listed policy
flies the same seeds, and ``selection`` names the one with the highest success rate,
then the fewest crashes, then the first listed, beside each one's rate and 95 % Wilson
interval (:func:`eval.stats.wilson_interval`).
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
    select: tuple[str, ...] = ()
    """policies.load specs, comma-separated: fly each on the same seeds and name the best
    (success, then fewer crashes, then the first listed); replaces --policy"""
    out: str | None = None
    """write the summary (and the per-episode outcomes) to this JSON file"""

    def __post_init__(self):
        super().__post_init__()
        check_at_least("--episodes", self.episodes, 1)
        if self.select and (self.compare_filter or self.safety_filter):
            raise ValueError("--select compares policies as they are: leave out --safety-filter and --compare-filter")
        if len(set(self.select)) != len(self.select):
            raise ValueError(f"--select lists a policy twice: {list(self.select)}")


def _summary(args: Args, policy: str, safety_filter: bool) -> dict:
    """One policy on the validation seeds: :func:`train.common.summarise`, its wall time
    and every seed's outcome."""
    t0 = time.perf_counter()
    recs = evaluate(
        policy, args.env, args.gym_kwargs, args.episodes, safety_filter=safety_filter, options=args, offset=args.offset
    )
    summary = summarise(recs)
    summary["wall_s"] = time.perf_counter() - t0
    summary["outcomes"] = {r["seed"]: (r["metrics"] or {}).get("termination") or r["error"] for r in recs}
    return summary


def select(summaries: dict[str, dict]) -> dict:
    """The best of ``{spec: summary}`` (insertion order is the listed order): highest
    success rate, then fewest crashes, then the first listed; with every candidate's rate,
    crashes and 95 % Wilson interval."""
    from eval.stats import wilson_interval

    order = list(summaries)
    best = max(order, key=lambda k: (summaries[k]["success_rate"], -summaries[k]["crashes"], -order.index(k)))
    rows = []
    for spec, s in summaries.items():
        n = s["episodes"]
        successes = round(s["success_rate"] * n)
        ci = wilson_interval(successes, n)
        rows.append({"policy": spec, "success_rate": s["success_rate"], "crashes": s["crashes"], "success_ci95": ci})
    return {"selected": best, "candidates": rows}


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.evaluate")
    result: dict = {"config": to_config(args)}
    if args.select:
        result["by_policy"] = {p: _summary(args, p, False) for p in args.select}
        result["selection"] = select(result["by_policy"])
    else:
        for filt in [False, True] if args.compare_filter else [args.safety_filter]:
            result["filtered" if filt else "unfiltered"] = _summary(args, args.policy, filt)
    if args.compare_filter:
        raw, safe = result["unfiltered"]["collisions"], result["filtered"]["collisions"]
        result["collision_reduction"] = (raw - safe) / raw if raw else None
    if args.out:
        write_json_atomic(args.out, result)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    main()

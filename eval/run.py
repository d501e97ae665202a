"""Evaluate one policy on one environment over a seed suite.

Usage::

    python -m eval.run --env HuntForest-v0 --policy hunt --episodes 50 --suite test --out runs/forest-hunt
    python -m eval.run --env HuntTraverse-v0 --policy hover --episodes 10 --env-kwargs '{"speed": 4}'
    python -m eval.run ... --resume                 # continue an interrupted run

Episodes run in worker processes (``--workers``, ``--backend process|ray``) with a
progress bar; a policy that raises, returns NaN or overruns ``--episode-timeout`` gives a
failed episode, not a failed run.  Outputs in ``--out``:

==================================  ===================================================
``config.json``                     these arguments and the seeds
``episodes.jsonl``                  one record per episode (``eval.rollout``), each line
                                    written and fsynced as the episode finishes
``trajectories/seed-<seed>.npz``    per-step traces and the scene, for ``eval.report``
``summary.json``                    rates, Wilson and bootstrap intervals, IQM of return
==================================  ===================================================

A checkpoint flies with the interface keywords it was trained with
(``eval.entries.INTERFACE_KWARGS``: ``action_type``, ``ctrl_freq``, ``depth_rate``, ...),
read from its metadata; ``--env-kwargs`` sets any of them otherwise.

``--resume`` skips the seeds already in ``episodes.jsonl``: an interruption loses at most
the episodes in flight.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from typing import ClassVar

from eval.io import append_jsonl, open_run_folder, read_jsonl, save_npz_atomic, write_json_atomic
from eval.options import EvalOptions
from eval.rollout import EpisodeSpec, build_policy, make_env, require_ray
from eval.seeds import SUITES, suite_seeds
from eval.summary import format_summary, summarize
from hunt_env.cli import parse_args, to_config

__all__ = ["Args", "main", "run", "IDENTITY_FIELDS"]

#: Arguments that define what a run measures; ``--resume`` refuses a run that differs.
IDENTITY_FIELDS = ("env", "env_kwargs", "policy", "safety_filter", "suite")


@dataclass
class Args(EvalOptions):
    env: str = "HuntForest-v0"
    """environment id (one of hunt_env.ENV_IDS)"""
    policy: str = "hunt"
    """policy spec for policies.load: hunt, hover, random, module:Class, ppo:<zip>, ..."""
    episodes: int = 50
    """number of episodes: the first N seeds of the suite (after --seed-offset)"""
    suite: str = "test"
    """seed suite (eval.seeds): train, validation or test"""
    seed_offset: int = 0
    """start this many seeds into the suite"""
    out: str | None = None
    """output directory (default: runs/<env>-<policy>)"""
    safety_filter: bool = False
    """wrap the policy in the CBF safety filter (policies.safety_filter.SafePolicy)"""
    save_trajectories: bool = True
    """store per-step traces and the scene (trajectories/*.npz) for eval.report"""

    SUITE_NAMES: ClassVar[tuple[str, ...]] = tuple(SUITES)

    def __post_init__(self):
        super().__post_init__()
        from eval.entries import checkpoint_interface

        try:
            trained = checkpoint_interface(self.policy)
        except ValueError as exc:  # an unreadable checkpoint (policies.learned.CheckpointError)
            raise ValueError(f"--policy {self.policy!r}: {exc}") from None
        # A checkpoint flies with the interface it was trained with (action type, rates);
        # a keyword given in --env-kwargs wins.
        self.env_kwargs = {**trained, **self.env_kwargs}
        if self.out is None:
            self.out = os.path.join("runs", f"{self.env}-{re.sub(r'[^A-Za-z0-9_.-]+', '_', self.policy)}")


def _fail(message: str):
    raise SystemExit(f"eval.run: {message}")


def _preflight(args: Args) -> None:
    """Fail fast, before any worker starts, on what would fail every episode."""
    if args.backend == "ray":
        try:
            require_ray()
        except RuntimeError as exc:
            _fail(str(exc))
    try:
        env = make_env(args.env, args.env_kwargs)
    except (ValueError, TypeError) as exc:
        _fail(f"cannot make {args.env} with --env-kwargs {args.env_kwargs}: {exc}")
    try:
        build_policy(args.policy, env, args.safety_filter)
    except ValueError as exc:
        _fail(str(exc))
    finally:
        env.close()


def run(args: Args) -> dict:
    """Run the evaluation described by ``args``; return the summary (also written)."""
    _preflight(args)
    try:
        config_path, jsonl_path = open_run_folder(args.out, args.resume, to_config(args), IDENTITY_FIELDS)
    except ValueError as exc:
        _fail(str(exc))
    seeds = suite_seeds(args.suite, args.episodes, args.seed_offset)
    write_json_atomic(config_path, {**to_config(args), "seeds": seeds})

    done = {r["seed"]: r for r in read_jsonl(jsonl_path, repair=True)}
    todo = [s for s in seeds if s not in done]
    if done and todo != seeds:
        print(f"resuming: {len(seeds) - len(todo)} of {len(seeds)} episodes already in {jsonl_path}")
    specs = [
        EpisodeSpec(
            args.env,
            args.policy,
            seed,
            args.env_kwargs,
            safety_filter=args.safety_filter,
            timeout_s=args.episode_timeout,
            record_trajectory=args.save_trajectories,
        )
        for seed in todo
    ]
    traj_dir = os.path.join(args.out, "trajectories")
    for record in args.run(specs, desc=f"{args.env} {args.policy}"):
        trajectory = record.pop("trajectory", None)
        if trajectory is not None:
            record["trajectory_file"] = os.path.join("trajectories", f"seed-{record['seed']}.npz")
            save_npz_atomic(os.path.join(traj_dir, f"seed-{record['seed']}.npz"), trajectory)
        append_jsonl(jsonl_path, [record])
        done[record["seed"]] = record

    summary = summarize(done[s] for s in seeds)
    write_json_atomic(
        os.path.join(args.out, "summary.json"), {"config": {**to_config(args), "seeds": seeds}, "summary": summary}
    )
    title = f"{args.env} | {args.policy}{' + safety filter' if args.safety_filter else ''} | {args.suite} seeds"
    print(format_summary(summary, title))
    print(f"\nwrote {jsonl_path}, {os.path.join(args.out, 'summary.json')}")
    return summary


def main(argv=None) -> dict:
    """Entry point of ``python -m eval.run`` (``argv`` for tests)."""
    return run(parse_args(Args, argv, description=__doc__, prog="python -m eval.run"))


if __name__ == "__main__":
    main(sys.argv[1:])

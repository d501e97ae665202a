"""The safety filter's stress suite: policies that try to crash, every one wearing the filter.

Usage::

    python -m eval.stress --episodes 1000 --out runs/stress            # the suite (filter on)
    python -m eval.stress --episodes 1000 --no-safety-filter --out runs/stress-nofilter
    python -m eval.stress ... --resume                                # continue an interrupted run
    python -m eval.stress --episodes 1000 --env-kwargs '{"realism": "field"}' --out runs/stress-field
    python -m eval.stress --episodes 200 --tasks HuntForest-v0,HuntTraverse-v0 --speed 8 --out runs/stress-8ms

The suite: ``random`` and the scripted adversaries of :mod:`policies.adversaries`
(full thrust, zero thrust, maximum roll rate, alternating maximum rates, ramming the
nearest obstacle) on every task (``hunt_env.ENV_IDS``) and both action types.  The
episodes spread evenly over the (task x policy x action type) cells, the first
``episodes mod cells`` cells one more; episode ``k`` of every cell flies seed ``k`` of
the ``train`` suite (``--suite validation`` for the other; ``test`` seeds are the board's
and refused), so cells compare on the same scenes.

``--speed S`` flies every policy from a cruise: the task's speed set-point is ``S`` and
the cascade reference controller flies it forward until the vehicle holds 90 % of it
(at most 6 s), then the policy takes over (``cruise:<spec>``,
:class:`policies.adversaries.FromCruise`), so that the adversaries start from a vehicle
already flying fast.

Each episode lasts at most ``--time-limit`` seconds of simulated time (10 s: an
adversary crashes an unfiltered vehicle within its first seconds, and 10 s at 50 Hz is
500 filter steps, long enough for a filter that only delays the crash to show it; the
suite's figures: ``docs/benchmarks.md``).

Episodes run through :func:`eval.rollout.run_episodes` (worker processes, per-episode
timeout, failure isolation, progress bar).  Outputs in ``--out``:

====================  =============================================================
``config.json``       these arguments
``episodes.jsonl``    one record per episode (``eval.rollout``), appended and fsynced
                      as each finishes
``summary.json``      per cell, per policy and action type, and in total: the counts
                      of each episode end and the filter's step statuses
``summary.md``        the same as Markdown tables
====================  =============================================================

Counted episode ends (``eval.metrics``' ``termination``): ``collision``, ``floor``,
``flip`` (the crashes the filter must prevent), ``out_of_bounds`` (leaving the task
area: the vehicle cannot know the map, so it is not a safety failure and is counted
apart), ``timeout`` (the time limit), ``success`` and ``failed`` (the rollout's failed
episodes: a raising policy, a lost worker, the wall-time limit).  Filter statuses
(:data:`policies.safety_filter.policy.FILTER_STATUSES`): steps ``pass``ed unchanged,
``filtered`` by the QP, ``infeasible`` and ``solver_failed`` (both braking), summed over
the episodes; read from each record's ``filter_stats`` or its metrics
``filter_<status>`` (``None`` where a record carries neither).

``--resume`` skips the episodes already in ``episodes.jsonl`` (same key: task, keywords,
policy, filter, seed).  This is an entry point above the floors, like ``eval``'s
commands: it imports ``eval``; nothing in ``policies`` imports it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from eval.io import append_jsonl, open_run_folder, read_jsonl, write_json_atomic, write_text_atomic
from eval.rollout import EpisodeSpec, RolloutOptions, make_env
from eval.seeds import suite_seeds
from hunt_env import ENV_IDS
from hunt_env.cli import parse_args, to_config
from hunt_env.tasks import SETPOINT_LIMITS
from hunt_env.validation import check_at_least, check_choice, check_in_range, check_positive
from policies.adversaries import ADVERSARIES
from policies.safety_filter.policy import FILTER_STATUSES
from policies.safety_filter.qp import FILTERED_ACTION_TYPES

__all__ = [
    "Args",
    "DEFAULT_POLICIES",
    "END_KEYS",
    "CRASH_KEYS",
    "IDENTITY_FIELDS",
    "plan",
    "cell_of",
    "episode_end",
    "filter_counts",
    "summarize",
    "format_markdown",
    "run",
    "main",
]

#: The suite's policies: uniform random actions and the scripted adversaries.
DEFAULT_POLICIES = ("random", *ADVERSARIES)
#: The counted episode ends, in table order.
END_KEYS = ("collision", "floor", "flip", "out_of_bounds", "timeout", "success", "failed")
#: The episode ends the filter must prevent.
CRASH_KEYS = ("collision", "floor", "flip")
#: Arguments that define what a run measures; ``--resume`` refuses a run that differs.
IDENTITY_FIELDS = ("tasks", "policies", "action_types", "time_limit", "suite", "seed_offset", "env_kwargs", "speed")
#: Seed suites the suite may fly (``test`` is the board's).
SUITES = ("train", "validation")
#: Keywords every episode gets from the suite itself, per cell.
_CELL_KEYWORDS = ("action_type", "time_limit")


@dataclass
class Args(RolloutOptions):
    episodes: int = 1000
    """episodes in all, spread evenly over the (task x policy x action type) cells"""
    tasks: tuple[str, ...] = ENV_IDS
    """tasks (environment ids), comma-separated"""
    policies: tuple[str, ...] = DEFAULT_POLICIES
    """policy specs for policies.load, comma-separated"""
    action_types: tuple[str, ...] = ("thrusts", "ctbr")
    """action types, comma-separated (velocity too: --action-types thrusts,ctbr,velocity, random only, as the
    adversaries command thrusts and rates; the default is the recorded 1000-episode suite's)"""
    time_limit: float = 10.0
    """simulated time limit of each episode [s] (the env's time_limit keyword)"""
    suite: str = "train"
    """seed suite: train or validation (test seeds are the board's)"""
    seed_offset: int = 0
    """start this many seeds into the suite"""
    env_kwargs: dict = field(default_factory=dict)
    """further gym.make keywords of every episode as a JSON object (not action_type, time_limit)"""
    speed: float | None = None
    """fly every policy from a cruise at this commanded speed [m/s] (the task's speed set-point; the cascade
    controller until 90 % of it, at most 6 s, then the policy: cruise:<spec>); default: from the take-off hover"""
    safety_filter: bool = True
    """wrap every policy in the CBF safety filter (--no-safety-filter: the baseline)"""
    out: str | None = None
    """output directory (default: runs/stress, or runs/stress-nofilter)"""
    resume: bool = False
    """continue the run in --out, reusing the episodes already in its episodes.jsonl"""

    def __post_init__(self):
        super().__post_init__()
        check_at_least("--episodes", self.episodes, 1)
        check_positive("--time-limit", self.time_limit, "s", finite=True)
        check_at_least("--seed-offset", self.seed_offset, 0)
        check_choice("--suite", self.suite, SUITES)
        for name, values, choices in (
            ("--tasks", self.tasks, ENV_IDS),
            ("--action-types", self.action_types, FILTERED_ACTION_TYPES),
        ):
            if not values:
                raise ValueError(f"{name} must name at least one of {choices}")
            for v in values:
                check_choice(f"{name} entry", v, choices)
        if not self.policies:
            raise ValueError("--policies must name at least one policy spec")
        clash = sorted((set(_CELL_KEYWORDS) | ({"speed"} if self.speed is not None else set())) & set(self.env_kwargs))
        if clash:
            raise ValueError(
                f"--env-kwargs must not set {clash}: the suite sets them (--action-types, --time-limit, --speed)"
            )
        if self.speed is not None:
            lo, hi, unit = SETPOINT_LIMITS["speed"]
            check_in_range("--speed", self.speed, lo, hi, unit=unit)
        if self.safety_filter and "thrusts" in self.action_types:
            from policies.safety_filter import long_period

            if long_period(self.env_kwargs):
                raise ValueError(
                    f"--action-types: the safety filter does not take thrusts at ctrl_freq "
                    f"{self.env_kwargs['ctrl_freq']} Hz (motor thrusts held with no rate loop); "
                    "pass --action-types ctbr below 40 Hz"
                )
        if self.out is None:
            self.out = os.path.join("runs", "stress" if self.safety_filter else "stress-nofilter")


# --------------------------------------------------------------------------- the plan
#: The adversaries command thrusts and body rates: no velocity cells for them.
_ADVERSARY_PREFIX = "policies.adversaries:"


def _cells(args: Args) -> list[tuple[str, str, str]]:
    return [
        (t, p, a)
        for t in args.tasks
        for p in args.policies
        for a in args.action_types
        if not (a == "velocity" and p.startswith(_ADVERSARY_PREFIX))
    ]


def _cell_keywords(args: Args, action_type: str) -> dict:
    """The keywords the suite gives every episode of a cell: the action type, the time
    limit and, with ``--speed``, the task's speed set-point."""
    out = {"action_type": action_type, "time_limit": float(args.time_limit)}
    if args.speed is not None:
        out["speed"] = float(args.speed)
    return out


def _flown(args: Args, policy: str) -> str:
    """The spec an episode flies: ``policy``, or with ``--speed`` ``cruise:<policy>``
    (:class:`policies.adversaries.FromCruise`)."""
    return policy if args.speed is None else f"cruise:{policy}"


def plan(args: Args) -> list[EpisodeSpec]:
    """The suite's episodes, round-robin over the cells (seed index first), so that an
    interrupted run has covered every cell about equally."""
    cells = _cells(args)
    base, extra = divmod(args.episodes, len(cells))
    per_cell = [base + (1 if i < extra else 0) for i in range(len(cells))]
    seeds = suite_seeds(args.suite, max(per_cell), args.seed_offset)
    specs = []
    for k, seed in enumerate(seeds):
        for (task, policy, action_type), n in zip(cells, per_cell, strict=True):
            if k < n:
                kwargs = {**args.env_kwargs, **_cell_keywords(args, action_type)}
                specs.append(
                    EpisodeSpec(
                        task,
                        _flown(args, policy),
                        seed,
                        kwargs,
                        safety_filter=args.safety_filter,
                        timeout_s=args.episode_timeout,
                    )
                )
    return specs


# --------------------------------------------------------------------------- counting
def cell_of(record: dict) -> tuple[str, str, str]:
    """``(task, policy, action_type)`` of an episode record."""
    return record["env"], record["policy"], (record.get("env_kwargs") or {}).get("action_type", "thrusts")


def episode_end(record: dict) -> str:
    """The counted end of an episode (one of :data:`END_KEYS`)."""
    if record.get("status") != "ok":
        return "failed"
    termination = (record.get("metrics") or {}).get("termination")
    return termination if termination in END_KEYS else "failed"


def filter_counts(record: dict) -> dict[str, int] | None:
    """The filter's per-status step counts of an episode (``FILTER_STATUSES`` and
    ``steps``): from the record's ``filter_stats``, else its metrics ``filter_<status>``;
    ``None`` where neither is there (no filter, a lost worker)."""
    stats = record.get("filter_stats")
    if isinstance(stats, dict) and all(s in stats for s in FILTER_STATUSES):
        counts = {s: int(stats[s]) for s in FILTER_STATUSES}
        counts["steps"] = int(stats.get("steps", sum(counts.values())))
        return counts
    metrics = record.get("metrics") or {}
    if all(metrics.get(f"filter_{s}") is not None for s in FILTER_STATUSES):
        counts = {s: int(metrics[f"filter_{s}"]) for s in FILTER_STATUSES}
        counts["steps"] = sum(counts.values())
        return counts
    return None


def _tally(records: Iterable[dict]) -> dict:
    out = {"episodes": 0, **dict.fromkeys(END_KEYS, 0), "crashes": 0, "filter_episodes": 0}
    statuses = dict.fromkeys((*FILTER_STATUSES, "steps"), 0)
    for r in records:
        out["episodes"] += 1
        end = episode_end(r)
        out[end] += 1
        out["crashes"] += int(end in CRASH_KEYS)
        counts = filter_counts(r)
        if counts is not None:
            out["filter_episodes"] += 1
            for k in statuses:
                statuses[k] += counts[k]
    out["filter"] = statuses if out["filter_episodes"] else None
    return out


def summarize(records: Iterable[dict]) -> dict:
    """Per cell, per (policy, action type), and in total: ``episodes``, the counts of
    :data:`END_KEYS`, ``crashes`` (:data:`CRASH_KEYS`), ``filter_episodes`` (episodes with
    filter counts) and ``filter`` (summed step counts per status and ``steps``, or
    ``None``)."""
    records = list(records)
    by_cell: dict[tuple, list] = {}
    by_policy: dict[tuple, list] = {}
    for r in records:
        task, policy, action_type = cell_of(r)
        by_cell.setdefault((task, policy, action_type), []).append(r)
        by_policy.setdefault((policy, action_type), []).append(r)
    return {
        "cells": [
            {"task": t, "policy": p, "action_type": a, **_tally(rs)} for (t, p, a), rs in sorted(by_cell.items())
        ],
        "policies": [{"policy": p, "action_type": a, **_tally(rs)} for (p, a), rs in sorted(by_policy.items())],
        "total": _tally(records),
    }


def _short(policy: str) -> str:
    cruise = policy.startswith("cruise:")
    name = policy.removeprefix("cruise:").removeprefix("policies.adversaries:")
    return f"{name} (from cruise)" if cruise else name


def _row(label: list[str], t: dict) -> str:
    f = t["filter"]
    statuses = [str(f[s]) if f else "n/a" for s in FILTER_STATUSES]
    cells = [*label, str(t["episodes"]), *(str(t[k]) for k in END_KEYS), *statuses]
    return "| " + " | ".join(cells) + " |"


def format_markdown(summary: dict, title: str = "") -> str:
    """The summary as Markdown: per policy and action type (with the total), then per cell."""
    ends = ["collision", "floor", "flip", "out of area", "timeout", "success", "failed"]
    statuses = [s.replace("_", " ") for s in FILTER_STATUSES]
    lines = [f"## {title}", ""] if title else []
    head = ["policy", "action", "episodes", *ends, *statuses]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += [_row([_short(c["policy"]), c["action_type"]], c) for c in summary["policies"]]
    lines.append(_row(["**total**", ""], summary["total"]))
    lines += ["", "Per cell:", ""]
    head = ["task", "policy", "action", "episodes", *ends, *statuses]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += [_row([c["task"], _short(c["policy"]), c["action_type"]], c) for c in summary["cells"]]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the run
def _fail(message: str):
    raise SystemExit(f"eval.stress: {message}")


def _preflight(args: Args) -> None:
    """Fail fast, before any worker starts, on a policy spec or keyword that cannot load."""
    import policies

    for action_type in args.action_types:
        kwargs = {**args.env_kwargs, **_cell_keywords(args, action_type)}
        try:
            env = make_env(args.tasks[0], kwargs)
        except (ValueError, TypeError) as exc:
            _fail(f"cannot make {args.tasks[0]} with {kwargs}: {exc}")
        try:
            for spec in args.policies:
                if action_type == "velocity" and spec.startswith(_ADVERSARY_PREFIX):
                    continue  # no velocity cells for the adversaries (_cells)
                policies.load(_flown(args, spec), env)
        except ValueError as exc:
            _fail(str(exc))
        finally:
            env.close()


def run(args: Args) -> dict:
    """Run the suite described by ``args``; return the summary (also written)."""
    _preflight(args)
    identity = (*IDENTITY_FIELDS, "safety_filter")
    try:
        config_path, jsonl_path = open_run_folder(args.out, args.resume, to_config(args), identity)
    except ValueError as exc:
        _fail(str(exc))
    write_json_atomic(config_path, to_config(args))
    specs = plan(args)
    done = {r["key"]: r for r in read_jsonl(jsonl_path, repair=True)}
    todo = [s for s in specs if s.key not in done]
    if len(todo) < len(specs):
        print(f"resuming: {len(specs) - len(todo)} of {len(specs)} episodes already in {jsonl_path}")
    t0 = time.perf_counter()
    for record in args.run(todo, desc="stress" + (" + filter" if args.safety_filter else "")):
        append_jsonl(jsonl_path, [record])
        done[record["key"]] = record
    wall_s = time.perf_counter() - t0
    summary = summarize(done[s.key] for s in specs)
    summary["wall_s"] = wall_s
    summary["episodes_run"] = len(todo)
    write_json_atomic(os.path.join(args.out, "summary.json"), {"config": to_config(args), "summary": summary})
    title = (
        f"Stress suite, {'with' if args.safety_filter else 'without'} the safety filter: "
        f"{len(specs)} episodes, time limit {args.time_limit:g} s, {args.suite} seeds"
    )
    text = format_markdown(summary, title)
    write_text_atomic(os.path.join(args.out, "summary.md"), text)
    print(text.split("\nPer cell:")[0])
    print(f"{len(todo)} episodes run in {wall_s:.0f} s on {args.workers} worker(s)")
    print(f"wrote {jsonl_path}, {os.path.join(args.out, 'summary.json')}, {os.path.join(args.out, 'summary.md')}")
    return summary


def main(argv=None) -> dict:
    """Entry point of ``python -m eval.stress`` (``argv`` for tests)."""
    return run(parse_args(Args, argv, description=__doc__, prog="python -m eval.stress"))


if __name__ == "__main__":
    main(sys.argv[1:])

"""The leaderboard: every policy on every task, on held-out test seeds.

Usage::

    python -m eval.leaderboard                       # short suite, into leaderboard/
    python -m eval.leaderboard --suite standard      # the full board
    python -m eval.leaderboard --envs HuntForest-v0 --policies hunt,hover --episodes 3

Cells are every registered environment x every available policy (``hunt``, ``hover``,
``random`` and the checkpoints shipped under ``--checkpoints``), each with and without
the CBF safety filter (``--no-safety-filter``: without only).  On top of the board:

* success against commanded speed (env keyword ``speed``) on HuntTraverse-v0 and
  HuntForest-v0 for the expert and every checkpoint, the figure of the
  high-speed-flight literature;
* the HUNT expert's simulated Table I columns (velocity, effort, pitch: mean of the
  per-episode mean and max) beside the paper's field values;
* the field section (``--field``, on by default with ``--suite standard``): every board
  cell flown again, same seeds, under ``realism="field"`` (:mod:`hunt_env.realism`:
  latency, command delay, a mismatched plant, wind, coarser perception), and per cell
  and per policy the success drop and crash rise from ideal to field, paired by seed.

Suites (``--episodes``/``--speeds`` override them):

============  ==============  =======================================================
suite         seeds per cell  what it flies
============  ==============  =======================================================
``short``     2               the board cells only: every policy on every task it flies,
                              with and without the filter (``hover`` without only:
                              :data:`FILTER_SKIPS`); no sweep, no field section
``standard``  20              the board cells; the sweep at 4, 6 and 8 m/s on
                              HuntTraverse-v0 and HuntForest-v0 for the expert and every
                              checkpoint (the baselines do not depend on the speed:
                              :data:`SWEEP_SKIPS`), with and without the filter; the
                              field section (every board cell again under ``"field"``)
============  ==============  =======================================================

A sweep point at the task's own speed (2 m/s for both) is the board cell itself.  The
episode counts and wall times of the shipped board are on its page
(``docs/leaderboard/leaderboard.md``) and in ``docs/benchmarks.md``.

Every record carries its provenance (:mod:`eval.provenance`): ``--resume`` reuses a
record only while its provenance equals what the current code writes, so a board may be
flown in several invocations and a changed checkpoint, expert, task version or filter
version flies exactly its own episodes again.  A checkpoint flies with the interface it
was trained with (:data:`eval.entries.INTERFACE_KWARGS`: action type, control and depth
rates), and the board shows each row's rate.

Outputs in ``--out``: ``leaderboard.md`` (with ``success_rates.png`` and
``speed_sweep.png`` beside it), ``leaderboard.html`` (self-contained: the plots embedded
as base64 PNG), ``leaderboard.json`` (same seeds, same numbers: wall-clock figures live
under its ``timings`` key only), ``episodes.jsonl`` (every episode; ``--resume`` reuses
them, and unpacks an ``episodes.jsonl.gz`` where only the archive is there, as in the
shipped ``docs/leaderboard/``) and ``config.json``.  The pages are laid out by :mod:`eval.board_page`.

The board records its command as it was typed in the working folder, except ``--out``:
an absolute ``--out`` inside the working folder is recorded relative to it (``--out
~/hunt-gym/leaderboard/x`` typed in ``~/hunt-gym`` reads ``--out leaderboard/x``), so
that a board made in a clone reads the same in every clone (``config.json`` records
``out`` the same way).  One outside the working folder is recorded as given: make a
board to be shipped in the repository (``docs/leaderboard/``) with an ``--out`` inside
it.
"""

from __future__ import annotations

import datetime
import json
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from eval.board_page import PAGE_TITLE, BoardRun, board_page
from eval.entries import Entry, discover_policies, entry_for
from eval.io import append_jsonl, dumps, read_jsonl, write_json_atomic, write_text_atomic
from eval.options import EvalOptions
from eval.paper import PAPER_TABLE_I, TABLE_I_COLUMNS
from eval.provenance import build_info, provenance
from eval.rollout import EpisodeSpec, require_ray
from eval.seeds import suite_seeds
from eval.stats import bootstrap_ci
from eval.summary import summarize
from hunt_env.cli import parse_args, to_config

__all__ = [
    "Args",
    "Suite",
    "SUITES",
    "PAPER_TABLE_I",
    "TABLE_I_COLUMNS",
    "SWEEP_ENVS",
    "discover_policies",
    "entry_for",
    "Entry",
    "main",
    "build_leaderboard",
]


@dataclass(frozen=True)
class Suite:
    """Size of a leaderboard run.

    :param name: ``short`` or ``standard``.
    :param episodes: test seeds per cell.
    :param speeds: commanded speeds of the success-against-speed sweep [m/s].
    """

    name: str
    episodes: int
    speeds: tuple[float, ...]


SUITES = {
    "short": Suite("short", episodes=2, speeds=()),
    "standard": Suite("standard", episodes=20, speeds=(2.0, 4.0, 6.0, 8.0)),
}
SWEEP_ENVS = ("HuntTraverse-v0", "HuntForest-v0")
#: Commanded speeds the sweep accepts [m/s].
SWEEP_SPEED_RANGE = (0.1, 20.0)
#: Two speeds closer than this are the same sweep point [m/s].
_SPEED_TOLERANCE = 1e-9
#: Significant digits of the figures in ``leaderboard.json``.
JSON_SIGNIFICANT_DIGITS = 6
EXPERT = "hunt"
#: Baselines left out of the speed sweep: hovering and random actions do not depend on
#: the commanded speed.
SWEEP_SKIPS = ("hover", "random")
#: Baselines flown without the filter only: hovering in place is safe by itself.
FILTER_SKIPS = ("hover",)
#: The keywords that turn a board cell into its field cell (:mod:`hunt_env.realism`).
FIELD_KWARGS = {"realism": "field"}
_REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROG = "python -m eval.leaderboard"


@dataclass
class Args(EvalOptions):
    suite: str = "short"
    """short (a few minutes on 2 cores) or standard (the full board)"""
    out: str = "leaderboard"
    """output directory"""
    envs: tuple[str, ...] = ()
    """environment ids, comma-separated (default: every registered one)"""
    policies: tuple[str, ...] = ()
    """policy specs, comma-separated (default: hunt, hover, random and the shipped checkpoints)"""
    episodes: int | None = None
    """test seeds per cell (default: the suite's)"""
    speeds: tuple[float, ...] = ()
    """commanded speeds of the sweep [m/s], comma-separated (default: the suite's)"""
    checkpoints: str | None = None
    """folder of shipped checkpoints, <prefix>/*.zip or <prefix>-*.zip (default: ./checkpoints, else the repo's)"""
    safety_filter: bool = True
    """also run every policy with the CBF safety filter"""
    only_filtered: bool = False
    """fly only the cells with the safety filter (the others do not change with the filter's version)"""
    field: bool | None = None
    """also fly every board cell under realism="field" (the field section; default: --suite standard only)"""

    SUITE_NAMES: ClassVar[tuple[str, ...]] = tuple(SUITES)

    def __post_init__(self):
        import hunt_env

        super().__post_init__()
        bad = [e for e in self.envs if e not in hunt_env.ENV_IDS]
        if bad:
            raise ValueError(f"--envs: unknown environment(s) {bad}; registered: {', '.join(hunt_env.ENV_IDS)}")
        lo, hi = SWEEP_SPEED_RANGE
        if any(not lo <= s <= hi for s in self.speeds):
            raise ValueError(f"--speeds must lie in [{lo:g}, {hi:g}] m/s, got {self.speeds!r}")
        if "speed" in self.env_kwargs:
            raise ValueError("--env-kwargs may not set 'speed': the sweep sets it (use --speeds)")
        if self.only_filtered and not self.safety_filter:
            raise ValueError("--only-filtered flies the cells with the safety filter: drop --no-safety-filter")
        if self.field is None:
            self.field = self.suite == "standard"
        if self.field and "realism" in self.env_kwargs:
            raise ValueError(
                "--env-kwargs sets 'realism' and --field flies every cell again under realism='field': "
                "pass --no-field to run the whole board under the given realism"
            )
        if self.checkpoints is None:
            # Relative where it can be, so that specs, keys and leaderboard.json read the
            # same in every clone ("bc:checkpoints/bc_traverse_ctbr/model.zip").
            here = "checkpoints"
            self.checkpoints = here if os.path.isdir(here) else os.path.relpath(os.path.join(_REPO_ROOT, "checkpoints"))


# --------------------------------------------------------------------------- the cells
@dataclass(frozen=True)
class Cell:
    """One entry of the board: env, keywords (as canonical JSON, so a cell is hashable),
    policy, filter."""

    env: str
    policy: str
    safety_filter: bool
    kwargs_json: str = "{}"

    @staticmethod
    def make(env: str, policy: str, safety_filter: bool, env_kwargs: dict) -> Cell:
        return Cell(env, policy, safety_filter, json.dumps(env_kwargs, sort_keys=True))

    @property
    def env_kwargs(self) -> dict:
        return json.loads(self.kwargs_json)

    @property
    def label(self) -> str:
        return self.policy + (" + filter" if self.safety_filter else "")

    def specs(self, seeds: list[int], timeout_s: float) -> list[EpisodeSpec]:
        return [EpisodeSpec(self.env, self.policy, s, self.env_kwargs, self.safety_filter, timeout_s) for s in seeds]


def _plan(args: Args, suite: Suite, entries: list[Entry], filters: tuple[bool, ...]):
    """Board cells, field cells (each board cell under ``realism="field"``, in board
    order; empty without ``--field``) and sweep cells (``{(env, label): [(speed, cell)]}``)."""
    import hunt_env
    from hunt_env.tasks import TASKS

    envs = list(args.envs) or list(hunt_env.ENV_IDS)
    speeds = tuple(args.speeds) or suite.speeds

    from policies.safety_filter.qp import FILTERED_ACTION_TYPES

    def filterable(p: Entry) -> bool:  # the filter models these action types; hover needs none
        return p.env_kwargs.get("action_type", "thrusts") in FILTERED_ACTION_TYPES and p.spec not in FILTER_SKIPS

    def applicable(env):
        return [(p, f) for p in entries if p.envs is None or env in p.envs for f in filters if not f or filterable(p)]

    board = [Cell.make(e, p.spec, f, {**args.env_kwargs, **p.env_kwargs}) for e in envs for p, f in applicable(e)]
    field = [Cell.make(c.env, c.policy, c.safety_filter, {**c.env_kwargs, **FIELD_KWARGS}) for c in board]
    sweep: dict[tuple[str, str], list[tuple[float, Cell]]] = {}
    for env in (e for e in SWEEP_ENVS if e in envs):
        for p, f in applicable(env):
            if p.spec in SWEEP_SKIPS:
                continue
            for s in speeds:
                kw = {**args.env_kwargs, **p.env_kwargs}
                if abs(s - TASKS[env].speed) > _SPEED_TOLERANCE:  # at the task's own speed the board cell is the point
                    kw["speed"] = float(s)
                cell = Cell.make(env, p.spec, f, kw)
                sweep.setdefault((env, cell.label), []).append((float(s), cell))
    return board, field if args.field else [], sweep


# --------------------------------------------------------------------------- the numbers
def _round(x, sig: int = JSON_SIGNIFICANT_DIGITS):
    """Floats to ``sig`` significant digits (a compact, stable JSON)."""
    if isinstance(x, dict):
        return {k: _round(v, sig) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v, sig) for v in x]
    if isinstance(x, float):
        return float(f"{x:.{sig}g}")
    return x


def _cell_summary(cell: Cell, records: dict[str, dict], seeds: list[int], timeout_s: float) -> dict:
    return summarize(records[s.key] for s in cell.specs(seeds, timeout_s))


def _flags(cell: Cell, rate: str, records: dict, seeds, timeout_s) -> list[float]:
    """Per seed (in seed order), 1.0 where the episode finished with ``rate`` (``success``
    or ``crash``) set, else 0.0."""
    recs = [records[s.key] for s in cell.specs(seeds, timeout_s)]
    return [float(r["status"] == "ok" and bool((r.get("metrics") or {}).get(rate))) for r in recs]


def _stratified_mean(strata: list[list[float]]) -> dict:
    """Mean over the strata of each stratum's mean, with the 95% stratified bootstrap CI."""
    ci = bootstrap_ci(strata, stratified=True)
    return {"mean": float(np.mean([np.mean(s) for s in strata])), "ci": None if ci is None else list(ci)}


def _overall(board: list[Cell], records: dict, seeds, timeout_s) -> list[dict]:
    """Per policy label, success and crash rates averaged over the tasks with a 95%
    stratified bootstrap CI (tasks are the strata)."""
    out = []
    for label in dict.fromkeys(c.label for c in board):
        cells = [c for c in board if c.label == label]
        entry = {"policy": cells[0].policy, "safety_filter": cells[0].safety_filter, "envs": [c.env for c in cells]}
        for rate in ("success", "crash"):
            entry[rate] = _stratified_mean([_flags(c, rate, records, seeds, timeout_s) for c in cells])
        out.append(entry)
    return out


def _paired_difference(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    """Per stratum, ``a - b`` seed by seed."""
    return [list(np.subtract(x, y)) for x, y in zip(a, b)]


def _field_rows(board: list[Cell], field: list[Cell], records: dict, seeds, timeout_s) -> dict:
    """Each board cell beside its field cell, and per policy label the same over its tasks.

    A cell's ``drop`` is ideal minus field, per seed (the same seeds and scenes fly both,
    so the difference is paired), with a 95% bootstrap CI over the seeds; ``rise`` is
    field minus ideal for the crash rate.  The per-policy rows average over the policy's
    tasks with tasks as bootstrap strata.

    :returns: ``{"cells": [{env, policy, safety_filter, ideal, field, drop, rise,
        failures}],
        "policies": [{policy, safety_filter, envs, ideal, field, drop, rise}]}``, where
        ``ideal`` and ``field`` hold ``success`` and ``crash`` rates and ``failures`` the
        count of each failed termination (``collision``, ``flip``, ...) under each.
    """

    def pair(ideal_cells: list[Cell], field_cells: list[Cell]) -> dict:
        flags = {
            (name, rate): [_flags(c, rate, records, seeds, timeout_s) for c in cells]
            for name, cells in (("ideal", ideal_cells), ("field", field_cells))
            for rate in ("success", "crash")
        }
        out = {
            name: {rate: _stratified_mean(flags[name, rate]) for rate in ("success", "crash")}
            for name in ("ideal", "field")
        }
        out["drop"] = _stratified_mean(_paired_difference(flags["ideal", "success"], flags["field", "success"]))
        out["rise"] = _stratified_mean(_paired_difference(flags["field", "crash"], flags["ideal", "crash"]))
        return out

    def failures(cell: Cell) -> dict[str, int]:
        ends = [(records[s.key].get("metrics") or {}).get("termination") for s in cell.specs(seeds, timeout_s)]
        return dict(sorted(Counter(e for e in ends if e not in (None, "success")).items()))

    cells = [
        {
            "env": b.env,
            "policy": b.policy,
            "safety_filter": b.safety_filter,
            **pair([b], [f]),
            "failures": {"ideal": failures(b), "field": failures(f)},
        }
        for b, f in zip(board, field)
    ]
    policies = []
    for label in dict.fromkeys(c.label for c in board[: len(field)]):
        pairs = [(b, f) for b, f in zip(board, field) if b.label == label]
        head = {"policy": pairs[0][0].policy, "safety_filter": pairs[0][0].safety_filter}
        policies.append({**head, "envs": [b.env for b, _ in pairs], **pair(*map(list, zip(*pairs)))})
    return {"cells": cells, "policies": policies}


def _table_i(summaries: dict[Cell, dict], board: list[Cell]) -> list[dict]:
    rows = []
    for mission, (env, values) in PAPER_TABLE_I.items():
        cell = next((c for c in board if c.env == env and c.policy == EXPERT and not c.safety_filter), None)
        sim = None
        if cell is not None:
            m = summaries[cell]["metrics"]
            sim = {k: {"mean": m[k]["mean"], "ci": m[k]["ci"], "n": m[k]["n"]} for k in TABLE_I_COLUMNS}
        rows.append({"mission": mission, "env": env, "paper": dict(zip(TABLE_I_COLUMNS, values)), "simulation": sim})
    return rows


# --------------------------------------------------------------------------- the run
def _earlier_invocations(out: str) -> list[dict]:
    """Wall times of the invocations that ran this folder's episodes before a ``--resume``
    (from the previous ``leaderboard.json``; ``[]`` when there is none)."""
    try:
        with open(os.path.join(out, "leaderboard.json")) as f:
            timings = json.load(f).get("timings") or {}
    except (OSError, ValueError):
        return []
    if "invocations" in timings:
        return list(timings["invocations"])
    if "wall_s" in timings:  # a board written before invocations were recorded
        keep = ("generated", "wall_s", "episodes_run")
        return [{"command": None, **{k: timings.get(k) for k in keep}}]
    return []


def _unpack_episodes(jsonl: str) -> None:
    """A board shipped with its episodes as ``episodes.jsonl.gz`` (``docs/leaderboard/``)
    resumes from them: unpack it to ``jsonl`` when only the archive is there."""
    import gzip

    packed = jsonl + ".gz"
    if os.path.exists(jsonl) or not os.path.exists(packed):
        return
    with gzip.open(packed, "rt") as f:
        write_text_atomic(jsonl, f.read())


def _run_missing(args: Args, specs: dict[str, EpisodeSpec], board_cells: int) -> tuple[dict[str, dict], int]:
    """Every episode's record: those already in ``<out>/episodes.jsonl`` on a ``--resume``,
    the others run now (appended as they finish).  Returns the records by key and how many
    episodes ran.

    Each record carries its provenance (:func:`eval.provenance.provenance`: the task's
    version, the realism preset, the rates, the policy's identity, the filter's version
    where worn) and, for information, the build that flew it.  A ``--resume`` reuses a
    record only while its provenance equals what the current code writes for its
    episode: changing a checkpoint, the expert's configuration, a task's version or the
    filter's version flies exactly the affected episodes again."""
    jsonl = os.path.join(args.out, "episodes.jsonl")
    if args.resume:
        _unpack_episodes(jsonl)
    current = {k: provenance(s.env_id, s.env_kwargs, s.policy, s.safety_filter) for k, s in specs.items()}
    records: dict[str, dict] = {}
    stale = 0
    if args.resume:
        for r in read_jsonl(jsonl, repair=True):
            key = r.get("key")
            if key not in specs:
                continue
            if r.get("provenance") == current[key]:
                records[key] = r
            else:
                stale += 1
    elif os.path.exists(jsonl):
        os.remove(jsonl)
    todo = [s for k, s in specs.items() if k not in records]
    print(
        f"eval.leaderboard: {board_cells} board cells, {len(specs)} episodes ({len(todo)} to run"
        + (f", {stale} earlier records of another provenance" if stale else "")
        + f"), {args.workers} workers"
    )
    build = build_info()
    for record in args.run(todo, desc="leaderboard"):
        record["provenance"] = current[record["key"]]
        record["build"] = build
        append_jsonl(jsonl, [record])
        records[record["key"]] = record
    return records, len(todo)


def provenance_summary(records) -> dict:
    """What a board's records were flown under: the task and filter versions and the
    builds (package version, commit) that flew them."""
    from policies.safety_filter import long_period

    tasks: dict[str, int] = {}
    filters: dict[str, int] = {}
    builds = []
    for r in records:
        p = r["provenance"]
        tasks[r["env"]] = p["task_version"]
        if "filter_version" in p:  # per action type, realism and long control period (each has versions of its own)
            action_type = r["env_kwargs"].get("action_type", "thrusts")
            regime = p.get("realism", "ideal")
            if long_period(r["env_kwargs"]):
                regime += f", {p['rates']['ctrl_freq']:g} Hz"
            filters[f"{action_type} ({regime})"] = p["filter_version"]
        if r.get("build") and r["build"] not in builds:
            builds.append(r["build"])
    return {"task_versions": tasks, "filter_versions": dict(sorted(filters.items())), "builds": builds}


def _sweep_rows(sweep: dict[tuple[str, str], list[tuple[float, Cell]]], summaries: dict[Cell, dict]) -> dict:
    """``{env: {label: [{speed, rate, ci, episodes, at_speed, flown_mean, flown_p90}]}}``:
    the success rate along each sweep, the success at speed (``{count, rate, ci}`` or
    ``None``, :func:`eval.summary.summarize`) and the cruise speed flown (the cell's mean
    of ``cruise_speed_mean`` and of ``cruise_speed_p90``; ``None`` without records of it)."""
    rows: dict[str, dict[str, list[dict]]] = {}
    for (env, label), pts in sweep.items():
        rows.setdefault(env, {})[label] = [_sweep_point(s, summaries[c]) for s, c in pts]
    return rows


def _sweep_point(speed: float, summary: dict) -> dict:
    metrics = summary["metrics"]
    return {
        "speed": speed,
        "rate": summary["rates"]["success"]["rate"],
        "ci": summary["rates"]["success"]["ci"],
        "episodes": summary["episodes"],
        "at_speed": summary.get("success_at_speed"),
        "flown_mean": (metrics.get("cruise_speed_mean") or {}).get("mean"),
        "flown_p90": (metrics.get("cruise_speed_p90") or {}).get("mean"),
    }


def _cell_entry(cell: Cell, summary: dict) -> dict:
    """A board cell in ``leaderboard.json``: what it ran and its summary without timings."""
    return {
        "env": cell.env,
        "policy": cell.policy,
        "safety_filter": cell.safety_filter,
        "env_kwargs": cell.env_kwargs,
        "summary": {k: v for k, v in summary.items() if k != "timings"},
    }


def _timings(args: Args, all_cells: list[Cell], summaries: dict[Cell, dict], wall_s: float, episodes_run: int):
    """The wall-clock figures of ``leaderboard.json`` (not reproducible), without the
    invocation history."""
    return {
        "generated": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "wall_s": wall_s,
        "episodes_run": episodes_run,
        "workers": args.workers,
        "backend": args.backend,
        "cells": [
            {"env": c.env, "label": c.label, "env_kwargs": c.env_kwargs, **summaries[c]["timings"]} for c in all_cells
        ],
    }


def build_leaderboard(args: Args, argv: list[str] | None = None) -> dict:
    """Run (or resume) every cell and write the three pages; return the JSON content."""
    t0 = time.perf_counter()
    if args.backend == "ray":
        try:
            require_ray()
        except RuntimeError as exc:
            raise SystemExit(f"eval.leaderboard: {exc}") from None
    suite = SUITES[args.suite]
    episodes = args.episodes or suite.episodes
    seeds = suite_seeds("test", episodes)
    filters = (True,) if args.only_filtered else (False, True) if args.safety_filter else (False,)
    entries = [entry_for(p) for p in args.policies] if args.policies else discover_policies(args.checkpoints)
    board, field, sweep = _plan(args, suite, entries, filters)
    all_cells = list(dict.fromkeys(board + field + [c for pts in sweep.values() for _, c in pts]))
    specs: dict[str, EpisodeSpec] = {}
    for cell in all_cells:
        for s in cell.specs(seeds, args.episode_timeout):
            specs.setdefault(s.key, s)

    os.makedirs(args.out, exist_ok=True)
    earlier = _earlier_invocations(args.out) if args.resume else []
    config = {**to_config(args), "out": recorded_out(args.out), "seeds": seeds, "episodes": episodes}
    write_json_atomic(os.path.join(args.out, "config.json"), config)
    records, episodes_run = _run_missing(args, specs, len(board))

    summaries = {c: _cell_summary(c, records, seeds, args.episode_timeout) for c in all_cells}
    overall = _overall(board, records, seeds, args.episode_timeout)
    sweep_rows = _sweep_rows(sweep, summaries)
    table_i = _table_i(summaries, board)
    field_rows = _field_rows(board, field, records, seeds, args.episode_timeout) if field else None
    wall_s = time.perf_counter() - t0
    content = {
        "suite": {
            "name": suite.name,
            "episodes": episodes,
            "speeds": list(args.speeds or suite.speeds),
            "sweep_envs": list(SWEEP_ENVS),
        },
        "seeds": seeds,
        "env_kwargs": dict(args.env_kwargs),
        "safety_filter_available": True in filters,
        "unfiltered_available": False in filters,
        "board": [_cell_entry(c, summaries[c]) for c in board],
        "overall": overall,
        "speed_sweep": sweep_rows,
        "table_i": table_i,
        "field": None
        if field_rows is None
        else {
            "env_kwargs": FIELD_KWARGS,
            "board": [_cell_entry(c, summaries[c]) for c in field],
            **field_rows,
        },
    }
    content = _round(json.loads(dumps(content)))
    timings = _timings(args, all_cells, summaries, wall_s, episodes_run)
    command = recorded_command(argv)
    invocations = earlier + [
        {"command": command, "generated": timings["generated"], "wall_s": wall_s, "episodes_run": episodes_run}
    ]
    timings["invocations"] = invocations
    content["timings"] = _round(json.loads(dumps(timings)))
    content["provenance"] = provenance_summary(records[k] for k in specs)
    run = BoardRun(
        suite=suite.name,
        episodes=episodes,
        seed_range=f"{seeds[0]}..{seeds[-1]}",
        env_kwargs=args.env_kwargs,
        safety_filter=True in filters,
        only_filtered=args.only_filtered,
        command=command,
        episode_count=len(specs),
        invocations=invocations,
        workers=args.workers,
        provenance=content["provenance"],
    )
    cell_records = {c: [records[s.key] for s in c.specs(seeds, args.episode_timeout)] for c in all_cells}
    page = board_page(run, board, summaries, overall, sweep_rows, table_i, field_rows, cell_records)
    write_json_atomic(os.path.join(args.out, "leaderboard.json"), content)
    write_text_atomic(os.path.join(args.out, "leaderboard.md"), page.markdown(args.out))
    write_text_atomic(os.path.join(args.out, "leaderboard.html"), page.html(PAGE_TITLE))
    print(f"wrote {args.out}/leaderboard.md, leaderboard.html, leaderboard.json in {wall_s:.0f} s")
    return content


# --------------------------------------------------------------------------- the command
def recorded_out(out: str, cwd: str | None = None) -> str:
    """``--out`` as the board records it: relative to the working folder ``cwd`` (default:
    the current one) when it is an absolute path inside it, otherwise as given."""
    cwd = os.path.abspath(os.getcwd() if cwd is None else cwd)
    if not os.path.isabs(out):
        return out
    path = os.path.normpath(out)
    if os.path.commonpath([path, cwd]) != cwd:
        return out
    return os.path.relpath(path, cwd)


def recorded_command(argv: list[str] | None, cwd: str | None = None) -> str:
    """The command line as a user types it in the working folder: ``argv`` quoted for a
    POSIX shell, with ``--out`` as :func:`recorded_out` gives it."""
    args = list(argv or [])
    for k, arg in enumerate(args):
        if arg.startswith("--out="):
            args[k] = "--out=" + recorded_out(arg[len("--out=") :], cwd)
        elif k > 0 and args[k - 1] == "--out":
            args[k] = recorded_out(arg, cwd)
    return PROG + "".join(" " + _quote(a) for a in args)


def _quote(arg: str) -> str:
    return arg if re.fullmatch(r"[\w./:,=+-]+", arg) else "'" + arg.replace("'", "'\\''") + "'"


def main(argv=None) -> dict:
    """Entry point of ``python -m eval.leaderboard`` (``argv`` for tests)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return build_leaderboard(parse_args(Args, argv, description=__doc__, prog=PROG), argv)


if __name__ == "__main__":
    main()

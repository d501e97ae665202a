"""The leaderboard: every policy on every task, on held-out test seeds.

Usage::

    python -m eval.leaderboard                       # short suite, into leaderboard/
    python -m eval.leaderboard --suite standard      # the full board
    python -m eval.leaderboard --envs HuntForest-v0 --policies hunt,hover --episodes 3

Cells are every registered environment x every available policy (``hunt``, ``hover``,
``random`` and the checkpoints shipped under ``--checkpoints``), each with and without
the CBF safety filter once ``policies.safety_filter`` exists.  On top of the board:

* success against commanded speed (env keyword ``speed``) on HuntTraverse-v0 and
  HuntForest-v0 for every policy, the figure of the high-speed-flight literature;
* the HUNT expert's simulated Table I columns (velocity, effort, pitch: mean of the
  per-episode mean and max) beside the paper's field values.

Suites (``--episodes``/``--speeds`` override them).  Episode counts with the three
baselines and the five shipped checkpoints (each on its own task), with and without the
safety filter; wall times measured with 2 worker processes on 2 cores:

============  ==============  ==================  ====================================
suite         seeds per cell  sweep speeds [m/s]  episodes, wall time on 2 cores
============  ==============  ==================  ====================================
``short``     2               2, 4, 8             168 episodes, 295-339 s (5-6 min)
``standard``  20              2, 4, 6, 8          2120 episodes, 4047 s (67 min)
============  ==============  ==================  ====================================

A sweep point at the task's own speed (2 m/s for both) is the board cell itself.  Each
shipped checkpoint adds its cells.

Outputs in ``--out``: ``leaderboard.md`` (with ``success_rates.png`` and
``speed_sweep.png`` beside it), ``leaderboard.html`` (self-contained: the plots embedded
as base64 PNG), ``leaderboard.json`` (same seeds, same numbers: wall-clock figures live
under its ``timings`` key only), ``episodes.jsonl`` (every episode; ``--resume`` reuses
them) and ``config.json``.
"""

from __future__ import annotations

import base64
import datetime
import glob
import html
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from eval.io import append_jsonl, dumps, read_jsonl, write_bytes_atomic, write_json_atomic, write_text_atomic
from eval.rollout import EpisodeSpec, RolloutOptions, require_ray, run_episodes
from eval.seeds import suite_seeds
from eval.stats import bootstrap_ci
from eval.summary import fmt_ci, fmt_value, summarize
from hunt_env.cli import parse_args, to_config

__all__ = [
    "Args",
    "Suite",
    "SUITES",
    "PAPER_TABLE_I",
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
    "short": Suite("short", episodes=2, speeds=(2.0, 4.0, 8.0)),
    "standard": Suite("standard", episodes=20, speeds=(2.0, 4.0, 6.0, 8.0)),
}
SWEEP_ENVS = ("HuntTraverse-v0", "HuntForest-v0")

#: Paper Table I (field data): velocity [m/s], effort [m/s^2], pitch [deg], mean and max.
#: Forest Search velocities are starred in the paper: GPS under canopy is unreliable.
TABLE_I_COLUMNS = ("velocity_mean", "velocity_max", "effort_mean", "effort_max", "pitch_mean_deg", "pitch_max_deg")
PAPER_TABLE_I = {
    "Urban Search": ("HuntUrban-v0", (8.85, 12.8, 10.31, 22.35, 2.00, 15.30)),
    "Urban Pursuit": ("HuntPursuit-v0", (7.72, 11.4, 10.69, 15.49, 6.03, 19.74)),
    "Forest Search": ("HuntForest-v0", (6.52, 9.50, 10.63, 31.11, 1.90, 11.31)),
}
_PAPER_STARRED = {("Forest Search", "velocity_mean"), ("Forest Search", "velocity_max")}
EXPERT = "hunt"
_REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASELINES = ("hunt", "hover", "random")


@dataclass
class Args(RolloutOptions):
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
    env_kwargs: dict = field(default_factory=dict)
    """gym.make keywords for every cell as a JSON object (e.g. '{"time_limit": 5}' for a smoke test)"""
    checkpoints: str | None = None
    """folder of shipped checkpoints, <prefix>/*.zip or <prefix>-*.zip (default: ./checkpoints, else the repo's)"""
    safety_filter: bool = True
    """also run every policy with the safety filter when policies.safety_filter exists"""
    resume: bool = False
    """reuse the episodes already in <out>/episodes.jsonl (otherwise it starts afresh)"""

    def __post_init__(self):
        import hunt_env

        super().__post_init__()
        if self.suite not in SUITES:
            raise ValueError(f"--suite must be one of {tuple(SUITES)}, got {self.suite!r}")
        bad = [e for e in self.envs if e not in hunt_env.ENV_IDS]
        if bad:
            raise ValueError(f"--envs: unknown environment(s) {bad}; registered: {', '.join(hunt_env.ENV_IDS)}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes!r}")
        if any(not 0.1 <= s <= 20.0 for s in self.speeds):
            raise ValueError(f"--speeds must lie in [0.1, 20] m/s, got {self.speeds!r}")
        if "speed" in self.env_kwargs:
            raise ValueError("--env-kwargs may not set 'speed': the sweep sets it (use --speeds)")
        if self.checkpoints is None:
            # Relative where it can be, so that specs, keys and leaderboard.json read the
            # same in every clone ("bc:checkpoints/bc_forest_ctbr.zip").
            here = "checkpoints"
            self.checkpoints = here if os.path.isdir(here) else os.path.relpath(os.path.join(_REPO_ROOT, "checkpoints"))


# --------------------------------------------------------------------------- the cells
class Entry(NamedTuple):
    """One policy of the board: its spec, the environments it runs on (``None``: every
    one) and the ``gym.make`` keywords it needs (a checkpoint's ``action_type``)."""

    spec: str
    envs: tuple[str, ...] | None = None
    env_kwargs: dict = {}


def discover_policies(checkpoints: str) -> list[Entry]:
    """``hunt``, ``hover``, ``random`` and every shipped checkpoint with a loader.

    A checkpoint is a ``.zip`` under ``checkpoints`` whose first folder or file name has a
    registered loader prefix (``policies.LOADERS``) as its leading token (``dagger/x.zip``,
    ``dagger-forest.zip``, ``ppo_forest_ctbr/model.zip``).  Its metadata
    (``policies.learned.read_meta``, no torch needed) restricts it to the environment it
    was trained on and gives the ``action_type`` its cells are made with; a plain SB3 zip
    without metadata runs where an environment id appears in its path, else everywhere.
    Other training keywords are not carried over: the board scores every policy on the
    same tasks.
    """
    import hunt_env
    import policies
    from policies.learned import CheckpointError, read_meta

    def leading(name: str) -> str:
        return re.split(r"[-_.]", name, maxsplit=1)[0]

    found = [Entry(p) for p in BASELINES]
    for path in sorted(glob.glob(os.path.join(checkpoints, "**", "*.zip"), recursive=True)):
        rel = os.path.relpath(path, checkpoints)
        parts = rel.split(os.sep)
        prefix = next((leading(part) for part in (parts[0], parts[-1]) if leading(part) in policies.LOADERS), None)
        if prefix is None:
            print(
                f"eval.leaderboard: {path}: no registered loader for it (known: {sorted(policies.LOADERS)}), skipped",
                file=sys.stderr,
            )
            continue
        try:
            meta = read_meta(path) or {}
        except CheckpointError as exc:
            print(f"eval.leaderboard: {exc}, skipped", file=sys.stderr)
            continue
        if meta.get("env_id") in hunt_env.ENV_IDS:
            envs = (meta["env_id"],)
        else:
            envs = tuple(e for e in hunt_env.ENV_IDS if e in rel) or None
        found.append(Entry(f"{prefix}:{path}", envs, _needed_kwargs(meta)))
    return found


def _needed_kwargs(meta: dict) -> dict:
    """The ``gym.make`` keywords a checkpoint cannot run without: its ``action_type``."""
    action_type = meta.get("action_type", "thrusts")
    return {"action_type": action_type} if action_type != "thrusts" else {}


def entry_for(spec: str) -> Entry:
    """A ``--policies`` spec as an :class:`Entry` on every environment, with the keywords
    its checkpoint needs when it names one (``bc:checkpoints/bc_forest_ctbr.zip``)."""
    import policies
    from policies.learned import CheckpointError, read_meta

    prefix, _, arg = spec.partition(":")
    if prefix in policies.LOADERS and arg.endswith(".zip") and os.path.isfile(arg):
        try:
            return Entry(spec, None, _needed_kwargs(read_meta(arg) or {}))
        except CheckpointError as exc:
            raise SystemExit(f"eval.leaderboard: --policies {spec!r}: {exc}") from None
    return Entry(spec)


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
    """Board cells and sweep cells (``{(env, label): [(speed, cell)]}``)."""
    import hunt_env
    from hunt_env.tasks import TASKS

    envs = list(args.envs) or list(hunt_env.ENV_IDS)
    speeds = tuple(args.speeds) or suite.speeds

    def applicable(env):
        return [(p, f) for p in entries if p.envs is None or env in p.envs for f in filters]

    board = [Cell.make(e, p.spec, f, {**args.env_kwargs, **p.env_kwargs}) for e in envs for p, f in applicable(e)]
    sweep: dict[tuple[str, str], list[tuple[float, Cell]]] = {}
    for env in (e for e in SWEEP_ENVS if e in envs):
        for p, f in applicable(env):
            for s in speeds:
                kw = {**args.env_kwargs, **p.env_kwargs}
                if abs(s - TASKS[env].speed) > 1e-9:  # at the task's own speed the board cell is the point
                    kw["speed"] = float(s)
                cell = Cell.make(env, p.spec, f, kw)
                sweep.setdefault((env, cell.label), []).append((float(s), cell))
    return board, sweep


# --------------------------------------------------------------------------- the numbers
def _round(x, sig: int = 6):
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


def _overall(board: list[Cell], records: dict, seeds, timeout_s) -> list[dict]:
    """Per policy label, success and crash rates averaged over the tasks with a 95%
    stratified bootstrap CI (tasks are the strata)."""
    out = []
    for label in dict.fromkeys(c.label for c in board):
        cells = [c for c in board if c.label == label]
        entry = {"policy": cells[0].policy, "safety_filter": cells[0].safety_filter, "envs": [c.env for c in cells]}
        for rate in ("success", "crash"):
            strata = []
            for c in cells:
                recs = [records[s.key] for s in c.specs(seeds, timeout_s)]
                strata.append([float(r["status"] == "ok" and bool((r.get("metrics") or {}).get(rate))) for r in recs])
            ci = bootstrap_ci(strata, stratified=True)
            entry[rate] = {"mean": float(np.mean([np.mean(s) for s in strata])), "ci": None if ci is None else list(ci)}
        out.append(entry)
    return out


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


# --------------------------------------------------------------------------- the page
class _Doc:
    """Blocks rendered both as Markdown (images as files) and self-contained HTML."""

    def __init__(self):
        self.blocks: list[tuple] = []

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def table(self, header: list[str], rows: list[list[str]]):
        self.blocks.append(("table", header, rows))

    def image(self, filename: str, png: bytes, alt: str):
        self.blocks.append(("img", filename, png, alt))

    def markdown(self, out_dir: str) -> str:
        lines = []
        for b in self.blocks:
            if b[0] == "h":
                lines += ["#" * b[1] + " " + b[2], ""]
            elif b[0] == "p":
                lines += [b[1], ""]
            elif b[0] == "table":
                lines.append("| " + " | ".join(b[1]) + " |")
                lines.append("|" + "|".join("---" for _ in b[1]) + "|")
                lines += ["| " + " | ".join(r) + " |" for r in b[2]]
                lines.append("")
            else:
                write_bytes_atomic(os.path.join(out_dir, b[1]), b[2])
                lines += [f"![{b[3]}]({b[1]})", ""]
        return "\n".join(lines)

    def html(self, title: str) -> str:
        def inline(text: str) -> str:  # the little Markdown the text uses: `code`, **bold**
            text = html.escape(text)
            text = re.sub(r"`([^`]+)`", r"<code>\1</code>", text)
            return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", text)

        body = []
        for b in self.blocks:
            if b[0] == "h":
                body.append(f"<h{b[1]}>{inline(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                body.append(f"<p>{inline(b[1])}</p>")
            elif b[0] == "table":
                head = "".join(f"<th>{inline(c)}</th>" for c in b[1])
                rows = "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in b[2])
                body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            else:
                data = base64.b64encode(b[2]).decode("ascii")
                body.append(f'<p><img alt="{html.escape(b[3])}" src="data:image/png;base64,{data}"></p>')
        style = (
            "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
            "table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}"
            "th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#f3f3f3}"
            "td:first-child,th:first-child{text-align:left}img{max-width:100%}code{background:#f3f3f3;padding:0 3px}"
        )
        return (
            f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
        )


def _with_ci(value, ci, digits: int = 2) -> str:
    """``value [lo, hi]``, or the value alone where there is no interval."""
    return fmt_value(value, digits) + ("" if ci is None else f" {fmt_ci(ci, digits)}")


def _rate(summary: dict, key: str) -> str:
    r = summary["rates"][key]
    return _with_ci(r["rate"], r["ci"])


def _mean(summary: dict, key: str, digits: int = 2, ci: bool = True) -> str:
    m = summary["metrics"][key]
    if not m["n"]:
        return "-"
    return _with_ci(m["mean"], m["ci"] if ci else None, digits)


def _document(board, summaries, overall, sweep_rows, table_i, meta) -> _Doc:
    from eval.plots import plot_speed_sweep, plot_success_bars, to_png

    doc = _Doc()
    doc.h(1, "HUNT Gym leaderboard")
    doc.p(
        f"Suite `{meta['suite']}`: {meta['episodes']} held-out `test` seed{'s' if meta['episodes'] != 1 else ''} "
        f"per cell ({meta['seed_range']}), "
        f"environment keywords {json.dumps(meta['env_kwargs']) if meta['env_kwargs'] else 'as registered'}; "
        f"safety filter {'included' if meta['filter_available'] else 'not available yet (policies/safety_filter.py)'}. "
        f"Command: `{meta['command']}`; {meta['episode_count']} episodes, {_wall_text(meta['invocations'])} "
        f"on this machine ({meta['workers']} workers)."
    )
    doc.p(
        "Policies: `hunt` is the HUNT expert (UKF, NMPC with CBF constraints, loiter/track switching); "
        "`hover` holds position from onboard observables (no progress, a floor for safety); `random` flies "
        "uniform random motor commands; `<prefix>:<path>` are shipped checkpoints; `+ filter` wears the CBF "
        "safety filter."
    )
    doc.p(
        "Rates: Wilson 95% intervals.  Means: 95% percentile-bootstrap intervals over episodes "
        "(`scipy.stats.bootstrap`), over the finished episodes where the metric is defined.  "
        "Return: interquartile mean.  Definitions: `eval/metrics.py`."
    )
    doc.h(2, "Overall (mean over tasks)")
    doc.table(
        ["policy", "tasks", "success [95% stratified bootstrap CI]", "crash [95% CI]"],
        [
            [
                o["policy"] + (" + filter" if o["safety_filter"] else ""),
                str(len(o["envs"])),
                _with_ci(o["success"]["mean"], o["success"]["ci"]),
                _with_ci(o["crash"]["mean"], o["crash"]["ci"]),
            ]
            for o in overall
        ],
    )
    bars = [
        {
            "env": c.env,
            "label": c.label,
            "success": summaries[c]["rates"]["success"]["rate"],
            "crash": summaries[c]["rates"]["crash"]["rate"],
        }
        for c in board
    ]
    doc.image("success_rates.png", to_png(plot_success_bars(bars)), "success and crash rates per task")

    for env in dict.fromkeys(c.env for c in board):
        cells = [c for c in board if c.env == env]
        doc.h(2, env)
        doc.table(
            [
                "policy",
                "success",
                "crash",
                "timeout",
                "failed",
                "return (IQM)",
                "time to acquire [s]",
                "tracking error [m]",
                "lateral error [m]",
            ],
            [
                [
                    c.label,
                    _rate(s, "success"),
                    _rate(s, "crash"),
                    _rate(s, "timeout"),
                    str(s["rates"]["failed"]["count"]),
                    _with_ci(s["return_iqm"]["value"], s["return_iqm"]["ci"], 1),
                    _mean(s, "time_to_acquire_s"),
                    _mean(s, "tracking_error_mean_m"),
                    _mean(s, "lateral_error_mean_m"),
                ]
                for c in cells
                for s in [summaries[c]]
            ],
        )
        doc.table(
            [
                "policy",
                "distance [m]",
                "min clearance [m]",
                "velocity mean / max [m/s]",
                "effort mean / max [m/s^2]",
                "pitch mean / max [deg]",
                "heading error [deg]",
                "course error [deg]",
                "filter interventions",
                "NMPC fallbacks",
            ],
            [
                [
                    c.label,
                    _mean(s, "distance_m", 1, False),
                    _mean(s, "min_clearance_m"),
                    f"{_mean(s, 'velocity_mean', 2, False)} / {_mean(s, 'velocity_max', 2, False)}",
                    f"{_mean(s, 'effort_mean', 2, False)} / {_mean(s, 'effort_max', 2, False)}",
                    f"{_mean(s, 'pitch_mean_deg', 1, False)} / {_mean(s, 'pitch_max_deg', 1, False)}",
                    _mean(s, "heading_error_mean_deg", 1, False),
                    _mean(s, "course_error_mean_deg", 1, False),
                    _mean(s, "filter_intervention_rate", 2, False),
                    _mean(s, "nmpc_fallbacks", 1, False),
                ]
                for c in cells
                for s in [summaries[c]]
            ],
        )
        errors = [(c.label, e) for c in cells for e in summaries[c]["errors"]]
        if errors:
            doc.p(
                "Failed episodes: " + "; ".join(f"{label}, seed {e['seed']}: {e['error']}" for label, e in errors[:10])
            )

    if sweep_rows:
        doc.h(2, "Success against commanded speed")
        speeds = sorted({q["speed"] for curves in sweep_rows.values() for pts in curves.values() for q in pts})
        doc.table(
            ["task", "policy"] + [f"{s:g} m/s" for s in speeds],
            [
                [env, label]
                + [next((_with_ci(q["rate"], q["ci"]) for q in pts if q["speed"] == s), "-") for s in speeds]
                for env, curves in sweep_rows.items()
                for label, pts in curves.items()
            ],
        )
        doc.image("speed_sweep.png", to_png(plot_speed_sweep(sweep_rows)), "success rate against commanded speed")

    doc.h(2, "HUNT expert: simulation beside the paper's Table I (field data)")
    doc.p(
        "**Simulation**: the expert (`hunt`, no filter) on the matching task with its registered set-points, "
        "mean over episodes of each episode's mean and max (95% bootstrap CI).  **Field**: the paper's Table I, "
        "measured on the real vehicle.  Velocity is |v_W|; effort is the specific force |a_W + g e_z| "
        "(hovering reads g); "
        "pitch is |pitch|.  The two are different experiments (scenes, targets, speeds after acquisition): "
        "read them as orders of magnitude, not as a reproduction."
    )
    header = [
        "mission",
        "source",
        "velocity mean [m/s]",
        "velocity max",
        "effort mean [m/s^2]",
        "effort max",
        "pitch mean [deg]",
        "pitch max",
    ]
    rows = []
    for row in table_i:
        sim = row["simulation"]
        if sim is None:
            rows.append([row["mission"], f"simulation ({row['env']}): not run"] + ["-"] * len(TABLE_I_COLUMNS))
        else:
            n = sim[TABLE_I_COLUMNS[0]]["n"]
            rows.append(
                [row["mission"], f"simulation ({row['env']}, {n} episode{'s' if n != 1 else ''})"]
                + [_with_ci(sim[k]["mean"], sim[k]["ci"]) for k in TABLE_I_COLUMNS]
            )
        rows.append(
            [row["mission"], "field (paper Table I)"]
            + [
                fmt_value(v, 2) + ("*" if (row["mission"], k) in _PAPER_STARRED else "")
                for k, v in row["paper"].items()
            ]
        )
    doc.table(header, rows)
    doc.p("\\* GPS velocity under canopy is unreliable due to signal degradation (paper).")

    doc.h(2, "Timings (this machine; not reproducible)")
    doc.table(
        ["task", "policy", "policy step [ms] mean", "p95", "episode wall time [s]"],
        [
            [
                c.env,
                c.label,
                _timing(summaries[c], "policy_ms_mean"),
                _timing(summaries[c], "policy_ms_p95"),
                _timing(summaries[c], "wall_s"),
            ]
            for c in board
        ],
    )
    return doc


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


def _wall_text(invocations: list[dict]) -> str:
    """``wall time 4047 s``, or, after a ``--resume``, the total and each invocation's share."""
    if len(invocations) == 1:
        return f"wall time {invocations[0]['wall_s']:.0f} s"
    total = sum(i["wall_s"] for i in invocations)
    parts = ", ".join(
        f"{i['wall_s']:.0f} s running {i['episodes_run']} episodes"
        + (f" (`{i['command']}`)" if i.get("command") else " (an earlier invocation)")
        for i in invocations
    )
    return f"wall time {total:.0f} s over {len(invocations)} invocations: {parts}"


def _timing(summary: dict, key: str) -> str:
    m = summary["timings"][key]
    return fmt_value(m["mean"], 2) if m["n"] else "-"


# --------------------------------------------------------------------------- the run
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
    filters = (False, True) if args.safety_filter else (False,)
    discovered = discover_policies(args.checkpoints)
    policy_list = [entry_for(p) for p in args.policies] if args.policies else discovered
    board, sweep = _plan(args, suite, policy_list, filters)

    specs: dict[str, EpisodeSpec] = {}
    for cell in board + [c for pts in sweep.values() for _, c in pts]:
        for s in cell.specs(seeds, args.episode_timeout):
            specs.setdefault(s.key, s)
    os.makedirs(args.out, exist_ok=True)
    earlier = _earlier_invocations(args.out) if args.resume else []
    write_json_atomic(os.path.join(args.out, "config.json"), {**to_config(args), "seeds": seeds, "episodes": episodes})
    jsonl = os.path.join(args.out, "episodes.jsonl")
    records: dict[str, dict] = {}
    if args.resume:
        records = {r["key"]: r for r in read_jsonl(jsonl, repair=True) if r.get("key") in specs}
    elif os.path.exists(jsonl):
        os.remove(jsonl)
    todo = [s for k, s in specs.items() if k not in records]
    print(
        f"eval.leaderboard: {len(board)} board cells, {len(specs)} episodes ({len(todo)} to run), "
        f"{args.workers} workers"
    )
    for record in run_episodes(
        todo,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        progress=args.progress,
        desc="leaderboard",
    ):
        append_jsonl(jsonl, [record])
        records[record["key"]] = record

    all_cells = list(dict.fromkeys(board + [c for pts in sweep.values() for _, c in pts]))
    summaries = {c: _cell_summary(c, records, seeds, args.episode_timeout) for c in all_cells}
    overall = _overall(board, records, seeds, args.episode_timeout)
    sweep_rows: dict[str, dict[str, list[dict]]] = {}
    for (env, label), pts in sweep.items():
        sweep_rows.setdefault(env, {})[label] = [
            {
                "speed": s,
                "rate": summaries[c]["rates"]["success"]["rate"],
                "ci": summaries[c]["rates"]["success"]["ci"],
                "episodes": summaries[c]["episodes"],
            }
            for s, c in pts
        ]
    table_i = _table_i(summaries, board)
    wall_s = time.perf_counter() - t0

    def cell_entry(c: Cell) -> dict:
        s = {k: v for k, v in summaries[c].items() if k != "timings"}
        return {
            "env": c.env,
            "policy": c.policy,
            "safety_filter": c.safety_filter,
            "env_kwargs": c.env_kwargs,
            "summary": s,
        }

    content = {
        "suite": {
            "name": suite.name,
            "episodes": episodes,
            "speeds": list(args.speeds or suite.speeds),
            "sweep_envs": list(SWEEP_ENVS),
        },
        "seeds": seeds,
        "env_kwargs": dict(args.env_kwargs),
        "safety_filter_available": len(filters) == 2,
        "board": [cell_entry(c) for c in board],
        "overall": overall,
        "speed_sweep": sweep_rows,
        "table_i": table_i,
    }
    content = _round(json.loads(dumps(content)))
    timings = {
        "generated": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "wall_s": wall_s,
        "episodes_run": len(todo),
        "workers": args.workers,
        "backend": args.backend,
        "cells": [
            {"env": c.env, "label": c.label, "env_kwargs": c.env_kwargs, **summaries[c]["timings"]} for c in all_cells
        ],
    }
    command = "python -m eval.leaderboard" + ("" if not argv else " " + " ".join(_quote(a) for a in argv))
    invocations = earlier + [
        {"command": command, "generated": timings["generated"], "wall_s": wall_s, "episodes_run": len(todo)}
    ]
    timings["invocations"] = invocations
    content["timings"] = _round(json.loads(dumps(timings)))
    meta = {
        "suite": suite.name,
        "episodes": episodes,
        "seed_range": f"{seeds[0]}..{seeds[-1]}",
        "env_kwargs": args.env_kwargs,
        "filter_available": len(filters) == 2,
        "command": command,
        "episode_count": len(specs),
        "invocations": invocations,
        "workers": args.workers,
    }
    doc = _document(board, summaries, overall, sweep_rows, table_i, meta)
    write_json_atomic(os.path.join(args.out, "leaderboard.json"), content)
    write_text_atomic(os.path.join(args.out, "leaderboard.md"), doc.markdown(args.out))
    write_text_atomic(os.path.join(args.out, "leaderboard.html"), doc.html("HUNT Gym leaderboard"))
    print(f"wrote {args.out}/leaderboard.md, leaderboard.html, leaderboard.json in {wall_s:.0f} s")
    return content


def _quote(arg: str) -> str:
    return arg if re.fullmatch(r"[\w./:,=+-]+", arg) else "'" + arg.replace("'", "'\\''") + "'"


def main(argv=None) -> dict:
    """Entry point of ``python -m eval.leaderboard`` (``argv`` for tests)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return build_leaderboard(parse_args(Args, argv, description=__doc__, prog="python -m eval.leaderboard"), argv)


if __name__ == "__main__":
    main()

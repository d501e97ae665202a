"""The leaderboard's page: what :mod:`eval.leaderboard` computed, as Markdown and HTML.

:class:`Page` holds blocks (headings, paragraphs, tables, images) and renders them both
as Markdown (the images written as PNG files beside it) and as one self-contained HTML
file (the images embedded as base64 PNG).  :func:`board_page` lays the board out on a
page: how it was made, the explorer (HTML only, :func:`explore_cells`), the overall
rates (one table per set of tasks, :func:`overall_groups`), one section per task, the
speed sweep, the field section (each cell again under ``realism="field"``, where the
board ran it), the expert beside the paper's Table I, and the timings.

The cells it reads are :class:`eval.leaderboard.Cell` (``env``, ``policy``,
``safety_filter``, ``env_kwargs``, ``label``); their summaries are
:func:`eval.summary.summarize`'s, their episodes :func:`eval.rollout.run_episode`'s records.

The HTML page opens with an explorer: every cell (board, field and sweep) as one row of a
table that sorts by any column and filters by task, policy family, safety filter, realism
and commanded speed; a click on a row lists that cell's episodes (seed, outcome,
termination, simulated time, minimum clearance) beside its figures.  The page stays one
file that loads nothing: the cells are a JSON blob (``<script type="application/json"
id="board-data">``) read by a small inline script, and a cell's figures are the page's own
images (``<img id="fig-success_rates">``, ``fig-speed_sweep``), not copies of them.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
from dataclasses import dataclass

from eval.io import write_bytes_atomic
from eval.paper import PAPER_STARRED, STARRED_NOTE
from eval.summary import fmt_ci, fmt_value, summarize
from hunt_env.tasks import TASKS

__all__ = [
    "Page",
    "BoardRun",
    "board_page",
    "explore_cells",
    "cell_family",
    "overall_groups",
    "rate_suffix",
    "row_label",
    "task_name",
    "wall_text",
    "PAGE_TITLE",
    "EXPLORE_FILTERS",
    "EXPLORE_COLUMNS",
]

PAGE_TITLE = "HUNT Gym leaderboard"
#: Failed episodes listed under a task's tables (the JSON keeps more).
MAX_FAILED_LISTED = 10
#: The explorer's filters: ``<select>`` id -> the cell field it filters on.
EXPLORE_FILTERS = {
    "filter-task": "env",
    "filter-family": "family",
    "filter-filter": "filter",
    "filter-realism": "realism",
    "filter-speed": "speed",
}
#: The explorer's columns: sort key (``data-sort``, header id ``sort-<key>``) -> header.
EXPLORE_COLUMNS = {
    "task": "task",
    "policy": "policy",
    "family": "family",
    "filter": "filter",
    "realism": "realism",
    "speed": "speed [m/s]",
    "success": "success [95% CI]",
    "crash": "crash [95% CI]",
    "episodes": "episodes",
}
#: Characters of a failed episode's error kept in the explorer's data.
_MAX_ERROR_CHARS = 300
#: Decimals of the explorer's per-episode figures (time [s], clearance [m]).
_EPISODE_DECIMALS = 3
#: Two speeds closer than this are the same sweep point [m/s] (as ``eval.leaderboard``).
_SPEED_TOLERANCE = 1e-9

_STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}"
    "th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#f3f3f3}"
    "td:first-child,th:first-child{text-align:left}img{max-width:100%}code{background:#f3f3f3;padding:0 3px}"
    "#explore{width:min(96vw,1560px);margin-left:calc(50% - min(48vw,780px))}"
    "#explore-filters{display:flex;flex-wrap:wrap;gap:0.4em 1.2em;font-size:0.9em}"
    "#explore-main{display:flex;flex-wrap:wrap;gap:1em;align-items:flex-start}"
    "#explore-rows{flex:0 1 auto;max-height:75vh;overflow:auto}#explore-rows table{margin:0}"
    "#explore-rows thead th{position:sticky;top:0}"
    "#explore-table th[data-sort]{cursor:pointer;user-select:none}"
    '#explore-table th[aria-sort="ascending"]::after{content:" \\25B2"}'
    '#explore-table th[aria-sort="descending"]::after{content:" \\25BC"}'
    "#explore-table tbody tr{cursor:pointer}#explore-table tbody tr:hover{background:#eef4fb}"
    "#explore-table tbody tr.selected{background:#d7e7f8}"
    '#explore-table td[data-col="success"],#explore-table td[data-col="crash"]{white-space:nowrap}'
    '#explore-table td:not([data-col="speed"]):not([data-col="success"]):not([data-col="crash"])'
    ':not([data-col="episodes"]){text-align:left}#explore-table th{text-align:left}'
    "#sort-speed,#sort-success,#sort-crash,#sort-episodes{text-align:right!important}"
    "#cell-episodes :is(td,th):is(:nth-child(2),:nth-child(3),:nth-child(6)){text-align:left}"
    "#cell-details{flex:1 1 340px;position:sticky;top:0.5em;max-height:95vh;overflow:auto;"
    "border:1px solid #ccc;padding:0 0.8em;font-size:0.9em}"
    "#cell-episodes td.failed,#cell-episodes td.crash{color:#b00}#cell-episodes td.success{color:#080}"
)


class Page:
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
        """An image; in HTML ``<img id="fig-<filename without .png>">``."""
        self.blocks.append(("img", filename, png, alt))

    def explore(self, cells: list[dict]):
        """The explorer over ``cells`` (:func:`explore_cells`); HTML only."""
        self.blocks.append(("explore", cells))

    def markdown(self, out_dir: str) -> str:
        """The page as Markdown; writes each image to ``out_dir/<filename>``."""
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
            elif b[0] == "img":
                write_bytes_atomic(os.path.join(out_dir, b[1]), b[2])
                lines += [f"![{b[3]}]({b[1]})", ""]
        return "\n".join(lines)

    def html(self, title: str) -> str:
        """The page as one HTML document, the images inline."""
        body = []
        for b in self.blocks:
            if b[0] == "h":
                body.append(f"<h{b[1]}>{_inline(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                body.append(f"<p>{_inline(b[1])}</p>")
            elif b[0] == "table":
                head = "".join(f"<th>{_inline(c)}</th>" for c in b[1])
                rows = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in b[2])
                body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            elif b[0] == "img":
                data = base64.b64encode(b[2]).decode("ascii")
                figure = html.escape(_figure_id(b[1]))
                body.append(f'<p><img id="{figure}" alt="{html.escape(b[3])}" src="data:image/png;base64,{data}"></p>')
            else:
                body.append(_explore_html(b[1]))
        return (
            f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{_STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
        )


def _figure_id(filename: str) -> str:
    """The HTML id of an image: ``success_rates.png`` -> ``fig-success_rates``."""
    return "fig-" + os.path.splitext(filename)[0]


def _inline(text: str) -> str:
    """The little Markdown the page's text uses, as HTML: `code`, **bold**."""
    text = html.escape(text)
    text = re.sub(r"`([^`]+)`", r"<code>\1</code>", text)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", text)


@dataclass(frozen=True)
class BoardRun:
    """How a board was made, for the page's opening paragraph.

    :param suite: the suite's name.
    :param episodes: test seeds per cell.
    :param seed_range: ``first..last`` seed.
    :param env_kwargs: the ``gym.make`` keywords every cell shares.
    :param safety_filter: whether every policy also ran with the safety filter.
    :param command: the command line that wrote the page.
    :param episode_count: episodes behind the page.
    :param invocations: every invocation that ran its episodes (``command``, ``wall_s``,
        ``episodes_run``), the last one this one.
    :param workers: parallel episodes.
    :param only_filtered: only the cells with the safety filter ran (``--only-filtered``).
    :param provenance: what the records were flown under (:func:`eval.leaderboard.provenance_summary`).
    """

    suite: str
    episodes: int
    seed_range: str
    env_kwargs: dict
    safety_filter: bool
    command: str
    episode_count: int
    invocations: list[dict]
    workers: int
    only_filtered: bool = False
    provenance: dict | None = None


# --------------------------------------------------------------------------- cell text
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


def _timing(summary: dict, key: str) -> str:
    m = summary["timings"][key]
    return fmt_value(m["mean"], 2) if m["n"] else "-"


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' if n != 1 else ''}"


def wall_text(invocations: list[dict]) -> str:
    """``wall time <s> s``, or, after a ``--resume``, the total and each invocation's share."""
    if len(invocations) == 1:
        return f"wall time {invocations[0]['wall_s']:.0f} s"
    total = sum(i["wall_s"] for i in invocations)
    parts = ", ".join(
        f"{i['wall_s']:.0f} s running {i['episodes_run']} episodes"
        + (f" (`{i['command']}`)" if i.get("command") else " (an earlier invocation)")
        for i in invocations
    )
    return f"wall time {total:.0f} s over {len(invocations)} invocations: {parts}"


# --------------------------------------------------------------------------- sections
def _filter_text(run: BoardRun) -> str:
    if run.only_filtered:
        return "on every cell, the cells without it not run (`--only-filtered`)"
    return "included" if run.safety_filter else "not run (`--no-safety-filter`)"


def _introduction(page: Page, run: BoardRun):
    keywords = json.dumps(run.env_kwargs) if run.env_kwargs else "as registered"
    page.p(
        f"Suite `{run.suite}`: {_plural(run.episodes, 'held-out `test` seed')} per cell ({run.seed_range}), "
        f"environment keywords {keywords}; "
        f"safety filter {_filter_text(run)}. "
        f"Command: `{run.command}`; {run.episode_count} episodes, {wall_text(run.invocations)} "
        f"on this machine ({run.workers} workers)."
    )
    if run.provenance:
        p = run.provenance
        tasks = ", ".join(f"{task_name(e)} {v}" for e, v in p["task_versions"].items())
        filters = ", ".join(f"{a} {v}" for a, v in p["filter_versions"].items()) or "none worn"
        builds = ", ".join(f"{b['package_version']} at commit {b['commit']}" for b in p["builds"])
        page.p(
            "Provenance: every record's task version, realism, rates, policy identity and filter version equal "
            f"what this code writes (`--resume` reuses no other record). Task versions: {tasks}; filter "
            f"versions: {filters}; flown by hunt-gym {builds}."
        )
    page.p(
        "Policies: `hunt` is the HUNT expert (UKF, NMPC with CBF constraints, loiter/track switching); "
        "`hover` holds position from onboard observables (no progress, a floor for safety); `random` flies "
        "uniform random motor commands; `<prefix>:<path>` are shipped checkpoints; `+ filter` wears the CBF "
        "safety filter."
    )
    page.p(
        "Rates: Wilson 95% intervals.  Means: 95% percentile-bootstrap intervals over episodes "
        "(`scipy.stats.bootstrap`), over the finished episodes where the metric is defined.  "
        "Return: interquartile mean.  Definitions: `eval/metrics.py`."
    )


def task_name(env_id: str) -> str:
    """A task's short name for headings: ``HuntForest-v0`` -> ``Forest``."""
    return re.sub(r"-v\d+$", "", env_id.removeprefix("Hunt"))


def _rank_key(o: dict) -> tuple[float, float]:
    """Success high to low, then crash low to high (a missing rate last)."""
    success, crash = o["success"]["mean"], o["crash"]["mean"]
    return (-(success if success is not None else -1.0), crash if crash is not None else 2.0)


def overall_groups(overall: list[dict]) -> list[tuple[list[str], list[tuple[int, dict]]]]:
    """The ``overall`` rows grouped by the exact set of tasks each policy ran on, and
    ranked inside their group only.

    Groups of two or more tasks, the largest first (equal sizes in board order); a policy
    on a single task has no group (its task's section compares it).  Inside a group the
    rows go by success, highest first, then crash, lowest first; rows equal on both share
    a rank (1, 2, 2, 4).

    :param overall: ``leaderboard.json``'s ``overall`` rows (``envs``, ``success``, ``crash``).
    :returns: ``[(envs, [(rank, row), ...]), ...]``, ``envs`` in board order.
    """
    groups: dict[frozenset, list[dict]] = {}
    for o in overall:
        groups.setdefault(frozenset(o["envs"]), []).append(o)
    out = []
    for rows in sorted(groups.values(), key=lambda rows: -len(rows[0]["envs"])):  # stable: board order
        if len(rows[0]["envs"]) < 2:
            continue
        ranked, rank = [], 0
        for k, o in enumerate(sorted(rows, key=_rank_key)):
            if k == 0 or _rank_key(o) != _rank_key(ranked[-1][1]):
                rank = k + 1
            ranked.append((rank, o))
        out.append((list(rows[0]["envs"]), ranked))
    return out


def _overall_tables(page: Page, overall: list[dict]):
    """The Overall section's text and one ranked table per set of tasks."""
    groups = overall_groups(overall)
    alone: dict[str, int] = {}
    for o in overall:
        if len(o["envs"]) == 1:
            alone[o["envs"][0]] = alone.get(o["envs"][0], 0) + 1
    text = (
        "One table per set of tasks, so that a policy is ranked only beside the policies evaluated on exactly "
        "the same tasks: the mean of its per-task success and crash rates, ranked by success, then by crash "
        "(equal rates share a rank)."
    )
    if alone:
        counts = ", ".join(f"{env} ({n})" for env, n in alone.items())
        text += (
            f"  Policies evaluated on a single task have no row here: their task's section compares them with "
            f"every policy on that task ({counts})."
        )
    if not groups:
        text += "  Every policy on this board was evaluated on a single task: no table."
    page.p(text)
    for envs, ranked in groups:
        page.h(3, f"Overall over {', '.join(task_name(e) for e in envs)} ({_plural(len(envs), 'task')})")
        page.table(
            ["rank", "policy", "success [95% stratified bootstrap CI]", "crash [95% CI]"],
            [
                [
                    str(rank),
                    o["policy"] + (" + filter" if o["safety_filter"] else ""),
                    _with_ci(o["success"]["mean"], o["success"]["ci"]),
                    _with_ci(o["crash"]["mean"], o["crash"]["ci"]),
                ]
                for rank, o in ranked
            ],
        )


def _overall_section(page: Page, board: list, summaries: dict, overall: list[dict]):
    from eval.plots import plot_success_bars, to_png

    page.h(2, "Overall (mean over tasks)")
    _overall_tables(page, overall)
    bars = [
        {
            "env": c.env,
            "label": c.label,
            "success": summaries[c]["rates"]["success"]["rate"],
            "crash": summaries[c]["rates"]["crash"]["rate"],
        }
        for c in board
    ]
    page.image("success_rates.png", to_png(plot_success_bars(bars)), "success and crash rates per task")


_OUTCOME_HEADER = [
    "policy",
    "success",
    "crash",
    "timeout",
    "failed",
    "return (IQM)",
    "time to acquire [s]",
    "tracking error [m]",
    "lateral error [m]",
    "path offset [m]",
    "in corridor",
]
_FLIGHT_HEADER = [
    "policy",
    "distance [m]",
    "min clearance [m]",
    "velocity mean / max [m/s]",
    "effort mean / max [m/s^2]",
    "pitch mean / max [deg]",
    "heading error [deg]",
    "course error [deg]",
    "blind course",
    "filter interventions",
    "filter infeasible",
    "NMPC fallbacks",
]


def _outcome_row(label: str, s: dict) -> list[str]:
    return [
        label,
        _rate(s, "success"),
        _rate(s, "crash"),
        _rate(s, "timeout"),
        str(s["rates"]["failed"]["count"]),
        _with_ci(s["return_iqm"]["value"], s["return_iqm"]["ci"], 1),
        _mean(s, "time_to_acquire_s"),
        _mean(s, "tracking_error_mean_m"),
        _mean(s, "lateral_error_mean_m"),
        _mean(s, "lateral_path_error_mean_m"),
        _mean(s, "lateral_in_corridor_share"),
    ]


def _flight_row(label: str, s: dict) -> list[str]:
    return [
        label,
        _mean(s, "distance_m", 1, False),
        _mean(s, "min_clearance_m"),
        f"{_mean(s, 'velocity_mean', 2, False)} / {_mean(s, 'velocity_max', 2, False)}",
        f"{_mean(s, 'effort_mean', 2, False)} / {_mean(s, 'effort_max', 2, False)}",
        f"{_mean(s, 'pitch_mean_deg', 1, False)} / {_mean(s, 'pitch_max_deg', 1, False)}",
        _mean(s, "heading_error_mean_deg", 1, False),
        _mean(s, "course_error_mean_deg", 1, False),
        _mean(s, "blind_course_share", 2, False),
        _mean(s, "filter_intervention_rate", 2, False),
        _mean(s, "filter_infeasible_rate", 2, False),
        _mean(s, "nmpc_fallbacks", 1, False),
    ]


def rate_suffix(env_kwargs: dict) -> str:
    """`` (10 Hz)`` where ``env_kwargs`` fly at another control rate than the default,
    else ``""`` (a checkpoint flies at the rate it was trained at)."""
    from hunt_env.env import DEFAULT_CTRL_FREQ

    f = float(env_kwargs.get("ctrl_freq", DEFAULT_CTRL_FREQ))
    return "" if f == DEFAULT_CTRL_FREQ else f" ({f:g} Hz)"


def row_label(cell) -> str:
    """A cell's label with its control rate where it is not the default
    (``ppo:x/model.zip (10 Hz)``)."""
    return cell.label + rate_suffix(cell.env_kwargs)


def _task_section(page: Page, env: str, cells: list, summaries: dict):
    page.h(2, env)
    page.p(f"Control at {_default_rate()} unless a row names its own rate.")
    page.table(_OUTCOME_HEADER, [_outcome_row(row_label(c), summaries[c]) for c in cells])
    page.table(_FLIGHT_HEADER, [_flight_row(row_label(c), summaries[c]) for c in cells])
    errors = [(c.label, e) for c in cells for e in summaries[c]["errors"]]
    if errors:
        page.p(
            "Failed episodes: "
            + "; ".join(f"{label}, seed {e['seed']}: {e['error']}" for label, e in errors[:MAX_FAILED_LISTED])
        )


def _default_rate() -> str:
    from hunt_env.env import DEFAULT_CTRL_FREQ

    return f"{DEFAULT_CTRL_FREQ:g} Hz"


def _sweep_section(page: Page, sweep_rows: dict[str, dict[str, list[dict]]]):
    from eval.plots import has_flown_speed, plot_speed_sweep, to_png

    page.h(2, "Success against commanded speed")
    speeds = sorted({q["speed"] for curves in sweep_rows.values() for pts in curves.values() for q in pts})
    page.table(
        ["task", "policy"] + [f"{s:g} m/s" for s in speeds],
        [
            [env, label] + [next((_with_ci(q["rate"], q["ci"]) for q in pts if q["speed"] == s), "-") for s in speeds]
            for env, curves in sweep_rows.items()
            for label, pts in curves.items()
        ],
    )
    page.image("speed_sweep.png", to_png(plot_speed_sweep(sweep_rows)), "success rate against commanded speed")
    if has_flown_speed(sweep_rows):
        _flown_speed_section(page, sweep_rows, speeds)


def _flown_speed_section(page: Page, sweep_rows: dict[str, dict[str, list[dict]]], speeds: list[float]):
    """The speed flown and the success at speed of every sweep point that measured them."""
    from eval.plots import plot_flown_speed, to_png

    page.h(3, "The speed flown")
    page.p(
        "Each cell's mean cruise speed flown (`cruise_speed_mean`, its 90th percentile after the slash) and its "
        "success at speed: a success that cruised at >= 0.9 of the command for at least half of its cruise phase "
        "(the search phase from command / 3 m/s^2 after take-off on; `eval.metrics`)."
    )

    def cell(q):
        if q.get("flown_mean") is None:
            return "-"
        at = q.get("at_speed")
        return f"{q['flown_mean']:.1f} / {q['flown_p90']:.1f} m/s; " + (_with_ci(at["rate"], at["ci"]) if at else "-")

    page.table(
        ["task", "policy"] + [f"{s:g} m/s" for s in speeds],
        [
            [env, label] + [next((cell(q) for q in pts if q["speed"] == s), "-") for s in speeds]
            for env, curves in sweep_rows.items()
            for label, pts in curves.items()
        ],
    )
    page.image("flown_speed.png", to_png(plot_flown_speed(sweep_rows)), "success against the speed flown")


_TABLE_I_HEADER = [
    "mission",
    "source",
    "velocity mean [m/s]",
    "velocity max",
    "effort mean [m/s^2]",
    "effort max",
    "pitch mean [deg]",
    "pitch max",
]


def _table_i_rows(row: dict) -> list[list[str]]:
    """The simulation's line and the paper's line of one mission."""
    columns = list(row["paper"])
    sim = row["simulation"]
    if sim is None:
        simulated = [row["mission"], f"simulation ({row['env']}): not run"] + ["-"] * len(columns)
    else:
        n = sim[columns[0]]["n"]
        simulated = [row["mission"], f"simulation ({row['env']}, {_plural(n, 'episode')})"] + [
            _with_ci(sim[k]["mean"], sim[k]["ci"]) for k in columns
        ]
    field = [row["mission"], "field (paper Table I)"] + [
        fmt_value(v, 2) + ("*" if (row["mission"], k) in PAPER_STARRED else "") for k, v in row["paper"].items()
    ]
    return [simulated, field]


def _table_i_section(page: Page, table_i: list[dict]):
    page.h(2, "HUNT expert: simulation beside the paper's Table I (field data)")
    page.p(
        "**Simulation**: the expert (`hunt`, no filter) on the matching task with its registered set-points, "
        "mean over episodes of each episode's mean and max over its flight phase (from the first step above "
        "0.5 m/s horizontally: transit and tracking, not the hover before take-off; 95% bootstrap CI).  "
        "**Field**: the paper's Table I, measured on the real vehicle.  Velocity is |v_W|; effort is the "
        "specific force |a_W + g e_z| "
        "(hovering reads g); "
        "pitch is |pitch|.  The two are different experiments (scenes, targets, speeds after acquisition): "
        "read them as orders of magnitude, not as a reproduction."
    )
    page.table(_TABLE_I_HEADER, [line for row in table_i for line in _table_i_rows(row)])
    page.p("\\* " + STARRED_NOTE)


def _field_section(page: Page, field_rows: dict):
    from hunt_env.realism import FIELD

    page.h(2, 'Field realism: every cell again under `realism="field"`')
    page.p(
        "The same policies, seeds and scenes under `hunt_env.realism.FIELD`: sensor latency (depth "
        f"{FIELD.depth_latency * 1e3:.0f} ms, visual odometry {FIELD.odometry_latency * 1e3:.0f} ms, detector "
        f"{FIELD.detector_latency * 1e3:.0f} ms, IMU, attitude and barometer {FIELD.imu_latency * 1e3:.0f} ms), a "
        f"{FIELD.command_delay * 1e3:.0f} ms command delay, per episode a true vehicle drawn around the published "
        f"one (mass +-{FIELD.mass_mismatch:.0%}, thrust +-{FIELD.thrust_mismatch:.0%}, motor time constants "
        f"+-{FIELD.motor_tau_mismatch:.0%}, yaw torque +-{FIELD.yaw_torque_mismatch:.0%}, drag "
        f"+-{FIELD.drag_mismatch:.0%}), wind of 0-{FIELD.max_wind_speed:g} m/s with "
        f"{FIELD.gust_intensity:g} m/s Dryden gusts, the barometer's airspeed error, a "
        f"{FIELD.detector_min_box:g} px minimum detector box, bursty misses, false positives and odometry "
        f"dropouts, the camera mount off by up to {math.degrees(FIELD.camera_mismatch):.1f} deg about each axis, "
        f"and {FIELD.depth_edge_rate:.0%} of the depth-edge pixels an artefact.  **Drop** is ideal minus field "
        "success and **rise** field minus ideal crash, paired by seed "
        "(95% bootstrap CI over seeds; over tasks and seeds, tasks as strata, in the per-policy table); "
        "failures count each failed termination (timeouts, which are not failures of safety, included)."
    )
    header = ["policy", "tasks", "success ideal", "success field", "drop", "crash ideal", "crash field", "rise"]

    def row(first: list[str], r: dict) -> list[str]:
        return first + [
            _with_ci(r["ideal"]["success"]["mean"], None),
            _with_ci(r["field"]["success"]["mean"], None),
            _with_ci(r["drop"]["mean"], r["drop"]["ci"]),
            _with_ci(r["ideal"]["crash"]["mean"], None),
            _with_ci(r["field"]["crash"]["mean"], None),
            _with_ci(r["rise"]["mean"], r["rise"]["ci"]),
        ]

    def label(r: dict) -> str:
        return r["policy"] + (" + filter" if r["safety_filter"] else "")

    page.h(3, "Per policy (mean over its tasks)")
    page.table(header, [row([label(r), ", ".join(task_name(e) for e in r["envs"])], r) for r in field_rows["policies"]])

    def failures(counts: dict) -> str:
        return ", ".join(f"{k} {v}" for k, v in counts.items()) or "-"

    page.h(3, "Per task")
    page.table(
        ["task"] + header[:1] + header[2:] + ["failures ideal", "failures field"],
        [
            row([task_name(r["env"]), label(r)], r) + [failures(r["failures"][k]) for k in ("ideal", "field")]
            for r in field_rows["cells"]
        ],
    )


def _timings_section(page: Page, board: list, summaries: dict):
    page.h(2, "Timings (this machine; not reproducible)")
    page.table(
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


# --------------------------------------------------------------------------- the explorer
def cell_family(policy: str) -> tuple[str, bool]:
    """A policy spec's family and whether it is privileged.

    The family is :func:`eval.plots.policy_family`'s (the speed sweep's panels: ``hunt``
    -> ``expert``, ``hover`` and ``random`` -> ``baselines``, ``bc:``/``dagger:``/
    ``recurrent:`` -> ``distilled students``, ``ppo:`` -> ``PPO``, anything else
    ``other``), so that the explorer and the figure beside it group alike.  A policy is
    privileged (it sees ground truth the onboard policies do not) when a token of its
    loader prefix says so: ``ppo-privileged:<zip>``, ``privileged:<zip>``.
    """
    from eval.plots import policy_family

    prefix = policy.partition(":")[0] if ":" in policy else policy
    return policy_family(policy), "privileged" in re.split(r"[-_.]", prefix.lower())


def _number(x, decimals: int | None = None):
    """A finite float for the page's JSON (rounded to ``decimals``), else ``None``."""
    if x is None or isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        return None
    return float(x) if decimals is None else round(float(x), decimals)


def _episode_row(record: dict) -> dict:
    """One episode as the explorer lists it: seed, outcome (``failed`` for an episode that
    did not finish), termination, simulated time [s], minimum clearance [m], error."""
    m = record.get("metrics") or {}
    ok = record.get("status") == "ok"
    return {
        "seed": record["seed"],
        "outcome": (m.get("outcome") if ok else None) or "failed",
        "termination": m.get("termination"),
        "time_s": _number(m.get("duration_s"), _EPISODE_DECIMALS),
        "min_clearance_m": _number(m.get("min_clearance_m"), _EPISODE_DECIMALS),
        "error": None if ok else str(record.get("error") or "")[:_MAX_ERROR_CHARS],
    }


def _rate_entry(summary: dict, key: str) -> dict:
    r = summary["rates"][key]
    ci = None if r["ci"] is None else [_number(v) for v in r["ci"]]
    return {"rate": _number(r["rate"]), "ci": ci, "text": _with_ci(r["rate"], r["ci"])}


def explore_cells(
    board: list,
    summaries: dict,
    episodes: dict | None = None,
    sweep_rows: dict[str, dict[str, list[dict]]] | None = None,
) -> list[dict]:
    """The explorer's rows: the board's cells, then every other cell of ``episodes``.

    :param board: the board's cells, in board order.
    :param summaries: cell -> its summary (a cell without one is summarised from its
        episodes).
    :param episodes: cell -> its episode records (:func:`eval.rollout.run_episode`'s), for
        the board, field and sweep cells alike; ``None``: the board's cells without their
        episodes.
    :param sweep_rows: env -> label -> the success rate at each commanded speed: a cell
        on a sweep shows the speed-sweep figure.
    :returns: ``[{"id", "env", "task", "policy", "label", "family", "privileged", "filter",
        "realism", "speed", "success", "crash", "n", "figures", "episodes"}]``:
        ``success``/``crash`` are ``{"rate", "ci", "text"}``, ``speed`` the commanded
        speed [m/s] (the task's own where the cell does not set one), ``figures`` the
        page's images that show the cell (``success_rates``, ``speed_sweep``), ``episodes``
        :func:`_episode_row`'s rows in seed order.
    """
    episodes = episodes or {}
    sweep_rows = sweep_rows or {}
    on_board = set(board)

    def realism(cell) -> str:
        return str(cell.env_kwargs.get("realism", "ideal"))

    def speed(cell):
        default = TASKS[cell.env].speed if cell.env in TASKS else None
        return _number(cell.env_kwargs.get("speed", default))

    board_realism = {(c.env, c.label): realism(c) for c in board}
    rows = []
    for k, cell in enumerate(dict.fromkeys([*board, *episodes])):
        records = sorted(episodes.get(cell, []), key=lambda r: r["seed"])
        summary = summaries.get(cell) or summarize(records)
        family, privileged = cell_family(cell.policy)
        v = speed(cell)
        sweep_speeds = [q["speed"] for q in sweep_rows.get(cell.env, {}).get(cell.label, [])]
        on_sweep = v is not None and any(abs(v - s) <= _SPEED_TOLERANCE for s in sweep_speeds)
        on_sweep = on_sweep and board_realism.get((cell.env, cell.label)) == realism(cell)
        figures = [name for name, shown in (("success_rates", cell in on_board), ("speed_sweep", on_sweep)) if shown]
        rows.append(
            {
                "id": k,
                "env": cell.env,
                "task": task_name(cell.env),
                "policy": cell.policy,
                "label": row_label(cell),
                "family": family,
                "privileged": privileged,
                "filter": bool(cell.safety_filter),
                "realism": realism(cell),
                "speed": v,
                "success": _rate_entry(summary, "success"),
                "crash": _rate_entry(summary, "crash"),
                "n": summary["episodes"],
                "figures": figures,
                "episodes": [_episode_row(r) for r in records],
            }
        )
    return rows


def _script_json(data) -> str:
    """``data`` as JSON that is safe inside ``<script>``: no ``<``, ``>`` or ``&`` (escaped
    as ``\\u003c`` ..., which JSON reads back as the same characters), no NaN."""
    text = json.dumps(data, allow_nan=False, separators=(",", ":"))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _explore_html(cells: list[dict]) -> str:
    """The explorer: filters, the sortable table, the details panel, its data and script."""
    labels = {"filter-task": "task", "filter-family": "family", "filter-filter": "safety filter"}
    labels.update({"filter-realism": "realism", "filter-speed": "speed [m/s]"})
    selects = "".join(
        f'<label>{labels[sid]} <select id="{sid}" data-key="{key}"><option value="">all</option></select></label>'
        for sid, key in EXPLORE_FILTERS.items()
    )
    head = "".join(
        f'<th id="sort-{key}" data-sort="{key}" title="sort by {html.escape(text)}">{html.escape(text)}</th>'
        for key, text in EXPLORE_COLUMNS.items()
    )
    return (
        '<section id="explore"><h2>Explore</h2>'
        "<p>Every cell the board flew (the board, the field cells and the speed sweep): choose a filter, "
        "click a column header to sort by it (again to reverse), click a row for its episodes and figure.</p>"
        f'<div id="explore-filters">{selects}</div><p id="explore-count"></p>'
        "<noscript><p>The explorer needs JavaScript; the tables below hold the same numbers.</p></noscript>"
        '<div id="explore-main"><div id="explore-rows"><table id="explore-table">'
        f"<thead><tr>{head}</tr></thead><tbody></tbody></table></div>"
        '<div id="cell-details" hidden><h3 id="cell-details-title"></h3><p id="cell-details-summary"></p>'
        '<table id="cell-episodes"><thead><tr><th>seed</th><th>outcome</th><th>termination</th>'
        "<th>time [s]</th><th>min clearance [m]</th><th>error</th></tr></thead><tbody></tbody></table>"
        '<div id="cell-figures"></div></div></div></section>\n'
        f'<script type="application/json" id="board-data">{_script_json({"cells": cells})}</script>\n'
        f"<script>{_EXPLORE_JS}</script>"
    )


#: The explorer's script: vanilla JavaScript, no library, no request.
_EXPLORE_JS = r"""
(function () {
  "use strict";
  var cells = JSON.parse(document.getElementById("board-data").textContent).cells;
  var selects = Array.prototype.slice.call(document.querySelectorAll("#explore-filters select"));
  var headers = Array.prototype.slice.call(document.querySelectorAll("#explore-table th[data-sort]"));
  var tbody = document.querySelector("#explore-table tbody");
  var panel = document.getElementById("cell-details");
  var order = {key: null, dir: 1};
  var selected = null;

  function speedText(s) { return s === null ? "-" : String(s); }
  function fixed(x) { return x === null || x === undefined ? "-" : x.toFixed(2); }
  function family(c) { return c.family + (c.privileged ? " (privileged)" : ""); }
  // The value a filter compares (the option values are the same strings).
  function filterValue(c, key) {
    if (key === "filter") return c.filter ? "on" : "off";
    if (key === "speed") return speedText(c.speed);
    return String(c[key]);
  }
  function sortValue(c, key) {
    if (key === "success" || key === "crash") return c[key].rate;
    if (key === "filter") return c.filter ? 1 : 0;
    if (key === "episodes") return c.n;
    if (key === "policy") return c.label;
    return c[key];
  }
  // Missing values last in either direction.
  function compare(x, y, dir) {
    if (x === y) return 0;
    if (x === null || x === undefined) return 1;
    if (y === null || y === undefined) return -1;
    if (typeof x === "number" && typeof y === "number") return (x - y) * dir;
    return String(x).localeCompare(String(y)) * dir;
  }
  function text(tag, value, cls) {
    var el = document.createElement(tag);
    el.textContent = value;
    if (cls) el.className = cls;
    return el;
  }

  selects.forEach(function (sel) {
    var key = sel.getAttribute("data-key"), seen = {}, values = [];
    cells.forEach(function (c) {
      var v = filterValue(c, key);
      if (!seen[v]) { seen[v] = true; values.push(v); }
    });
    if (key === "speed") values.sort(function (a, b) { return compare(parseFloat(a), parseFloat(b), 1); });
    values.forEach(function (v) {
      var option = text("option", key === "env" ? cells.find(function (c) { return c.env === v; }).task : v);
      option.value = v;
      sel.appendChild(option);
    });
    sel.addEventListener("change", render);
  });

  headers.forEach(function (th) {
    th.addEventListener("click", function () {
      var key = th.getAttribute("data-sort");
      order = {key: key, dir: order.key === key ? -order.dir : 1};
      headers.forEach(function (h) {
        if (h === th) h.setAttribute("aria-sort", order.dir > 0 ? "ascending" : "descending");
        else h.removeAttribute("aria-sort");
      });
      render();
    });
  });

  function render() {
    var shown = cells.filter(function (c) {
      return selects.every(function (sel) {
        return sel.value === "" || filterValue(c, sel.getAttribute("data-key")) === sel.value;
      });
    });
    if (order.key) {
      shown.sort(function (a, b) {
        return compare(sortValue(a, order.key), sortValue(b, order.key), order.dir) || a.id - b.id;
      });
    }
    tbody.textContent = "";
    shown.forEach(function (c) {
      var tr = document.createElement("tr");
      tr.setAttribute("data-cell", c.id);
      tr.tabIndex = 0;
      if (c.id === selected) tr.className = "selected";
      [c.task, c.policy, family(c), c.filter ? "on" : "off", c.realism, speedText(c.speed),
       c.success.text, c.crash.text, String(c.n)].forEach(function (v, k) {
        var td = text("td", v);
        td.setAttribute("data-col", headers[k].getAttribute("data-sort"));
        tr.appendChild(td);
      });
      tbody.appendChild(tr);
    });
    document.getElementById("explore-count").textContent =
      "Showing " + shown.length + " of " + cells.length + " cells.";
  }

  function showDetails(id) {
    var c = cells[id];
    selected = id;
    Array.prototype.forEach.call(tbody.rows, function (tr) {
      tr.className = Number(tr.getAttribute("data-cell")) === id ? "selected" : "";
    });
    document.getElementById("cell-details-title").textContent =
      c.task + ": " + c.label + " (" + c.realism + ", " + speedText(c.speed) + " m/s)";
    document.getElementById("cell-details-summary").textContent =
      c.env + ", " + family(c) + ": success " + c.success.text + ", crash " + c.crash.text + ", " +
      c.n + " episode" + (c.n === 1 ? "" : "s") + ".";
    var body = document.querySelector("#cell-episodes tbody");
    body.textContent = "";
    c.episodes.forEach(function (e) {
      var tr = document.createElement("tr");
      tr.setAttribute("data-seed", e.seed);
      tr.appendChild(text("td", String(e.seed)));
      tr.appendChild(text("td", e.outcome, e.outcome));
      tr.appendChild(text("td", e.termination === null ? "-" : e.termination));
      tr.appendChild(text("td", fixed(e.time_s)));
      tr.appendChild(text("td", fixed(e.min_clearance_m)));
      tr.appendChild(text("td", e.error || ""));
      body.appendChild(tr);
    });
    if (!c.episodes.length) {
      var none = text("td", "The page was written without the episodes.");
      none.colSpan = 6;
      body.appendChild(document.createElement("tr")).appendChild(none);
    }
    var figures = document.getElementById("cell-figures");
    figures.textContent = "";
    c.figures.forEach(function (name) {
      var source = document.getElementById("fig-" + name);
      if (!source) return;
      var img = document.createElement("img");
      img.src = source.src;  // the page's own image, not a copy in the file
      img.alt = source.alt;
      img.setAttribute("data-figure", name);
      figures.appendChild(img);
    });
    if (!figures.childNodes.length) {
      figures.appendChild(text("p", "No figure shows this cell: its section below tables it."));
    }
    panel.hidden = false;
  }

  function open(event) {
    var tr = event.target.closest("tr[data-cell]");
    if (tr) showDetails(Number(tr.getAttribute("data-cell")));
  }
  tbody.addEventListener("click", open);
  tbody.addEventListener("keydown", function (event) { if (event.key === "Enter") open(event); });
  render();
})();
"""


def board_page(
    run: BoardRun,
    board: list,
    summaries: dict,
    overall: list[dict],
    sweep_rows: dict[str, dict[str, list[dict]]],
    table_i: list[dict],
    field_rows: dict | None = None,
    episodes: dict | None = None,
) -> Page:
    """The board laid out on a page.

    :param run: how the board was made.
    :param board: the board's cells, in board order.
    :param summaries: cell -> its summary (board and sweep cells).
    :param overall: per policy label, the success and crash rates over its tasks (tabled
        per set of tasks by :func:`overall_groups`).
    :param sweep_rows: env -> label -> the success rate at each commanded speed.
    :param table_i: the expert's Table I columns beside the paper's, per mission.
    :param field_rows: each board cell beside its ``realism="field"`` cell, per cell and
        per policy (``eval.leaderboard``'s field rows; ``None``: no field section).
    :param episodes: cell -> its episode records, for every cell the board flew (board,
        field and sweep): the explorer's rows and the episodes a click lists
        (:func:`explore_cells`; ``None``: the board's cells, without their episodes).
    """
    page = Page()
    page.h(1, PAGE_TITLE)
    _introduction(page, run)
    page.explore(explore_cells(board, summaries, episodes, sweep_rows))
    _overall_section(page, board, summaries, overall)
    for env in dict.fromkeys(c.env for c in board):
        _task_section(page, env, [c for c in board if c.env == env], summaries)
    if sweep_rows:
        _sweep_section(page, sweep_rows)
    if field_rows:
        _field_section(page, field_rows)
    _table_i_section(page, table_i)
    _timings_section(page, board, summaries)
    return page

"""The leaderboard's page: what :mod:`eval.leaderboard` computed, as Markdown and HTML.

:class:`Page` holds blocks (headings, paragraphs, tables, images) and renders them both
as Markdown (the images written as PNG files beside it) and as one self-contained HTML
file (the images embedded as base64 PNG).  :func:`board_page` lays the board out on a
page: how it was made, the overall rates (one table per set of tasks,
:func:`overall_groups`), one section per task, the speed sweep, the field section (each
cell again under ``realism="field"``, where the board ran it), the expert beside the
paper's Table I, and the timings.

The cells it reads are :class:`eval.leaderboard.Cell` (``env`` and ``label``); their
summaries are :func:`eval.summary.summarize`'s.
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
from eval.summary import fmt_ci, fmt_value

__all__ = ["Page", "BoardRun", "board_page", "overall_groups", "task_name", "wall_text", "PAGE_TITLE"]

PAGE_TITLE = "HUNT Gym leaderboard"
#: Failed episodes listed under a task's tables (the JSON keeps more).
MAX_FAILED_LISTED = 10

_STYLE = (
    "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}"
    "th,td{border:1px solid #ccc;padding:3px 7px;text-align:right}th{background:#f3f3f3}"
    "td:first-child,th:first-child{text-align:left}img{max-width:100%}code{background:#f3f3f3;padding:0 3px}"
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
        self.blocks.append(("img", filename, png, alt))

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
            else:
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
            else:
                data = base64.b64encode(b[2]).decode("ascii")
                body.append(f'<p><img alt="{html.escape(b[3])}" src="data:image/png;base64,{data}"></p>')
        return (
            f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{_STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
        )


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


def _task_section(page: Page, env: str, cells: list, summaries: dict):
    page.h(2, env)
    page.table(_OUTCOME_HEADER, [_outcome_row(c.label, summaries[c]) for c in cells])
    page.table(_FLIGHT_HEADER, [_flight_row(c.label, summaries[c]) for c in cells])
    errors = [(c.label, e) for c in cells for e in summaries[c]["errors"]]
    if errors:
        page.p(
            "Failed episodes: "
            + "; ".join(f"{label}, seed {e['seed']}: {e['error']}" for label, e in errors[:MAX_FAILED_LISTED])
        )


def _sweep_section(page: Page, sweep_rows: dict[str, dict[str, list[dict]]]):
    from eval.plots import plot_speed_sweep, to_png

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


def board_page(
    run: BoardRun,
    board: list,
    summaries: dict,
    overall: list[dict],
    sweep_rows: dict[str, dict[str, list[dict]]],
    table_i: list[dict],
    field_rows: dict | None = None,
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
    """
    page = Page()
    page.h(1, PAGE_TITLE)
    _introduction(page, run)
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

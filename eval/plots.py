"""Figures of the report and the leaderboard (matplotlib, Agg, no pyplot state).

* :func:`plot_episode`: one episode from its trajectory file (``eval.rollout``): the
  top-down path over the scene (trees, buildings, the target's path) coloured by mode,
  speed and heading against ground truth, mode over time, clearance over time.
* :func:`plot_speed_sweep`: success rate against commanded speed, one row of panels per
  task and one panel per policy family (:func:`policy_family`), the expert in each.
* :func:`plot_flown_speed`: the sweep against the cruise speed actually flown, and the
  success at speed (:func:`has_flown_speed`: whether the sweep's records measured it).
* :func:`plot_success_bars`: success, crash and timeout shares per environment and policy.

:func:`to_png` renders a figure to PNG bytes.
"""

from __future__ import annotations

import io
import math
import os
import re

import matplotlib

matplotlib.use("Agg")

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon

from eval.metrics import MOVING_SPEED
from hunt_env.frames import quat_yaw, wrap_angle

__all__ = [
    "has_flown_speed",
    "plot_episode",
    "plot_flown_speed",
    "plot_speed_sweep",
    "plot_success_bars",
    "policy_family",
    "short_label",
    "to_png",
    "MODE_COLOURS",
    "POLICY_FAMILIES",
]

MODE_COLOURS = {"loiter": "#1f77b4", "search": "#1f77b4", "track": "#d62728"}
#: By obstacle kind code (index in hunt_env.scenes.base.OBSTACLE_KINDS): cylinder (trunk),
#: box (building, container), sphere (crown, undergrowth).
_KIND_COLOURS = {0: "#8c6d31", 1: "#7f7f7f", 2: "#2ca02c"}


def to_png(fig: Figure, dpi: int = 110) -> bytes:
    """The figure as PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _wrap_deg(a) -> np.ndarray:
    return np.degrees(wrap_angle(np.asarray(a)))


def _yaw(q_W: np.ndarray) -> np.ndarray:
    return np.array([quat_yaw(q) for q in q_W])


def _obstacle_patches(tr, box) -> tuple[list, list]:
    x0, x1, y0, y1 = box
    patches, colours = [], []
    for kind, p, size, yaw in zip(
        tr["obstacle_kind"], tr["obstacle_position"], tr["obstacle_size"], tr["obstacle_yaw"]
    ):
        reach = np.nanmax(size[:2]) * (1.5 if kind == 1 else 1.0)
        if not (x0 - reach <= p[0] <= x1 + reach and y0 - reach <= p[1] <= y1 + reach):
            continue
        if kind == 1:  # box: half extents, rotated by yaw
            c, s = math.cos(yaw), math.sin(yaw)
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * size[:2]
            corners = corners @ np.array([[c, s], [-s, c]]) + p[:2]
            patches.append(Polygon(corners, closed=True))
        else:  # cylinder (radius, height) or sphere (radius,)
            patches.append(Circle(p[:2], size[0]))
        colours.append(_KIND_COLOURS.get(int(kind), "#7f7f7f"))
    return patches, colours


def _mode_segments(ax, xy: np.ndarray, mode: np.ndarray, **kw) -> None:
    segs = np.stack([xy[:-1], xy[1:]], axis=1)
    colours = [MODE_COLOURS.get(m, "#9467bd") for m in mode[1:]]
    ax.add_collection(LineCollection(segs, colors=colours, **kw))


#: Margin of the top-down view around the flight and the target [m].
MAP_MARGIN_M = 6.0
#: Length of the take-off heading arrow on the map [m].
_HEADING_ARROW_M = 4.0
#: Upper limit of the clearance axis [m] (open scenes would flatten the dips).
_CLEARANCE_AXIS_MAX_M = 15.0
#: Characters of a failed episode's error shown in the title.
_TITLE_ERROR_CHARS = 140


def _map_box(tr: dict, p: np.ndarray, target: np.ndarray) -> tuple[float, float, float, float]:
    """A square ``(x0, x1, y0, y1)`` around the flight, the target's path and the target."""
    pts = [p[:, :2]]
    if "target_path_p_W" in tr:
        pts.append(tr["target_path_p_W"][:, :2])
    if np.isfinite(target).any():
        pts.append(target[np.isfinite(target[:, 0]), :2])
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0) - MAP_MARGIN_M, allp.max(axis=0) + MAP_MARGIN_M
    span = max(hi - lo)
    centre = 0.5 * (lo + hi)
    return (centre[0] - span / 2, centre[0] + span / 2, centre[1] - span / 2, centre[1] + span / 2)


def _map_panel(ax, tr: dict, mode: np.ndarray, start_yaw: float, m: dict) -> None:
    """Top-down view around the flight and the target."""
    p = tr["p_W"]
    target = tr["target_p_W"]
    box = _map_box(tr, p, target)
    patches, colours = _obstacle_patches(tr, box)
    if patches:
        ax.add_collection(PatchCollection(patches, facecolors=colours, edgecolors="none", alpha=0.75, zorder=1))
    _mode_segments(ax, p[:, :2], mode, linewidths=2.2, zorder=3)
    ax.plot(*p[0, :2], marker="^", ms=10, color="k", zorder=4, label="take-off")
    if m.get("outcome") == "crash":
        ax.plot(
            *p[-1, :2], marker="X", ms=12, color="#d62728", mec="k", zorder=5, label=f"crash ({m.get('termination')})"
        )
    if np.isfinite(target).any():
        seen = target[np.isfinite(target[:, 0])]
        ax.plot(seen[:, 0], seen[:, 1], "--", color="#ff7f0e", lw=1.5, zorder=2, label="target path")
        ax.plot(*seen[-1, :2], marker="*", ms=16, color="#ff7f0e", mec="k", zorder=5, label="target")
    heading = np.array([math.cos(start_yaw), math.sin(start_yaw)])
    ax.annotate(
        "",
        xy=p[0, :2] + _HEADING_ARROW_M * heading,
        xytext=p[0, :2],
        arrowprops=dict(arrowstyle="->", color="k"),
        zorder=4,
    )
    ax.plot([], [], color=MODE_COLOURS["loiter"], lw=2.2, label="flight: loiter / search")
    ax.plot([], [], color=MODE_COLOURS["track"], lw=2.2, label="flight: track")
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x_W [m]")
    ax.set_ylabel("y_W [m]")
    ax.set_title("top-down (ground truth); trunks brown, buildings grey, crowns green", fontsize=9)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)


def _speed_panel(ax, tr: dict) -> None:
    """Speed: ground truth, what visual odometry reported, the command."""
    t = tr["t"]
    cmd_speed = float(tr["command"][1]) if "command" in tr else None
    ax.plot(t, np.linalg.norm(tr["v_W"], axis=1), color="k", lw=1.5, label="|v| ground truth")
    ax.plot(t, tr["obs_speed"], color="#1f77b4", lw=0.8, alpha=0.8, label="|v| observed (VO; 0 = dropout)")
    if cmd_speed is not None:
        ax.axhline(cmd_speed, color="#2ca02c", ls="--", lw=1, label=f"loiter command {cmd_speed:g} m/s")
    ax.set_ylabel("speed [m/s]")
    ax.legend(loc="best", fontsize=7, ncols=3)


def _heading_panel(ax, tr: dict, start_yaw: float) -> None:
    """Heading against the take-off heading: true body yaw, course, what the policy saw."""
    t, v = tr["t"], tr["v_W"]
    ax.plot(t, _wrap_deg(_yaw(tr["q_W"]) - start_yaw), color="k", lw=1.5, label="yaw, ground truth")
    ax.plot(t, _wrap_deg(tr["obs_yaw"]), color="#1f77b4", lw=0.8, alpha=0.8, label="yaw observed (q_RB)")
    moving = np.hypot(v[:, 0], v[:, 1]) > MOVING_SPEED
    course = np.where(moving, _wrap_deg(np.arctan2(v[:, 1], v[:, 0]) - start_yaw), np.nan)
    ax.plot(t, course, color="#ff7f0e", lw=0.8, alpha=0.8, label="course (ground truth)")
    ax.axhline(0.0, color="#2ca02c", ls="--", lw=1, label="take-off heading")
    ax.set_ylabel("heading [deg]")
    ax.legend(loc="best", fontsize=7, ncols=2)


def _mode_panel(ax, t: np.ndarray, mode: np.ndarray, phase: np.ndarray) -> None:
    """Mode (policy's, or the task phase) and the task's phase."""
    level = {"loiter": 0, "search": 0, "track": 1}
    ax.step(t, [level.get(x, np.nan) for x in mode], where="post", color="#d62728", lw=1.5, label="policy mode")
    ax.step(
        t, [level.get(x, np.nan) + 0.04 for x in phase], where="post", color="k", lw=0.8, ls=":", label="task phase"
    )
    ax.set_yticks([0, 1], ["loiter / search", "track"])
    ax.set_ylim(-0.3, 1.3)
    ax.legend(loc="best", fontsize=7)


def _clearance_panel(ax, t: np.ndarray, clearance: np.ndarray) -> None:
    """Clearance over time, its minimum marked."""
    ax.plot(t, clearance, color="k", lw=1.2)
    ax.axhline(0.0, color="#d62728", lw=0.8)
    k = int(np.argmin(clearance))
    ax.plot(t[k], clearance[k], "o", color="#d62728", ms=5)
    ax.annotate(
        f"min {clearance[k]:.2f} m", (t[k], clearance[k]), textcoords="offset points", xytext=(5, 6), fontsize=8
    )
    top = min(float(np.nanmax(clearance)) + 0.5, _CLEARANCE_AXIS_MAX_M)
    ax.set_ylim(bottom=min(-0.2, clearance.min() - 0.2), top=top)
    ax.set_ylabel("clearance [m]")
    ax.set_xlabel("t [s]")


def _episode_title(record: dict, m: dict, t_end: float) -> str:
    outcome = m.get("outcome") or record.get("status")
    policy = record["policy"] + (" + filter" if record.get("safety_filter") else "")
    title = f"{record['env']} | {policy} | seed {record['seed']} | {outcome}"
    if m.get("termination") and m.get("termination") != outcome:
        title += f" ({m['termination']})"
    title += f" at t = {t_end:.1f} s"
    if record.get("error"):
        title += f"\n{record['error'][:_TITLE_ERROR_CHARS]}"
    return title


def plot_episode(tr: dict, record: dict) -> Figure:
    """Five panels for one episode.

    :param tr: the arrays of its trajectory file (``eval.rollout`` trace + scene).
    :param record: its episode record (for the title).
    """
    t = tr["t"]
    mode = np.asarray(tr["mode"]).astype(str)
    phase = np.asarray(tr["phase"]).astype(str)
    start_yaw = float(tr["start_yaw"])
    m = record.get("metrics") or {}

    fig = Figure(figsize=(13.5, 8.0), layout="constrained")
    grid = fig.add_gridspec(4, 2, width_ratios=[1.15, 1.0])
    ax_map = fig.add_subplot(grid[:, 0])
    ax_speed = fig.add_subplot(grid[0, 1])
    ax_head = fig.add_subplot(grid[1, 1], sharex=ax_speed)
    ax_mode = fig.add_subplot(grid[2, 1], sharex=ax_speed)
    ax_clear = fig.add_subplot(grid[3, 1], sharex=ax_speed)
    _map_panel(ax_map, tr, mode, start_yaw, m)
    _speed_panel(ax_speed, tr)
    _heading_panel(ax_head, tr, start_yaw)
    _mode_panel(ax_mode, t, mode, phase)
    _clearance_panel(ax_clear, t, tr["clearance"])
    fig.suptitle(_episode_title(record, m, t[-1]), fontsize=11)
    return fig


def short_label(label: str) -> str:
    """A board label for figures: a checkpoint spec by its file name
    (``bc:checkpoints/bc_x.zip + filter`` -> ``bc_x + filter``; a
    ``<name>/model.zip`` by its folder)."""
    spec, plus, rest = label.partition(" + ")
    prefix, colon, path = spec.partition(":")
    if colon and path.endswith(".zip"):
        stem = os.path.splitext(os.path.basename(path))[0]
        if stem == "model" and os.path.dirname(path):
            stem = os.path.basename(os.path.dirname(path))
        spec = stem if stem.startswith(prefix) else f"{prefix}:{stem}"
    return spec + plus + rest


def _policy_styles(labels) -> dict[str, dict]:
    """One colour per policy, solid without the safety filter and dashed with it."""
    colours = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    bases = list(dict.fromkeys(label.removesuffix(" + filter") for label in labels))
    return {
        label: {
            "color": colours[bases.index(label.removesuffix(" + filter")) % len(colours)],
            "ls": "--" if label.endswith(" + filter") else "-",
            "marker": "s" if label.endswith(" + filter") else "o",
        }
        for label in labels
    }


#: The speed sweep's panels, in column order: family -> the leading tokens of the
#: policy names or loader prefixes in it (``dagger:checkpoints/x.zip`` -> ``dagger``).
#: A policy matching none is in ``other``.
POLICY_FAMILIES = {
    "expert": ("hunt",),
    "distilled students": ("bc", "dagger", "recurrent", "student", "distill"),
    "PPO": ("ppo", "recurrentppo"),
    "baselines": ("hover", "random"),
}
_OTHER_FAMILY = "other"
#: The label whose curve every panel of the sweep repeats as its reference.
EXPERT_LABEL = "hunt"
_REFERENCE_STYLE = {"color": "#9e9e9e", "lw": 0.9, "ls": "-", "marker": "o", "ms": 2.5, "zorder": 1}
#: Horizontal offset between policies at one speed [m/s], so equal rates do not hide each other.
_SWEEP_DODGE = 0.05


def policy_family(label: str) -> str:
    """The family of a board label (``POLICY_FAMILIES``), the safety filter ignored:
    ``dagger:checkpoints/dagger_all_ctbr/model.zip + filter`` -> ``distilled students``."""
    spec = label.removesuffix(" + filter")
    prefix = spec.partition(":")[0] if ":" in spec else spec
    token = re.split(r"[-_.]", prefix, maxsplit=1)[0].lower()
    return next((family for family, tokens in POLICY_FAMILIES.items() if token in tokens), _OTHER_FAMILY)


def _sweep_points(points: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speeds, rates and the Wilson interval as error bars, of the points with a rate."""
    pts = [q for q in points if q["rate"] is not None]
    s = np.array([q["speed"] for q in pts], dtype=float)
    r = np.array([q["rate"] for q in pts], dtype=float)
    err = np.array([[q["rate"] - q["ci"][0], q["ci"][1] - q["rate"]] if q["ci"] else [0.0, 0.0] for q in pts])
    return s, r, err.reshape(-1, 2).T


def has_flown_speed(curves: dict[str, dict[str, list[dict]]]) -> bool:
    """Whether any sweep point carries the speed flown (records that measured it)."""
    return any(q.get("flown_mean") is not None for env in curves.values() for pts in env.values() for q in pts)


def plot_flown_speed(curves: dict[str, dict[str, list[dict]]]) -> Figure:
    """The sweep against the speed actually flown: one row per task, two panels.  Left:
    success rate against the cell's mean cruise speed flown (the mean over its episodes
    of ``cruise_speed_mean``, :mod:`eval.metrics`), with the grey diagonal's ticks at the
    commanded speeds for comparison.  Right: success at speed (a success that cruised at
    ``>= 0.9`` of the command for at least half its cruise) against commanded speed, with
    Wilson 95% interval bars.  One colour per policy, dashed with the safety filter; only
    the points that carry the figures are drawn.

    :param curves: ``{env_id: {label: [{"speed", "rate", "ci", "at_speed", "flown_mean"}]}}``.
    """
    envs = [e for e in curves if has_flown_speed({e: curves[e]})] or list(curves)[:1]
    fig = Figure(figsize=(10.5, 3.6 * max(1, len(envs)) + 0.6), layout="constrained")
    axes = fig.subplots(max(1, len(envs)), 2, squeeze=False)
    for (flown_ax, at_ax), env_id in zip(axes, envs):
        env_curves = curves.get(env_id, {})
        styles = _policy_styles(list(env_curves))
        top = 1.0
        for k, (label, pts) in enumerate(env_curves.items()):
            flown = [q for q in pts if q.get("flown_mean") is not None and q["rate"] is not None]
            if flown:
                x = np.array([q["flown_mean"] for q in flown])
                flown_ax.plot(x, [q["rate"] for q in flown], label=short_label(label), ms=4, lw=1.3, **styles[label])
                top = max(top, float(np.max([q["speed"] for q in flown])))
            rated = [q for q in pts if q.get("at_speed")]
            if rated:
                s = np.array([q["speed"] for q in rated]) + (k - (len(env_curves) - 1) / 2) * _SWEEP_DODGE
                r = np.array([q["at_speed"]["rate"] for q in rated])
                err = np.array(
                    [
                        [q["at_speed"]["rate"] - q["at_speed"]["ci"][0], q["at_speed"]["ci"][1] - q["at_speed"]["rate"]]
                        for q in rated
                    ]
                ).T
                at_ax.errorbar(
                    s, r, yerr=err, ms=4, capsize=2, lw=1.3, elinewidth=0.7, label=short_label(label), **styles[label]
                )
        flown_ax.set_xlim(0.0, top * 1.1)
        flown_ax.set_xlabel("mean cruise speed flown [m/s]", fontsize=8)
        at_ax.set_xlabel("commanded speed [m/s]", fontsize=8)
        flown_ax.set_ylabel("success rate", fontsize=8)
        at_ax.set_ylabel("success at speed", fontsize=8)
        flown_ax.set_title(f"{env_id}: success against speed flown", fontsize=9)
        at_ax.set_title(f"{env_id}: success at >= 0.9 x command", fontsize=9)
        for ax in (flown_ax, at_ax):
            ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=8)
        if at_ax.get_legend_handles_labels()[0]:
            at_ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=7, frameon=False)
    fig.suptitle("The sweep against the speed actually flown", fontsize=10)
    return fig


def plot_speed_sweep(curves: dict[str, dict[str, list[dict]]]) -> Figure:
    """Success rate (Wilson 95% interval bars) against commanded speed, as small
    multiples: one row of panels per task, one panel per policy family
    (:func:`policy_family`: expert, distilled students, PPO, baselines, other), each
    panel with its own legend; one colour per policy inside a panel, dashed with the
    safety filter.  The expert's curve (``hunt``, without the filter) is repeated thin
    and grey in every other panel as the reference.

    :param curves: ``{env_id: {label: [{"speed", "rate", "ci"}, ...]}}``.
    """
    envs = list(curves)
    labels = list(dict.fromkeys(label for env in envs for label in curves[env]))
    present = {policy_family(label) for label in labels}
    families = [f for f in (*POLICY_FAMILIES, _OTHER_FAMILY) if f in present] or ["expert"]
    # Legend rows under a panel: its most crowded family on any task.
    crowd = max(
        [1] + [sum(policy_family(lb) == f for lb in curves[e]) + 1 for e in envs for f in families],
    )
    n_rows, n_cols = max(1, len(envs)), len(families)
    fig = Figure(figsize=(3.6 * n_cols + 0.6, (2.9 + 0.15 * crowd) * n_rows + 0.5), layout="constrained")
    axes = fig.subplots(n_rows, n_cols, squeeze=False, sharex=True, sharey=True)
    for row, env_id in zip(axes, envs):
        env_curves = curves[env_id]
        reference = env_curves.get(EXPERT_LABEL)
        for ax, family in zip(row, families):
            members = [lb for lb in env_curves if policy_family(lb) == family]
            styles = _policy_styles(members)
            if reference is not None and family != "expert":
                s, r, _ = _sweep_points(reference)
                ax.plot(s, r, label=f"{EXPERT_LABEL} (reference)", gid="expert-reference", **_REFERENCE_STYLE)
            for k, label in enumerate(members):
                s, r, err = _sweep_points(env_curves[label])
                if not s.size:
                    continue
                s = s + (k - (len(members) - 1) / 2) * _SWEEP_DODGE
                bars = ax.errorbar(
                    s, r, yerr=err, ms=4, capsize=2, lw=1.3, elinewidth=0.7, label=short_label(label), **styles[label]
                )
                bars.lines[0].set_gid(label)
            if not members:
                ax.text(
                    0.5,
                    0.5,
                    f"no {family} policy\non this task",
                    transform=ax.transAxes,
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="#757575",
                )
            ax.set_title(f"{env_id}: {family}", fontsize=9)
            ax.set_xlabel("commanded speed [m/s]", fontsize=8)
            ax.tick_params(labelbottom=True, labelsize=8)
            ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=7, frameon=False)
        row[0].set_ylabel("success rate")
    fig.suptitle("Success against commanded speed (Wilson 95% CI); grey: the expert without the filter", fontsize=10)
    return fig


_OUTCOME_COLOURS = {"success": "#2ca02c", "crash": "#d62728", "timeout / failed": "#bdbdbd"}


def plot_success_bars(cells: list[dict]) -> Figure:
    """Outcome shares, one panel per environment with a horizontal bar per policy that
    ran there: success (green), crash (red), timeout or failed (grey).

    :param cells: ``[{"env", "label", "success", "crash"}]`` (rates in [0, 1]).
    """
    envs = list(dict.fromkeys(c["env"] for c in cells))
    rows = {e: [c for c in cells if c["env"] == e] for e in envs}
    heights = [max(1, len(rows[e])) for e in envs]
    fig = Figure(figsize=(7.5, 0.9 * len(envs) + 0.24 * sum(heights)), layout="constrained")
    axes = fig.subplots(max(1, len(envs)), 1, squeeze=False, sharex=True, height_ratios=heights or None)[:, 0]
    for ax, env_id in zip(axes, envs):
        y = np.arange(len(rows[env_id]))[::-1]
        succ = np.array([c.get("success") or 0.0 for c in rows[env_id]])
        crash = np.array([c.get("crash") or 0.0 for c in rows[env_id]])
        rest = np.clip(1.0 - succ - crash, 0.0, 1.0)
        left = np.zeros_like(succ)
        for share, name in ((succ, "success"), (crash, "crash"), (rest, "timeout / failed")):
            ax.barh(y, share, 0.8, left=left, color=_OUTCOME_COLOURS[name], label=name)
            left = left + share
        for yi, si in zip(y, succ):
            ax.text(0.01, yi, f"{si:.2f}", va="center", ha="left", fontsize=7)
        ax.set_yticks(y, [short_label(c["label"]) for c in rows[env_id]], fontsize=8)
        ax.set_title(env_id, fontsize=9, loc="left")
        ax.set_xlim(0, 1)
        ax.grid(axis="x", alpha=0.3)
    axes[-1].set_xlabel("share of episodes")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside upper center", ncols=3, fontsize=8, frameon=False)
    return fig

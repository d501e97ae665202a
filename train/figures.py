"""The distillation figures from ``train.student`` histories: validation success against
the number of expert episodes (a data-efficiency curve), one line per label; or one run's
validation success per task against its DAgger rounds (``--rounds``).

::

    python -m train.figures --curve "recurrent=runs/a_history.json+runs/b_history.json" \
        --reference "expert=1.0" --env HuntForest-v0 --out docs/students_data_efficiency.png
    python -m train.figures --rounds checkpoints/dagger_all_velocity/history.json \
        --out docs/students_rounds.png
    python -m train.figures --ppo "long=checkpoints/ppo_traverse_ctbr_long,fine-tune=checkpoints/ppo_ft_forest_ctbr" \
        --bin 50000 --out runs/ppo_curves.png

``--curve`` is a comma-separated list of ``label=history+history+...``; a history's point is its selected
round's validation success on ``--env`` (Wilson 95 % interval) at its expert-episode
count for that task.  ``--reference label=success`` draws a horizontal line (the expert).
``--rounds`` plots every task's validation success and their mean at each round of one
history, the selected round marked, and the expert's share of the round's flown steps.
``--ppo`` compares ``train.ppo`` runs (``label=run folder``): the success and crash
rates of their training episodes in bins of ``--bin`` steps
(:func:`train.ppo.binned_episodes` of each folder's ``episodes.csv``), and, where the
folder has a ``curriculum.csv``, the forest density of its curriculum levels.  With
``--x flight`` the axis is hours of simulated flight instead (each run's steps over its
control rate, ``ctrl_freq`` of its ``config.json``'s ``env_kwargs``, else the
environments' default) and ``--bin`` is in seconds of flight, so runs at different
control rates compare on the experience they had::

    python -m train.figures --ppo "50 Hz=runs/ppo_50hz,10 Hz=runs/ppo_10hz" \
        --x flight --bin 2000 --out runs/rate_50_vs_10.png
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from eval.io import write_bytes_atomic
from eval.stats import wilson_interval
from hunt_env.cli import parse_args

__all__ = [
    "Args",
    "curve_points",
    "plot_data_efficiency",
    "round_series",
    "plot_rounds",
    "run_ctrl_freq",
    "ppo_series",
    "plot_ppo",
    "main",
]


#: ``--x``: the PPO figure's axis.
PPO_AXES = ("steps", "flight")


@dataclass
class Args:
    curve: tuple[str, ...] = ()
    """label=history.json+history.json+..., comma-separated curves"""
    env: str = "HuntForest-v0"
    """the task whose validation success is plotted"""
    reference: tuple[str, ...] = ()
    """label=success: a horizontal reference line (e.g. the expert on the same seeds)"""
    rounds: str | None = None
    """one train.student history.json: validation success per task against its rounds"""
    ppo: tuple[str, ...] = ()
    """label=train.ppo run folder, comma-separated: training success and crash rates"""
    bin: int = 50_000
    """with --ppo: environment steps per bin (seconds of flight with --x flight)"""
    x: str = "steps"
    """with --ppo: the x axis, steps or flight (hours of simulated flight)"""
    out: str = "students_data_efficiency.png"
    """the PNG written"""

    def __post_init__(self):
        if sum(map(bool, (self.rounds, self.curve, self.ppo))) != 1:
            raise ValueError("give one of --curve (data efficiency), --rounds (one run's rounds) or --ppo (PPO runs)")
        for c in self.curve + self.reference + self.ppo:
            if "=" not in c:
                raise ValueError(f"--curve / --reference / --ppo entries are label=value, got {c!r}")
        if self.bin < 1:
            raise ValueError(f"--bin must be >= 1, got {self.bin!r}")
        if self.x not in PPO_AXES:
            raise ValueError(f"--x must be one of {PPO_AXES}, got {self.x!r}")


def curve_points(histories: list[str], env: str) -> list[tuple[int, float, tuple[float, float] | None]]:
    """``(expert episodes, success, Wilson interval)`` per history, sorted by episodes."""
    points = []
    for path in histories:
        with open(path) as fh:
            h = json.load(fh)
        rnd = h["rounds"][h.get("selected_round", -1)] if "selected_round" in h else h["rounds"][-1]
        task = (rnd.get("validation") or {}).get("tasks", {}).get(env)
        if task is None:
            raise SystemExit(f"{path}: no validation on {env}")
        n = int(task["episodes"])
        k = round(task["success_rate"] * n)
        points.append((int(h["expert_episodes"][env]), task["success_rate"], wilson_interval(k, n)))
    return sorted(points)


def plot_data_efficiency(curves: dict[str, list], env: str, references: dict[str, float]):
    """The figure: success against expert episodes (log x), one line per curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    for label, pts in curves.items():
        x = [p[0] for p in pts]
        y = [p[1] for p in pts]
        lo = [p[1] - p[2][0] if p[2] else 0.0 for p in pts]
        hi = [p[2][1] - p[1] if p[2] else 0.0 for p in pts]
        ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3, label=label)
    for label, value in references.items():
        ax.axhline(value, color="0.4", lw=1.0, ls="--", label=label)
    ax.set_xscale("log")
    xs = sorted({p[0] for pts in curves.values() for p in pts})
    ax.set_xticks(xs, [str(x) for x in xs])
    ax.minorticks_off()
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("expert episodes")
    ax.set_ylabel("validation success")
    ax.set_title(f"{env}: success against expert data (95 % Wilson intervals)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


def round_series(path: str) -> dict:
    """One history's validated rounds: ``{"round": [...], "mean": [...], "tasks": {env:
    [...]}, "expert_share": [...] (None where the round flew no DAgger episodes),
    "selected": round or None}``."""
    with open(path) as fh:
        h = json.load(fh)
    rounds = [r for r in h.get("rounds", []) if r.get("validation")]
    if not rounds:
        raise SystemExit(f"{path}: no validated rounds (a train.student history.json with --val-episodes > 0)")
    envs = list(rounds[0]["validation"]["tasks"])
    return {
        "round": [int(r["round"]) for r in rounds],
        "mean": [float(r["validation"]["mean_success"]) for r in rounds],
        "tasks": {e: [r["validation"]["tasks"].get(e, {}).get("success_rate") for r in rounds] for e in envs},
        "expert_share": [r.get("expert_share") for r in rounds],
        "selected": h.get("selected_round"),
    }


def plot_rounds(series: dict, title: str = "validation success over the DAgger rounds"):
    """The figure of :func:`round_series`: one line per task, the mean bold, the expert's
    share of the flown steps dashed, the selected round a vertical line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.board_page import task_name

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    x = series["round"]
    for env, ys in series["tasks"].items():
        ax.plot(x, [float("nan") if y is None else y for y in ys], marker="o", ms=3, lw=1.0, label=task_name(env))
    ax.plot(x, series["mean"], color="k", lw=2.2, marker="o", label="mean over tasks")
    share = [float("nan") if s is None else s for s in series["expert_share"]]
    ax.plot(x, share, color="0.5", ls="--", lw=1.2, label="expert's share of flown steps")
    if series["selected"] is not None:
        ax.axvline(series["selected"], color="0.3", lw=0.8, ls=":", label=f"selected (round {series['selected']})")
    ax.set_xticks(x)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("DAgger round (0: behaviour cloning)")
    ax.set_ylabel("validation success")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return fig


def run_ctrl_freq(folder: str) -> float:
    """The control rate [Hz] a ``train.ppo`` run trained at: ``ctrl_freq`` of its
    ``config.json``'s ``env_kwargs``, else the environments' default."""
    import os

    from hunt_env.env import DEFAULT_CTRL_FREQ as default

    path = os.path.join(folder, "config.json")
    if not os.path.exists(path):
        return default
    with open(path) as fh:
        return float((json.load(fh).get("env_kwargs") or {}).get("ctrl_freq", default))


def ppo_series(folder: str, bin_steps: int, x: str = "steps") -> dict:
    """One ``train.ppo`` run folder: ``{"bins": binned episodes, "curriculum": [(x,
    density), ...] or None, "x": [bin ends]}``.  ``x="flight"``: ``bin_steps`` is in
    seconds of flight (converted with :func:`run_ctrl_freq`) and the bin ends and
    curriculum steps are hours of flight."""
    import csv
    import os

    from train.ppo import binned_episodes

    if x not in PPO_AXES:
        raise ValueError(f"x must be one of {PPO_AXES}, got {x!r}")
    episodes = os.path.join(folder, "episodes.csv")
    if not os.path.exists(episodes):
        raise SystemExit(f"{folder}: no episodes.csv (a train.ppo output folder)")
    per_step = 1.0  # x per step
    if x == "flight":
        ctrl_freq = run_ctrl_freq(folder)
        bin_steps, per_step = max(1, round(bin_steps * ctrl_freq)), 1.0 / (3600.0 * ctrl_freq)
    levels = None
    path = os.path.join(folder, "curriculum.csv")
    if os.path.exists(path):
        with open(path) as fh:
            levels = [(int(r["timesteps"]) * per_step, float(r["density"])) for r in csv.DictReader(fh)]
    bins = binned_episodes(episodes, bin_steps)
    return {"bins": bins, "curriculum": levels, "x": [b["timesteps"] * per_step for b in bins]}


def plot_ppo(runs: dict[str, dict], title: str = "PPO training episodes", x: str = "steps"):
    """The figure of :func:`ppo_series` per label: success (solid) and crash rate
    (dotted) against steps (``x="flight"``: hours of flight); below, each curriculum's
    density."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_levels = any(r["curriculum"] for r in runs.values())
    fig, axes = plt.subplots(
        2 if with_levels else 1, 1, figsize=(7.0, 5.0 if with_levels else 3.6), sharex=True, squeeze=False,
        gridspec_kw={"height_ratios": [3, 1]} if with_levels else None,
    )  # fmt: skip
    ax = axes[0, 0]
    for label, run in runs.items():
        t = run["x"]
        (line,) = ax.plot(t, [b["success_rate"] for b in run["bins"]], lw=1.8, label=f"{label}: success")
        crash = [b["crash_rate"] for b in run["bins"]]
        ax.plot(t, crash, lw=1.0, ls=":", color=line.get_color(), label=f"{label}: crash")
        if with_levels and run["curriculum"]:
            end = t[-1] if t else 0
            steps = [s for s, _ in run["curriculum"]] + [end]
            dens = [d for _, d in run["curriculum"]]
            axes[1, 0].step(steps, dens + dens[-1:], where="post", color=line.get_color(), label=label)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("rate per bin")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    if with_levels:
        axes[1, 0].set_ylabel("forest density\n[trees/m^2]")
        axes[1, 0].grid(alpha=0.3)
    axes[-1, 0].set_xlabel("hours of simulated flight" if x == "flight" else "environment steps")
    fig.tight_layout()
    return fig


def main(argv=None) -> str:
    from eval.plots import to_png

    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.figures")
    if args.rounds:
        write_bytes_atomic(args.out, to_png(plot_rounds(round_series(args.rounds))))
        print(args.out)
        return args.out
    if args.ppo:
        runs = {label: ppo_series(folder, args.bin, args.x) for label, folder in (e.split("=", 1) for e in args.ppo)}
        write_bytes_atomic(args.out, to_png(plot_ppo(runs, x=args.x)))
        print(args.out)
        return args.out
    curves = {}
    for entry in args.curve:
        label, paths = entry.split("=", 1)
        curves[label] = curve_points(paths.split("+"), args.env)
    references = {k: float(v) for k, v in (r.split("=", 1) for r in args.reference)}
    write_bytes_atomic(args.out, to_png(plot_data_efficiency(curves, args.env, references)))
    print(args.out)
    return args.out


if __name__ == "__main__":
    main()

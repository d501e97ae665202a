"""Turn a run of ``eval.run`` into per-episode plots, and the board into the README's
results and the model cards (``--readme``, ``--model-cards``: :mod:`eval.release`).

Usage::

    python -m eval.report --readme --model-cards            # README results and model cards, from the board
    python -m eval.report runs/forest-hunt                 # every episode, into runs/forest-hunt/plots/
    python -m eval.report runs/forest-hunt --seeds 2000000,2000003 --out /tmp/plots

One PNG per episode (``seed-<seed>.png``): the top-down trajectory over the scene (trees,
buildings, the target and its path), coloured by mode; speed and heading against ground
truth (and what the policy observed); the policy's mode (loiter/track; the task phase
for policies without a ``mode``) over time; clearance over time.  It reads
``episodes.jsonl`` and the ``trajectories/*.npz`` written with ``--save-trajectories``
(the default).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import numpy as np

from eval.io import read_jsonl, write_bytes_atomic
from hunt_env.cli import parse_args
from hunt_env.validation import check_at_least

__all__ = ["Args", "main", "report"]


@dataclass
class Args:
    run: str
    """a run directory written by eval.run (holds episodes.jsonl)"""
    out: str | None = None
    """where to write the PNGs (default: <run>/plots)"""
    seeds: tuple[int, ...] = ()
    """only these seeds, comma-separated (default: every episode)"""
    max_episodes: int = 50
    """plot at most this many episodes (in seed order)"""
    dpi: int = 110
    """resolution of the PNGs"""

    def __post_init__(self):
        check_at_least("--max-episodes", self.max_episodes, 1)
        if self.out is None:
            self.out = os.path.join(self.run, "plots")


def report(args: Args) -> list[str]:
    """Write the plots; return their paths."""
    from eval.plots import plot_episode, to_png

    jsonl = os.path.join(args.run, "episodes.jsonl")
    if not os.path.exists(jsonl):
        raise SystemExit(f"eval.report: {args.run} holds no episodes.jsonl (is it an eval.run output directory?)")
    records = sorted(read_jsonl(jsonl), key=lambda r: r["seed"])
    if args.seeds:
        missing = sorted(set(args.seeds) - {r["seed"] for r in records})
        if missing:
            raise SystemExit(f"eval.report: seeds {missing} are not in {jsonl}")
        records = [r for r in records if r["seed"] in set(args.seeds)]
    with_traj = [r for r in records if r.get("trajectory_file")]
    if not with_traj:
        raise SystemExit(
            f"eval.report: no episode in {jsonl} has a trajectory file (run eval.run with --save-trajectories)"
        )
    written = []
    for record in with_traj[: args.max_episodes]:
        path = os.path.join(args.run, record["trajectory_file"])
        if not os.path.exists(path):
            print(f"eval.report: seed {record['seed']}: {path} is missing, skipped", file=sys.stderr)
            continue
        with np.load(path, allow_pickle=False) as data:
            tr = {k: data[k] for k in data.files}
        png = os.path.join(args.out, f"seed-{record['seed']}.png")
        write_bytes_atomic(png, to_png(plot_episode(tr, record), dpi=args.dpi))
        written.append(png)
    skipped = len(with_traj) - args.max_episodes
    print(
        f"wrote {len(written)} plots to {args.out}"
        + (f" ({skipped} more episodes: raise --max-episodes)" if skipped > 0 else "")
    )
    return written


def publish(argv: list[str]) -> list[str]:
    """``--readme`` / ``--model-cards``: write the README's results block and the shipped
    policies' model cards from the board (:mod:`eval.release`); return what was written."""
    import argparse

    from eval import release

    parser = argparse.ArgumentParser(prog="python -m eval.report", description=release.__doc__.split("\n")[0])
    parser.add_argument("--readme", action="store_true", help="rewrite README.md's results block from the board")
    parser.add_argument("--model-cards", action="store_true", help="write checkpoints/<name>/README.md")
    parser.add_argument("--board", default=release.BOARD_JSON, help="the board's leaderboard.json")
    parser.add_argument("--readme-path", default="README.md", help="the README to rewrite")
    parser.add_argument("--checkpoints", default="checkpoints", help="the folder of shipped policies")
    args = parser.parse_args(argv)
    written = []
    try:
        if args.readme and release.update_readme(args.readme_path, args.board):
            written.append(args.readme_path)
        if args.model_cards:
            written += release.write_model_cards(args.board, args.checkpoints)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"eval.report: {exc}") from None
    print(f"eval.report: wrote {', '.join(written) if written else 'nothing (already current)'}")
    return written


def main(argv=None) -> list[str]:
    """Entry point of ``python -m eval.report`` (``argv`` for tests)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if {"--readme", "--model-cards"} & set(argv):
        return publish(argv)
    return report(parse_args(Args, argv, description=__doc__, prog="python -m eval.report"))


if __name__ == "__main__":
    main(sys.argv[1:])

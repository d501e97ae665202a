"""The policies a leaderboard runs: the baselines and the checkpoints shipped in a folder.

An :class:`Entry` is one policy of the board: its ``policies.load`` spec, the tasks it
runs on and the ``gym.make`` keywords it cannot run without.  :func:`discover_policies`
finds them (the default board), :func:`entry_for` makes one from a ``--policies`` spec.
"""

from __future__ import annotations

import glob
import os
import re
import sys
from dataclasses import dataclass, field

__all__ = [
    "BASELINES",
    "INTERFACE_KWARGS",
    "STRESS_FOLDER",
    "Entry",
    "checkpoint_interface",
    "discover_policies",
    "entry_for",
    "interface_kwargs",
]

BASELINES = ("hunt", "hover", "random")


@dataclass(frozen=True)
class Entry:
    """One policy of the board: its spec, the environments it runs on (``None``: every
    one) and the ``gym.make`` keywords of its interface (a checkpoint's action type and
    rates)."""

    spec: str
    envs: tuple[str, ...] | None = None
    env_kwargs: dict = field(default_factory=dict)


#: The folder under the checkpoints of the stress suite's learned adversaries (not board entries).
STRESS_FOLDER = "stress"


def discover_policies(checkpoints: str) -> list[Entry]:
    """``hunt``, ``hover``, ``random`` and every shipped checkpoint with a loader.

    A checkpoint is a ``.zip`` under ``checkpoints`` whose first folder or file name has a
    registered loader prefix (``policies.LOADERS``) as its leading token (``dagger/x.zip``,
    ``dagger-forest.zip``, ``ppo_ft_forest_ctbr/model.zip``).  Its metadata
    (``policies.learned.read_meta``, no torch needed) restricts it to the environment it
    was trained on (``env_ids`` of a multi-task student) and gives the ``action_type``
    its cells are made with; a plain SB3 zip without metadata runs where an environment
    id appears in its path, else everywhere.  The intermediate checkpoints of a
    ``train.ppo`` run folder (``ppo_x/checkpoints/*.zip``) are not entries: its
    ``model.zip`` is.  Nothing under ``checkpoints/stress/`` (:data:`STRESS_FOLDER`: the
    stress suite's learned adversaries, flown by ``eval.stress``) is an entry.
    Its interface keywords (:data:`INTERFACE_KWARGS`: action type, rates) are carried
    over; the task-defining ones are not: the board scores every policy on the same tasks.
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
        if len(parts) >= 3 and parts[-2] == "checkpoints":  # a run's intermediate checkpoints
            continue
        if parts[0] == STRESS_FOLDER:  # the stress suite's learned adversaries: not board entries
            continue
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
        if meta.get("env_ids"):  # a multi-task student: the tasks it was trained on
            envs = tuple(e for e in meta["env_ids"] if e in hunt_env.ENV_IDS)
        elif meta.get("env_id") in hunt_env.ENV_IDS:
            envs = (meta["env_id"],)
        else:
            envs = tuple(e for e in hunt_env.ENV_IDS if e in rel) or None
        found.append(Entry(f"{prefix}:{path}", envs, interface_kwargs(meta)))
    return found


#: The ``gym.make`` keywords that define a policy's interface (what it sees, how often,
#: and what its actions mean).  A checkpoint trained with any of them flies with them on
#: every board and in ``eval.run``; the task-defining keywords (``speed``, ``density``,
#: ``realism``, ...) are not carried over: the board scores every policy on the same tasks.
INTERFACE_KWARGS = ("action_type", "ctrl_freq", "physics_freq", "depth", "depth_resolution", "depth_rate")


def interface_kwargs(meta: dict) -> dict:
    """The interface keywords (:data:`INTERFACE_KWARGS`) a checkpoint was trained with,
    from its metadata (``env_kwargs``; an older zip's ``action_type`` alone), without
    those at their defaults' ``action_type="thrusts"``."""
    trained = dict(meta.get("env_kwargs") or {})
    trained.setdefault("action_type", meta.get("action_type", "thrusts"))
    out = {k: trained[k] for k in INTERFACE_KWARGS if k in trained}
    if out.get("action_type") == "thrusts":
        del out["action_type"]
    return out


def checkpoint_interface(spec: str) -> dict:
    """:func:`interface_kwargs` of the checkpoint a ``<prefix>:<file.zip>`` policy spec
    loads (``{}`` for a built-in policy or a plain SB3 zip)."""
    import policies
    from policies.learned import read_meta

    prefix, _, arg = spec.partition(":")
    if prefix in policies.LOADERS and arg.endswith(".zip") and os.path.isfile(arg):
        return interface_kwargs(read_meta(arg) or {})
    return {}


def entry_for(spec: str) -> Entry:
    """A ``--policies`` spec as an :class:`Entry` on every environment, with the keywords
    its checkpoint needs when it names one (``bc:checkpoints/bc_traverse_ctbr/model.zip``)."""
    import policies
    from policies.learned import CheckpointError, read_meta

    prefix, _, arg = spec.partition(":")
    if prefix in policies.LOADERS and arg.endswith(".zip") and os.path.isfile(arg):
        try:
            return Entry(spec, None, interface_kwargs(read_meta(arg) or {}))
        except CheckpointError as exc:
            raise SystemExit(f"eval.leaderboard: --policies {spec!r}: {exc}") from None
    return Entry(spec)

"""The command-line options every evaluation command shares.

``eval.run`` and ``eval.leaderboard`` derive their ``Args`` from :class:`EvalOptions`:
where episodes run (:class:`eval.rollout.RolloutOptions`), and which seeds, keywords,
filter and output folder they use.  Each command sets its own defaults and help text for
``suite``, ``episodes``, ``out`` and ``safety_filter`` by declaring the field again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from eval.rollout import RolloutOptions
from hunt_env.validation import check_at_least, check_choice

__all__ = ["EvalOptions"]


@dataclass
class EvalOptions(RolloutOptions):
    """Options shared by ``eval.run`` and ``eval.leaderboard`` (checked in one place)."""

    suite: str = ""
    """seed suite"""
    episodes: int | None = None
    """episodes (seeds) per measurement"""
    out: str | None = None
    """output directory"""
    env_kwargs: dict = field(default_factory=dict)
    """gym.make keywords of every episode as a JSON object, e.g. '{"time_limit": 5}'"""
    safety_filter: bool = False
    """wrap the policy in the CBF safety filter"""
    resume: bool = False
    """continue the run in --out, reusing the episodes already in its episodes.jsonl"""

    #: The names ``--suite`` accepts.
    SUITE_NAMES: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        super().__post_init__()
        check_choice("--suite", self.suite, self.SUITE_NAMES)
        if self.episodes is not None:
            check_at_least("--episodes", self.episodes, 1)

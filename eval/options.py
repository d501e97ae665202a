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
        if self.suite not in self.SUITE_NAMES:
            raise ValueError(f"--suite must be one of {self.SUITE_NAMES}, got {self.suite!r}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes!r}")

"""Seed suites: disjoint ``train``, ``validation`` and ``test`` ranges, defined only here.

An episode's scene, target path and sensor noise all follow from ``env.reset(seed=s)``,
so a seed *is* an episode.  Training (PPO rollouts, expert data collection, DAgger) draws
from ``train``; model selection from ``validation``; the leaderboard and reported
figures use ``test`` only, seeds nobody trained or tuned on.

=============  ===========================  =========
suite          seeds                        size
=============  ===========================  =========
``train``      ``[0, 1_000_000)``           1 000 000
``validation`` ``[1_000_000, 1_100_000)``     100 000
``test``       ``[2_000_000, 2_100_000)``     100 000
=============  ===========================  =========

Training entry points call :func:`training_seeds` (or :func:`check_training_seeds` on
seeds they were given), which refuse ``test`` seeds.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["SeedSuite", "SUITES", "suite_seeds", "suite_of", "training_seeds", "check_training_seeds"]


@dataclass(frozen=True)
class SeedSuite:
    """A half-open range of episode seeds ``[start, stop)``.

    :param name: ``train``, ``validation`` or ``test``.
    :param start: first seed.
    :param stop: one past the last seed.
    """

    name: str
    start: int
    stop: int

    def __post_init__(self):
        if not 0 <= self.start < self.stop:
            raise ValueError(f"SeedSuite {self.name!r} needs 0 <= start < stop, got [{self.start}, {self.stop})")

    def __len__(self) -> int:
        return self.stop - self.start

    def __contains__(self, seed: object) -> bool:
        return isinstance(seed, numbers.Integral) and self.start <= int(seed) < self.stop

    def seeds(self, n: int, offset: int = 0) -> list[int]:
        """The ``n`` seeds starting ``offset`` into the suite.

        :raises ValueError: if the request runs past the end of the suite.
        """
        if n < 0 or offset < 0:
            raise ValueError(f"n and offset must be >= 0, got n={n!r}, offset={offset!r}")
        if offset + n > len(self):
            raise ValueError(f"suite {self.name!r} has {len(self)} seeds; asked for {n} from offset {offset}")
        return list(range(self.start + offset, self.start + offset + n))


SUITES: dict[str, SeedSuite] = {
    "train": SeedSuite("train", 0, 1_000_000),
    "validation": SeedSuite("validation", 1_000_000, 1_100_000),
    "test": SeedSuite("test", 2_000_000, 2_100_000),
}


def _suite(name: str) -> SeedSuite:
    if name not in SUITES:
        raise ValueError(f"seed suite must be one of {tuple(SUITES)}, got {name!r}")
    return SUITES[name]


def suite_seeds(suite: str, n: int, offset: int = 0) -> list[int]:
    """The first ``n`` seeds (after ``offset``) of ``suite`` (``train``, ``validation``, ``test``)."""
    return _suite(suite).seeds(n, offset)


def suite_of(seed: int) -> str | None:
    """The suite a seed belongs to, or ``None`` for a seed outside every suite."""
    for s in SUITES.values():
        if seed in s:
            return s.name
    return None


def check_training_seeds(seeds: Iterable[int], caller: str = "training") -> list[int]:
    """Return ``seeds`` as a list, refusing any held-out ``test`` seed.

    :param seeds: the seeds a training command is about to use.
    :param caller: named in the error message (e.g. ``"train.ppo"``).
    :raises ValueError: if any seed is in the ``test`` suite.
    """
    seeds = [int(s) for s in seeds]
    held_out = [s for s in seeds if s in SUITES["test"]]
    if held_out:
        shown = ", ".join(map(str, held_out[:5])) + (", ..." if len(held_out) > 5 else "")
        t = SUITES["test"]
        raise ValueError(
            f"{caller} may not use test seeds (the held-out suite [{t.start}, {t.stop})); got {len(held_out)}: {shown}"
        )
    return seeds


def training_seeds(n: int, suite: str = "train", offset: int = 0, caller: str = "training") -> list[int]:
    """Seeds for a training caller: ``train`` (default) or ``validation``, never ``test``.

    :raises ValueError: for ``suite="test"``.
    """
    if suite == "test":
        raise ValueError(f"{caller} may not draw from the held-out 'test' suite; use 'train' or 'validation'")
    return check_training_seeds(suite_seeds(suite, n, offset), caller)

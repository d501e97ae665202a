"""A training curriculum: forest density and commanded speed follow the success rate.

:class:`CurriculumLevels` is the level logic alone, with no training library: fed the
outcome of every finished episode flown at the current level, it says when to move.
:class:`CurriculumCallback` (a stable-baselines3 callback) and
:class:`train.rllib_ppo.HuntCallbacks` (an RLlib callback) each wire it to their
environments.  The callback keeps the outcome of the last
``window`` finished training episodes (``info["termination"] == "success"``).  When the
window is full and its success rate reaches ``promote`` the environments move one level
up (denser forest, faster loiter); when it falls below ``demote`` they move one level
down.  Each move clears the window, and episodes already in flight when the level
changed are left out of the next window (they began at the old level).

A level is ``(density, speed)``: trees per m^2 and the commanded loiter speed [m/s],
applied to every environment with ``venv.env_method("set_curriculum", ...)``
(:meth:`hunt_env.env.HuntEnv.set_curriculum`; DummyVecEnv, SubprocVecEnv and through
VecNormalize), so each environment flies the new level from its next episode on.
Density applies to forest scenes only (HuntForest-v0, HuntTraverse-v0): on the other
tasks only the speed changes, with levels whose density is ``None``
(:meth:`CurriculumConfig.speeds_only`); density levels on a non-forest environment are
refused before any worker sees them.

Logged every rollout (``self.logger``): ``curriculum/level``, ``curriculum/density``,
``curriculum/speed``, ``curriculum/window_success`` and ``curriculum/window_episodes``.
With ``csv_path`` the start and every change are appended to a CSV (``timesteps, level,
density, speed, success``; ``success`` is the window's rate that caused the change, empty
on the start row).  ``python -m train.ppo --curriculum`` wires it in.
"""

from __future__ import annotations

import csv
import os
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from hunt_env.tasks import check_setpoint
from hunt_env.validation import check_at_least, check_in_range

__all__ = ["CurriculumConfig", "CurriculumLevels", "CurriculumCallback", "DEFAULT_LEVELS", "CSV_COLUMNS"]

#: ``(density [trees/m^2], speed [m/s])`` from easy to hard: a sparse forest at 1 m/s up
#: to HuntTraverse-v0's density (1 / 2.75^2 = 0.132) at 4 m/s; level 2 is about
#: HuntForest-v0's own task (1 / 3.5^2 = 0.082 trees/m^2, 2 m/s).
DEFAULT_LEVELS = ((0.02, 1.0), (0.05, 1.5), (0.08, 2.0), (0.105, 3.0), (0.13, 4.0))

#: Columns of the curriculum CSV.
CSV_COLUMNS = ("timesteps", "level", "density", "speed", "success")


@dataclass(frozen=True)
class CurriculumConfig:
    """Levels and thresholds of a curriculum.

    :param levels: ``(density, speed)`` pairs from easy to hard: trees per m^2 (checked as
        the forest generator checks it) or ``None`` for every level (speed only: any
        task), and the commanded loiter speed [m/s] (checked as the ``speed`` keyword);
        neither may decrease from one level to the next, and consecutive levels differ.
    :param promote: move up one level when the window's success rate is at least this.
    :param demote: move down one level when it is below this (``0 <= demote < promote <= 1``).
    :param window: finished episodes per decision; the rate is taken over a full window.
    :param start_level: index into ``levels`` of the first level.
    """

    levels: tuple[tuple[float | None, float], ...] = DEFAULT_LEVELS
    promote: float = 0.7
    demote: float = 0.3
    window: int = 50
    start_level: int = 0

    def __post_init__(self):
        from hunt_env.scenes.forest import ForestConfig

        if len(self.levels) < 1:
            raise ValueError("CurriculumConfig.levels must hold at least one (density, speed) level, got ()")
        levels = []
        for i, level in enumerate(self.levels):
            where = f"CurriculumConfig.levels[{i}]"
            if not (isinstance(level, (tuple, list)) and len(level) == 2):
                raise ValueError(f"{where} must be a (density, speed) pair, got {level!r}")
            density, speed = level
            try:
                speed = check_setpoint("speed", speed)
                if density is not None:
                    density = ForestConfig(density=density).density  # the generator's own range and area
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
            levels.append((density, speed))
        if len({d is None for d, _ in levels}) > 1:
            raise ValueError(f"CurriculumConfig.levels: give a density on every level or on none, got {self.levels!r}")
        for i in range(1, len(levels)):
            (d0, s0), (d1, s1) = levels[i - 1], levels[i]
            if s1 < s0 or (d0 is not None and d1 < d0) or (d1, s1) == (d0, s0):
                raise ValueError(
                    f"CurriculumConfig.levels must go from easy to hard (density and speed never lower, "
                    f"consecutive levels different), got {levels[i - 1]!r} then {levels[i]!r} at index {i}"
                )
        object.__setattr__(self, "levels", tuple(levels))
        check_in_range("CurriculumConfig.promote", self.promote, 0.0, 1.0)
        check_in_range("CurriculumConfig.demote", self.demote, 0.0, 1.0)
        if not self.demote < self.promote:
            raise ValueError(f"CurriculumConfig.demote ({self.demote!r}) must be below promote ({self.promote!r})")
        check_at_least("CurriculumConfig.window", self.window, 1)
        check_in_range("CurriculumConfig.start_level", self.start_level, 0, len(self.levels) - 1, int)

    @property
    def uses_density(self) -> bool:
        """The levels set the forest density (forest tasks only)."""
        return self.levels[0][0] is not None

    def speeds_only(self) -> CurriculumConfig:
        """The same curriculum without its densities (for tasks without a forest); levels
        whose speeds repeat collapse to one."""
        speeds = sorted({s for _, s in self.levels})
        start = speeds.index(self.levels[self.start_level][1])
        return replace(self, levels=tuple((None, s) for s in speeds), start_level=start)


class CurriculumLevels:
    """Where a curriculum stands and when it moves, for any training loop.

    :meth:`record` takes the outcome of one finished episode flown at the current level
    (the caller leaves out episodes that began at another level) and returns the move:
    once the window of the last ``config.window`` outcomes is full, ``+1`` when its
    success rate is at least ``promote`` (and a harder level is left), ``-1`` when it is
    below ``demote`` (and an easier level is left), else ``0``.  A move clears the window.

    :param config: levels and thresholds.
    """

    def __init__(self, config: CurriculumConfig | None = None):
        self.config = config if config is not None else CurriculumConfig()
        self.level = self.config.start_level
        self.window: deque[bool] = deque(maxlen=self.config.window)
        self.changes = 0
        self.move_rate: float | None = None  # the window's success rate at the last move

    @property
    def density(self) -> float | None:
        """Forest density of the current level [trees/m^2] (``None``: the task's own)."""
        return self.config.levels[self.level][0]

    @property
    def speed(self) -> float:
        """Commanded loiter speed of the current level [m/s]."""
        return self.config.levels[self.level][1]

    @property
    def window_success(self) -> float:
        """Success rate of the episodes in the window (NaN when it is empty)."""
        return float(np.mean(self.window)) if self.window else float("nan")

    def record(self, success: bool) -> int:
        """One finished episode of the current level; the move it causes (+1, -1 or 0)."""
        self.window.append(bool(success))
        if len(self.window) < self.config.window:
            return 0
        rate = self.window_success
        if rate >= self.config.promote and self.level < len(self.config.levels) - 1:
            step = +1
        elif rate < self.config.demote and self.level > 0:
            step = -1
        else:
            return 0
        self.level += step
        self.changes += 1
        self.move_rate = rate
        self.window.clear()
        return step

    def state(self) -> dict:
        """Where the curriculum stands (JSON-ready): level, its density and speed, the
        levels, the number of changes so far, the window's episodes and success rate."""
        return {
            "level": self.level,
            "density": self.density,
            "speed": self.speed,
            "levels": [list(lv) for lv in self.config.levels],
            "changes": self.changes,
            "window_episodes": len(self.window),
            "window_success": self.window_success if self.window else None,
        }

    def append_row(self, csv_path: str | None, timesteps: int, rate: float | None) -> None:
        """Append the current level to the curriculum CSV (:data:`CSV_COLUMNS`; ``rate``:
        the window's success that caused the change, ``None`` on the start row)."""
        if csv_path is None:
            return
        new = not os.path.exists(csv_path)
        with open(csv_path, "a", newline="") as fh:
            w = csv.writer(fh)
            if new:
                w.writerow(CSV_COLUMNS)
            density = "" if self.density is None else f"{self.density:g}"
            success = "" if rate is None else f"{rate:.3f}"
            w.writerow([timesteps, self.level, density, f"{self.speed:g}", success])


def check_forest_levels(config: CurriculumConfig, specs) -> None:
    """Refuse density levels on environments without a forest (``specs``: each
    environment's ``spec_task``)."""
    if not config.uses_density:
        return
    for i, spec in enumerate(specs):
        if spec.scene != "forest":
            raise ValueError(
                f"the curriculum's levels set a forest density, but environment {i} ({spec.name}) has a "
                f"{spec.scene} scene: density applies to forest tasks only; use speed-only levels "
                "(CurriculumConfig(...).speeds_only())"
            )


class CurriculumCallback(BaseCallback):
    """Moves the training environments one curriculum level up or down as the success
    rate of the last ``config.window`` finished episodes passes the thresholds (see the
    module docstring).

    :param config: levels and thresholds.
    :param csv_path: append the start and every change here (``None``: no CSV).
    :param verbose: 1 prints every change.
    :param levels_between_rollouts: the environments take a new level only between
        rollouts (:class:`train.rollouts.WorkerPPO` replays a rollout's steps after it was
        flown): after a change, the rest of the rollout's episodes and the episodes in
        flight at its end were flown at the old level, and are left out of the window.
    """

    def __init__(
        self,
        config: CurriculumConfig | None = None,
        csv_path: str | None = None,
        verbose: int = 0,
        levels_between_rollouts: bool = False,
    ):
        super().__init__(verbose)
        self.levels_between_rollouts = bool(levels_between_rollouts)
        self._held = False  # a level changed in this rollout: its later episodes are the old level's
        self.levels = CurriculumLevels(config)
        self.config = self.levels.config
        self.csv_path = csv_path
        self._applied: tuple[object, int] | None = None  # (venv, level) last set
        self._in_flight_old = np.zeros(0, dtype=bool)  # per env: its episode began at an older level

    # ------------------------------------------------------------------ state
    @property
    def level(self) -> int:
        """Index of the current level."""
        return self.levels.level

    @property
    def window(self) -> deque[bool]:
        """Outcomes of the finished episodes counted since the last move."""
        return self.levels.window

    @property
    def changes(self) -> int:
        return self.levels.changes

    @property
    def density(self) -> float | None:
        """Forest density of the current level [trees/m^2] (``None``: the task's own)."""
        return self.levels.density

    @property
    def speed(self) -> float:
        """Commanded loiter speed of the current level [m/s]."""
        return self.levels.speed

    @property
    def window_success(self) -> float:
        """Success rate of the episodes in the window (NaN when it is empty)."""
        return self.levels.window_success

    def state(self) -> dict:
        """:meth:`CurriculumLevels.state`."""
        return self.levels.state()

    # ------------------------------------------------------------------ applying a level
    def apply(self, venv, episodes_in_flight: bool = True) -> None:
        """Set the current level on every environment of ``venv`` (from each one's next
        episode on).

        :param episodes_in_flight: the environments are mid-episode (their current
            episodes are then left out of the window); ``False`` before their first reset.
        """
        if self.config.uses_density:
            check_forest_levels(self.config, venv.get_attr("spec_task"))
        venv.env_method("set_curriculum", speed=self.speed, density=self.density)
        self._in_flight_old = np.full(venv.num_envs, episodes_in_flight, dtype=bool)
        self._applied = (venv, self.level)

    def _moved(self, rate: float) -> None:
        """The level just moved (:meth:`CurriculumLevels.record`): apply and log it."""
        self.apply(self.training_env)
        self._held = self.levels_between_rollouts
        self._append_row(rate)
        if self.verbose > 0:
            print(
                f"curriculum: level {self.level} (density {self.density}, speed {self.speed:g} m/s) at "
                f"{self.num_timesteps} steps, window success {rate:.2f}"
            )

    def _append_row(self, rate: float | None) -> None:
        self.levels.append_row(self.csv_path, self.num_timesteps, rate)

    # ------------------------------------------------------------------ SB3 hooks
    def _on_training_start(self) -> None:
        if self._applied != (self.training_env, self.level):  # the envs were reset before this hook
            self.apply(self.training_env)
        self._append_row(None)

    def _on_step(self) -> bool:
        dones, infos = self.locals["dones"], self.locals["infos"]
        moved = False
        for i in np.flatnonzero(dones):
            if self._held:  # flown at the level just left (levels_between_rollouts)
                continue
            if moved:  # flown at the level just left (and the next one began there: marked by apply)
                continue
            if self._in_flight_old[i]:  # began at the previous level
                self._in_flight_old[i] = False
                continue
            if self.levels.record(infos[i].get("termination") == "success"):
                self._moved(self.levels.move_rate)
                moved = True
        return True

    def _on_rollout_end(self) -> None:
        if self._held:  # the episodes in flight began at the old level
            self._in_flight_old[:] = True
            self._held = False
        self.logger.record("curriculum/level", self.level)
        if self.density is not None:
            self.logger.record("curriculum/density", self.density)
        self.logger.record("curriculum/speed", self.speed)
        self.logger.record("curriculum/window_episodes", len(self.window))
        if self.window:
            self.logger.record("curriculum/window_success", self.window_success)

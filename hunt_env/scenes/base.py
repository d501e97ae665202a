"""Plain-data description of a scene: what the world builds, what the scorer reads.

Scenes are generated from a seed by pure functions (``forest.py``, ``urban.py``, ...) and
never touch PyBullet; ``hunt_env.world`` turns a :class:`Scene` into bodies.  Same seed,
same scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hunt_env.validation import check_choice

__all__ = ["Obstacle", "TargetPath", "Target", "Scene", "OBSTACLE_KINDS", "TARGET_KINDS"]

#: ``cylinder``: size = (radius, height), position = centre.
#: ``box``: size = (half_x, half_y, half_z), rotated by ``yaw`` about z, position = centre.
#: ``sphere``: size = (radius,), position = centre (canopy crowns, undergrowth).
OBSTACLE_KINDS = ("cylinder", "box", "sphere")

#: Target kinds and their box half extents [m] (x along the target's heading).
TARGET_KINDS = {
    "mannequin": (0.2, 0.25, 0.9),
    "car": (2.2, 0.9, 0.75),
    "mannequin_atv": (1.0, 0.6, 0.85),
}


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle in W."""

    kind: str
    position: tuple[float, float, float]
    size: tuple[float, ...]
    yaw: float = 0.0

    def __post_init__(self):
        check_choice("Obstacle.kind", self.kind, OBSTACLE_KINDS)
        expected = {"cylinder": 2, "box": 3, "sphere": 1}[self.kind]
        if len(self.size) != expected:
            raise ValueError(f"Obstacle.size of a {self.kind} has {expected} entries, got {self.size!r}")

    @property
    def top(self) -> float:
        """Height of the obstacle's highest point [m]."""
        if self.kind == "cylinder":
            return self.position[2] + self.size[1] / 2
        if self.kind == "box":
            return self.position[2] + self.size[2]
        return self.position[2] + self.size[0]


@dataclass(frozen=True)
class TargetPath:
    """Target trajectory sampled at ``times`` [s]; linear interpolation, held at the end."""

    times: np.ndarray
    positions: np.ndarray  # (T, 3) in W
    yaws: np.ndarray  # (T,) heading of the target's x axis [rad]

    def position(self, t: float) -> np.ndarray:
        if len(self.times) == 1:
            return self.positions[0].copy()
        return np.array([np.interp(t, self.times, self.positions[:, i]) for i in range(3)])

    def yaw(self, t: float) -> float:
        if len(self.times) == 1:
            return float(self.yaws[0])
        return float(np.interp(t, self.times, np.unwrap(self.yaws)))

    def velocity(self, t: float) -> np.ndarray:
        if len(self.times) == 1:
            return np.zeros(3)
        k = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2))
        dt = self.times[k + 1] - self.times[k]
        if t >= self.times[-1]:
            return np.zeros(3)
        return (self.positions[k + 1] - self.positions[k]) / dt

    @staticmethod
    def stationary(p_W, yaw: float = 0.0) -> TargetPath:
        return TargetPath(np.zeros(1), np.asarray(p_W, dtype=float)[None, :], np.array([yaw]))


@dataclass(frozen=True)
class Target:
    """The search target: its kind (sets the box) and its path."""

    kind: str
    path: TargetPath

    def __post_init__(self):
        check_choice("Target.kind", self.kind, tuple(TARGET_KINDS))

    @property
    def half_extents(self) -> tuple[float, float, float]:
        return TARGET_KINDS[self.kind]


@dataclass(frozen=True)
class Scene:
    """Everything the world builds for one episode.

    :param obstacles: static obstacles in W.
    :param bounds: ``(x_min, x_max, y_min, y_max)`` [m]; leaving it ends the episode.
    :param start: take-off position in W [m] (on the ground or at the loiter altitude).
    :param start_yaw: take-off heading in W [rad] (R's yaw anchor).
    :param target: the target, or ``None`` for the traversal tasks.
    :param ceiling: height above which the vehicle has left the scene [m].
    """

    obstacles: tuple[Obstacle, ...]
    bounds: tuple[float, float, float, float]
    start: tuple[float, float, float]
    start_yaw: float = 0.0
    target: Target | None = None
    ceiling: float = 60.0
    meta: dict = field(default_factory=dict, compare=False)

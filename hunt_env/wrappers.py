"""Wrappers that turn the Dict observation into what a learner wants."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.vehicle import STANDARD_GRAVITY

__all__ = [
    "FlattenHuntObservation",
    "min_pool",
    "flat_field",
    "OBSERVATION_SCALES",
    "DETECTION_DEPTH_SCALE",
    "FLAT_FIELDS",
]

#: What :class:`FlattenHuntObservation` divides each observation by, to bring it to order 1:
#: body rate [rad/s], specific force [m/s^2] (in g), altitude [m], velocity [m/s], command.
OBSERVATION_SCALES = {"gyro": 10.0, "accel": STANDARD_GRAVITY, "altitude": 10.0, "velocity": 10.0, "command": 10.0}
#: ... and the detection's depth [m] (its box is divided by the detector image size).
DETECTION_DEPTH_SCALE = 20.0


#: The flat observation's fields before the depth grid, in order, with their lengths.
FLAT_FIELDS = (
    ("attitude", 4),
    ("gyro", 3),
    ("accel", 3),
    ("altitude", 1),
    ("velocity", 3),
    ("velocity_valid", 1),
    ("detection", 7),
    ("command", 4),
)


def flat_field(flat: np.ndarray, key: str) -> np.ndarray:
    """The field ``key`` (one of :data:`FLAT_FIELDS` but ``detection``) of flat
    observations ``flat`` (..., D) in its own units (the scale of
    :data:`OBSERVATION_SCALES` undone)."""
    start = 0
    for name, size in FLAT_FIELDS:
        if name == key and key != "detection":
            return np.asarray(flat)[..., start : start + size] * OBSERVATION_SCALES.get(key, 1.0)
        start += size
    raise ValueError(f"flat_field: no field {key!r}; known: {[n for n, _ in FLAT_FIELDS if n != 'detection']}")


def min_pool(depth: np.ndarray, shape: tuple[int, int], far: float) -> np.ndarray:
    """Min-pool a z-depth image to ``shape`` = (rows, cols), missing pixels read as ``far``.

    The nearest return in each cell is what matters for avoidance; blocks follow
    ``np.linspace`` edges so any resolution pools to any smaller grid.
    """
    d = np.where(depth > 0, depth, far)
    rows, cols = _pool_edges(d.shape[0], d.shape[1], int(shape[0]), int(shape[1]))
    return np.minimum.reduceat(np.minimum.reduceat(d, rows, axis=0), cols, axis=1)


@functools.lru_cache(maxsize=16)
def _pool_edges(height: int, width: int, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """The first row and column of each cell of :func:`min_pool` (computed once per shape:
    the two ``linspace`` calls are a noticeable share of a student's step)."""
    r = np.linspace(0, height, rows + 1).astype(int)[:-1]
    c = np.linspace(0, width, cols + 1).astype(int)[:-1]
    r.flags.writeable = c.flags.writeable = False
    return r, c


class FlattenHuntObservation(gym.ObservationWrapper):
    """Flatten the Dict observation into one float32 vector for MLP policies.

    Layout: attitude (4), gyro / {gyro:g} (3), accel / {accel:g} (3), altitude / {altitude:g} (1),
    velocity / {velocity:g} (3), velocity_valid (1), detection (7: valid, confidence,
    u / {W}, v / {H}, w / {W}, h / {H}, depth / {depth:g}), command / {command:g} (4), then,
    when the depth camera is on, the min-pooled ``depth_grid`` (default 12 rows x 16
    columns) as ``1 - depth / far`` (0 = nothing within range, 1 = touching), row-major.
    The divisors are :data:`OBSERVATION_SCALES` and :data:`DETECTION_DEPTH_SCALE`.

    :param env: a ``Hunt*-v0`` environment.
    :param depth_grid: (rows, cols) of the pooled depth.
    """

    def __init__(self, env: gym.Env, depth_grid: tuple[int, int] = (12, 16)):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or "attitude" not in space.spaces:
            raise ValueError("FlattenHuntObservation needs a Hunt*-v0 Dict observation space")
        self.has_depth = "depth" in space.spaces
        self.far = float(space["depth"].high.max()) if self.has_depth else CameraParams.far
        if self.has_depth:
            h, w = space["depth"].shape
            if not (1 <= depth_grid[0] <= h and 1 <= depth_grid[1] <= w):
                raise ValueError(f"depth_grid {depth_grid} must fit in the depth image {h}x{w}")
        self.depth_grid = tuple(depth_grid)
        n = sum(size for _, size in FLAT_FIELDS) + (depth_grid[0] * depth_grid[1] if self.has_depth else 0)
        self.observation_space = spaces.Box(-np.inf, np.inf, (n,), np.float32)
        W, H = DETECTOR_IMAGE_SIZE
        self._det_scale = np.array([1, 1, 1 / W, 1 / H, 1 / W, 1 / H, 1 / DETECTION_DEPTH_SCALE], np.float32)

    def observation(self, obs):
        scale = OBSERVATION_SCALES
        parts = [
            obs["attitude"],
            obs["gyro"] / scale["gyro"],
            obs["accel"] / scale["accel"],
            obs["altitude"] / scale["altitude"],
            obs["velocity"] / scale["velocity"],
            obs["velocity_valid"],
            obs["detection"] * self._det_scale,
            obs["command"] / scale["command"],
        ]
        if self.has_depth:
            pooled = min_pool(obs["depth"], self.depth_grid, self.far)
            parts.append((1.0 - pooled / self.far).reshape(-1))
        return np.concatenate(parts).astype(np.float32)


if FlattenHuntObservation.__doc__:  # None under python -OO
    FlattenHuntObservation.__doc__ = FlattenHuntObservation.__doc__.format(
        **OBSERVATION_SCALES, depth=DETECTION_DEPTH_SCALE, W=DETECTOR_IMAGE_SIZE[0], H=DETECTOR_IMAGE_SIZE[1]
    )

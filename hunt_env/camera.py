"""Pinhole camera geometry shared by the depth camera, the detector and the controllers.

The camera frame C follows OpenCV: x right, y down, z along the optical axis.  A pixel
``(u, v)`` (column, row, pixel centres at ``+0.5``) with z-depth ``d`` deprojects to
``p_C = d * [(u - cx) / fx, (v - cy) / fy, 1]``.  Depth images store the z-depth in metres
(as a RealSense does), 0 where there is no return.

The camera is mounted at ``p_BC`` on the body, pitched down by ``pitch`` about body y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hunt_env.frames import rotmat_to_quat

__all__ = ["CameraParams", "MOUNTS", "course_outside_view"]

#: Camera pitch-down angle of each mount [rad]: forward under canopy, 45 deg down above it.
MOUNTS = {"forward": 0.0, "down45": math.radians(45.0)}


@dataclass(frozen=True)
class CameraParams:
    """Intrinsics and extrinsics of a pinhole camera (D455-like defaults).

    :param width: image width [px], 16..320.
    :param height: image height [px], 12..240.
    :param fov_h: horizontal field of view [rad] (D455 depth: about 87 deg).
    :param fov_v: vertical field of view [rad] (D455 depth: about 58 deg).
    :param near: minimum range [m] (returns closer than this are missing).
    :param far: maximum range [m].
    :param pitch: downward pitch of the optical axis from body x [rad].
    :param p_BC: camera position in the body frame [m].
    """

    width: int = 64
    height: int = 48
    fov_h: float = math.radians(87.0)
    fov_v: float = math.radians(58.0)
    near: float = 0.3
    far: float = 20.0
    pitch: float = 0.0
    p_BC: tuple[float, float, float] = (0.08, 0.0, 0.0)

    def __post_init__(self):
        if not (isinstance(self.width, (int, np.integer)) and 16 <= self.width <= 320):
            raise ValueError(f"camera width must be an integer in [16, 320], got {self.width!r}")
        if not (isinstance(self.height, (int, np.integer)) and 12 <= self.height <= 240):
            raise ValueError(f"camera height must be an integer in [12, 240], got {self.height!r}")
        for name in ("fov_h", "fov_v"):
            v = getattr(self, name)
            if not 0.1 < v < math.radians(150):
                raise ValueError(f"camera {name} must be in (0.1, 2.6) rad, got {v!r}")
        if not 0 < self.near < self.far:
            raise ValueError(f"camera needs 0 < near < far, got near={self.near!r}, far={self.far!r}")
        if not -math.pi / 2 <= self.pitch <= math.pi / 2:
            raise ValueError(f"camera pitch must be in [-pi/2, pi/2], got {self.pitch!r}")

    @cached_property
    def fx(self) -> float:
        return 0.5 * self.width / math.tan(0.5 * self.fov_h)

    @cached_property
    def fy(self) -> float:
        return 0.5 * self.height / math.tan(0.5 * self.fov_v)

    @cached_property
    def cx(self) -> float:
        return 0.5 * self.width

    @cached_property
    def cy(self) -> float:
        return 0.5 * self.height

    @cached_property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @cached_property
    def R_BC(self) -> np.ndarray:
        """Rotation of camera axes into the body frame (columns: x_C, y_C, z_C in B)."""
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        z_C = np.array([c, 0.0, -s])  # optical axis: forward, pitched down
        x_C = np.array([0.0, -1.0, 0.0])  # image right = body right
        y_C = np.cross(z_C, x_C)  # image down
        return np.column_stack([x_C, y_C, z_C])

    @cached_property
    def q_BC(self) -> np.ndarray:
        return rotmat_to_quat(self.R_BC)

    def scaled(self, width: int, height: int) -> CameraParams:
        """The same camera (same field of view and mount) at another resolution."""
        return CameraParams(width, height, self.fov_h, self.fov_v, self.near, self.far, self.pitch, self.p_BC)

    def pixel_rays(self) -> np.ndarray:
        """Unit-z rays ``[(u - cx)/fx, (v - cy)/fy, 1]`` of every pixel centre, (H, W, 3)."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)

    def deproject(self, depth: np.ndarray) -> np.ndarray:
        """Points ``p_CO`` of a z-depth image (H, W) -> (M, 3), missing pixels dropped."""
        rays = self.pixel_rays()
        valid = depth > 0
        return rays[valid] * depth[valid][:, None]

    def project(self, p_C: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(u, v)`` of camera-frame points (..., 3); z must be > 0."""
        p_C = np.asarray(p_C, dtype=float)
        return np.stack(
            [self.fx * p_C[..., 0] / p_C[..., 2] + self.cx, self.fy * p_C[..., 1] / p_C[..., 2] + self.cy],
            axis=-1,
        )


def course_outside_view(v_W, q_WB, fov_h: float, min_speed: float) -> np.ndarray:
    """Whether the vehicle flies where its forward camera does not look: the horizontal
    velocity ``v_W[..., :2]`` is faster than ``min_speed`` [m/s] and its bearing from the
    body heading (yaw of ``q_WB`` [w, x, y, z]) exceeds half the horizontal field of view
    ``fov_h`` [rad].  ``v_W`` (..., 3) and ``q_WB`` (..., 4) broadcast; a bool array."""
    v = np.asarray(v_W, dtype=float)
    w, x, y, z = np.moveaxis(np.asarray(q_WB, dtype=float), -1, 0)
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    bearing = np.angle(np.exp(1j * (np.arctan2(v[..., 1], v[..., 0]) - yaw)))
    return (np.hypot(v[..., 0], v[..., 1]) > min_speed) & (np.abs(bearing) > 0.5 * fov_h)

"""Obstacle points for the CBF constraints (paper: Collision Avoidance).

Depth pixels are deprojected in the camera frame C (``p_CO``), moved into the body frame
with the calibrated extrinsics (``p_BO = R_BC p_CO + p_BC``) and into R_t with the attitude
(``p_RO = p_RB + R(q_RB) p_BO``).  The K most imminent points are chosen by a
time-to-collision heuristic.  Pure functions, no controller state: the NMPC-CBF and the
learned policies' CBF safety filter share them.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.frames import quat_normalize, quat_to_rotmat

__all__ = [
    "SENTINEL_OFFSET_R",
    "ObstacleSelection",
    "depth_to_points_R",
    "select_obstacles_by_ttc",
]

#: Padding point relative to the vehicle, in R [m]: 1 km straight below.  Its barrier
#: ``h = |p - o|^2 - r_safe^2 ~ 1e6 m^2`` is never active over a horizon of a few metres,
#: so a CBF may keep K constraints of fixed shape and ignore the padded ones.
SENTINEL_OFFSET_R = np.array([0.0, 0.0, -1.0e3])


class ObstacleSelection(NamedTuple):
    """K obstacle points in R [m] (K, 3), most imminent first, and which are real (K,)."""

    points_R: np.ndarray
    is_real: np.ndarray


@lru_cache(maxsize=16)
def _body_rays(camera: CameraParams, stride: int) -> np.ndarray:
    """Unit-z camera rays of the subsampled pixels, rotated into B: (h, w, 3), read-only."""
    rays_B = camera.pixel_rays()[::stride, ::stride] @ camera.R_BC.T
    rays_B.setflags(write=False)
    return rays_B


def depth_to_points_R(depth, camera: CameraParams, q_RB, p_RB, stride: int = 1) -> np.ndarray:
    """Point cloud of a z-depth image in R [m], (M, 3).

    ``p_CO = d [(u - cx)/fx, (v - cy)/fy, 1]``, ``p_BO = R_BC p_CO + p_BC``,
    ``p_RO = p_RB + R(q_RB) p_BO`` (paper: ``o^{R_t O_k}``).  Pixels with no return (0),
    NaN or inf are dropped.

    :param depth: z-depth image (H, W) [m]; the camera is rescaled to its size if needed.
    :param camera: depth camera parameters (intrinsics, ``R_BC``, ``p_BC``).
    :param q_RB: attitude (4,), scalar first.
    :param p_RB: vehicle position in R [m] (3,).
    :param stride: keep every ``stride``-th pixel in both directions (>= 1).
    """
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    d = np.asarray(depth, dtype=float)
    if d.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {d.shape}")
    H, W = d.shape
    cam = camera if (camera.width, camera.height) == (W, H) else camera.scaled(W, H)
    rays_B = _body_rays(cam, int(stride))
    d = d[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0)
    p_BO = rays_B[valid] * d[valid][:, None] + np.asarray(cam.p_BC, dtype=float)
    R_RB = quat_to_rotmat(quat_normalize(np.asarray(q_RB, dtype=float).reshape(4)))
    return p_BO @ R_RB.T + np.asarray(p_RB, dtype=float).reshape(3)


def select_obstacles_by_ttc(
    points_R,
    p_RB,
    v_RB,
    K: int = 10,
    r_safe: float = 0.5,
    eps: float = 0.05,
    ttc_max: float = np.inf,
) -> ObstacleSelection:
    """The K most imminent obstacle points by time to collision (paper: Collision
    Avoidance, the TTC heuristic of its reference [saviolo2025reactive]).

    For each point o: ``d = o - p``, closing speed ``c = v . d / |d|`` [m/s] and, for
    approaching points (``c > eps``), ``TTC = (|d| - r_safe) / c`` [s] (<= 0 when already
    inside the safety radius, so those come first).  Approaching points are ranked by
    TTC; all the others (not approaching, or with TTC beyond ``ttc_max``) come after them,
    ranked by distance.  Fewer than K points are padded with the sentinel
    ``p_RB + SENTINEL_OFFSET_R`` (1 km below the vehicle) and ``is_real = False``.

    :param points_R: obstacle points in R [m] (M, 3); non-finite rows are ignored.
    :param p_RB: vehicle position in R [m].
    :param v_RB: vehicle velocity in R [m/s]; non-finite is treated as zero (rank by
        distance).
    :param K: number of points returned (>= 1).
    :param r_safe: safety radius [m] (>= 0).
    :param eps: closing speed below which a point does not count as approaching [m/s].
    :param ttc_max: TTC horizon [s]: approaching points beyond it are ranked with the
        non-approaching ones (by distance).  ``inf`` (default) follows the paper's
        heuristic strictly.
    :returns: :class:`ObstacleSelection` ``(points_R (K, 3), is_real (K,) bool)``.
    """
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
        raise ValueError(f"K must be an integer >= 1, got {K!r}")
    if not (np.isfinite(r_safe) and r_safe >= 0):
        raise ValueError(f"r_safe must be finite and >= 0, got {r_safe!r}")
    if not (np.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps!r}")
    if not ttc_max > 0:
        raise ValueError(f"ttc_max must be > 0, got {ttc_max!r}")
    p = np.asarray(p_RB, dtype=float).reshape(3)
    v = np.asarray(v_RB, dtype=float).reshape(3)
    out = np.empty((K, 3))
    is_real = np.zeros(K, dtype=bool)
    if not np.all(np.isfinite(p)):
        out[:] = SENTINEL_OFFSET_R
        return ObstacleSelection(out, is_real)
    out[:] = p + SENTINEL_OFFSET_R
    if not np.all(np.isfinite(v)):
        v = np.zeros(3)
    pts = np.asarray(points_R, dtype=float).reshape(-1, 3)
    if not np.isfinite(pts).all():  # the row-wise check only when needed (it is the slow part)
        pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] == 0:
        return ObstacleSelection(out, is_real)
    d = pts - p
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    closing = (d @ v) / np.maximum(dist, 1e-9)
    approaching = closing > eps
    ttc = np.where(approaching, (dist - r_safe) / np.where(approaching, closing, 1.0), np.inf)
    if np.isfinite(ttc_max):
        approaching &= ttc <= ttc_max

    def smallest(idx: np.ndarray, key: np.ndarray, k: int) -> np.ndarray:
        if idx.size > k:
            part = np.argpartition(key[idx], k - 1)[:k]
            idx = idx[part]
        return idx[np.argsort(key[idx], kind="stable")]

    chosen = smallest(np.flatnonzero(approaching), ttc, K)
    if chosen.size < K:
        rest = smallest(np.flatnonzero(~approaching), dist, K - chosen.size)
        chosen = np.concatenate([chosen, rest])
    out[: chosen.size] = pts[chosen]
    is_real[: chosen.size] = True
    return ObstacleSelection(out, is_real)

"""Obstacle points for the CBF constraints (paper: Collision Avoidance).

Depth pixels are deprojected in the camera frame C (``p_CO``), moved into the body frame
with the calibrated extrinsics (``p_BO = R_BC p_CO + p_BC``) and into R_t with the attitude
(``p_RO = p_RB + R(q_RB) p_BO``).  The K most imminent points are chosen by a
time-to-collision heuristic, with the point straight ahead along the velocity always
among them and the K spread apart (one trunk or one patch of wall cannot take them all).
Pure functions, no controller state: the NMPC-CBF and the learned policies' CBF safety
filter share them.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.frames import quat_normalize, quat_to_rotmat

__all__ = [
    "squared_norms",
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


@lru_cache(maxsize=16)
def _body_ray_columns(camera: CameraParams, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The x, y and z components of :func:`_body_rays`, each contiguous over the pixels:
    taking the returns' rays one component at a time is faster than taking rows of
    three."""
    rays_B = _body_rays(camera, stride).reshape(-1, 3)
    columns = tuple(np.ascontiguousarray(rays_B[:, i]) for i in range(3))
    for c in columns:
        c.setflags(write=False)
    return columns


def squared_norms(d: np.ndarray) -> np.ndarray:
    """``|d_i|^2`` of each row of ``d`` (N, 3), summed ``(x^2 + z^2) + y^2``: the sums
    ``np.einsum("ij,ij->i", d, d)`` forms, at a third of its time on rows of three."""
    s = d * d
    return (s[:, 0] + s[:, 2]) + s[:, 1]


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
    rays = _body_ray_columns(cam, int(stride))
    d = d[::stride, ::stride].ravel()
    # The returns' indices, then take: a boolean mask on the (h, w, 3) rays is much slower.
    valid = np.flatnonzero(np.isfinite(d) & (d > 0))
    d_valid = d.take(valid)
    p_BC = np.asarray(cam.p_BC, dtype=float).reshape(3)
    p_BO = np.empty((3, valid.size))
    for i in range(3):
        np.multiply(rays[i].take(valid), d_valid, out=p_BO[i])
        p_BO[i] += p_BC[i]
    p_BO = p_BO.T
    R_RB = quat_to_rotmat(quat_normalize(np.asarray(q_RB, dtype=float).reshape(4)))
    p_RO = p_BO @ R_RB.T
    p = np.asarray(p_RB, dtype=float).reshape(3)
    return p_RO + p if p.any() else p_RO


def select_obstacles_by_ttc(
    points_R,
    p_RB,
    v_RB,
    K: int = 10,
    r_safe: float = 0.5,
    eps: float = 0.05,
    ttc_max: float = 2.0,
    tube_radius: float | None = None,
    min_spacing: float | None = None,
) -> ObstacleSelection:
    """The K most imminent obstacle points by time to collision (paper: Collision
    Avoidance, the TTC heuristic of its reference [saviolo2025reactive]), with the point
    straight ahead always among them and the K spread over the cloud.

    For each point o: ``d = o - p``, closing speed ``c = v . d / |d|`` [m/s] and, for
    approaching points (``c > eps``), ``TTC = (|d| - r_safe) / c`` [s].  The ranking:

    1. points already inside ``r_safe`` (their barrier is violated), nearest first,
       approaching or not (by TTC they would rank by ``-1 / c``, the tangential first,
       and the receding ones last of all);
    2. approaching points with ``0 < TTC <= ttc_max``, by TTC: the paper's heuristic;
    3. all the others (not approaching, or due after ``ttc_max``), by distance, so that
       a slow drift toward far points cannot push out a near one beside the path.

    The choice: first the point ahead, the first point a ball of radius ``tube_radius``
    flying on along ``v`` would touch (of the points outside the ball, within
    ``tube_radius`` of the ray ``p + s v / |v|``, ``s > 0``, least
    ``s - sqrt(tube_radius^2 - lateral^2)``; none when ``|v| <= eps``); then, down the
    ranking, each point at least ``min_spacing`` from every point already chosen, so that
    one trunk or one patch of wall does not take all K.  When fewer than K points are that
    far apart, the best-ranked of the others fill up; fewer than K points in all are
    padded with the sentinel ``p_RB + SENTINEL_OFFSET_R`` (1 km below the vehicle) and
    ``is_real = False``.  The K come in ranking order.  ``tube_radius = min_spacing = 0`` and ``ttc_max = inf`` give the
    paper's ranking alone, except that points inside ``r_safe`` rank by distance.

    :param points_R: obstacle points in R [m] (M, 3); non-finite rows are ignored.
    :param p_RB: vehicle position in R [m].
    :param v_RB: vehicle velocity in R [m/s]; non-finite is treated as zero (rank by
        distance, no point ahead).
    :param K: number of points returned (>= 1).
    :param r_safe: safety radius [m] (>= 0).
    :param eps: closing speed below which a point does not count as approaching [m/s].
    :param ttc_max: TTC horizon [s] (> 0; default the NMPC's 2 s horizon): approaching
        points due later are ranked with the non-approaching ones (by distance).
    :param tube_radius: radius of the tube around the velocity ray in which the point
        ahead is sought [m] (>= 0; ``None``: ``r_safe``; 0: no point ahead).
    :param min_spacing: least distance between chosen points [m] (>= 0; ``None``:
        ``r_safe / 2``; 0: no spreading).
    :returns: :class:`ObstacleSelection` ``(points_R (K, 3), is_real (K,) bool)``.
    """
    if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
        raise ValueError(f"K must be an integer >= 1, got {K!r}")
    if not (math.isfinite(r_safe) and r_safe >= 0):
        raise ValueError(f"r_safe must be finite and >= 0, got {r_safe!r}")
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps!r}")
    if not ttc_max > 0:
        raise ValueError(f"ttc_max must be > 0, got {ttc_max!r}")
    for name, value in (("tube_radius", tube_radius), ("min_spacing", min_spacing)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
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
    d = pts - p if p.any() else pts
    dist2 = squared_norms(d)
    dist = np.sqrt(dist2)
    along = d @ v  # |v| times the distance along the velocity ray
    key = _ranking_key(dist, along, r_safe, eps, ttc_max)
    tube = r_safe if tube_radius is None else tube_radius
    ahead = _point_ahead(dist2, along, float(np.linalg.norm(v)), tube, eps)
    spacing = 0.5 * r_safe if min_spacing is None else min_spacing
    chosen = _spread_choice(pts, key, K, ahead, spacing)
    out[: chosen.size] = pts[chosen]
    is_real[: chosen.size] = True
    return ObstacleSelection(out, is_real)


#: The spread choice looks at the best-ranked ``K * _POOL_PER_POINT`` points first, and
#: at four times as many each time those are all within ``min_spacing`` of a choice (a
#: wall seen close, the floor): the result is that of going down the whole ranking.
_POOL_PER_POINT = 16


def _ranking_key(dist: np.ndarray, along: np.ndarray, r_safe: float, eps: float, ttc_max: float) -> np.ndarray:
    """One sort key (M,) for the three groups: inside ``r_safe`` by distance, then the
    approaching points due within ``ttc_max`` by TTC, then the rest by distance (each
    group offset past the one before)."""
    closing = along / np.maximum(dist, 1e-9)
    approaching = closing > eps
    ttc = (dist - r_safe) / np.where(approaching, closing, 1.0)
    inside = dist <= r_safe
    timely = approaching & ~inside & (ttc <= ttc_max)
    key = np.where(timely, ttc, dist)
    span = float(key.max()) + 1.0
    return key + np.where(inside, 0.0, np.where(timely, span, 2.0 * span))


def _point_ahead(dist2: np.ndarray, along: np.ndarray, speed: float, tube: float, eps: float) -> int | None:
    """Index of the first point a ball of radius ``tube`` flying on along the velocity
    would touch (outside the ball now, ``s > 0`` along the ray, lateral offset
    ``<= tube``, least ``s - sqrt(tube^2 - lateral^2)``), or None."""
    if tube <= 0 or speed <= eps:
        return None
    s = along / speed
    lateral2 = dist2 - s * s
    idx = np.flatnonzero((s > 0) & (lateral2 <= tube * tube) & (dist2 > tube * tube))
    if idx.size == 0:
        return None
    touch = s[idx] - np.sqrt(np.maximum(tube * tube - lateral2[idx], 0.0))
    return int(idx[np.argmin(touch)])


def _spread_choice(pts: np.ndarray, key: np.ndarray, K: int, ahead: int | None, spacing: float) -> np.ndarray:
    """Indices of at most K points in ranking order: ``ahead``, then down the ranking
    each point at least ``spacing`` from those chosen, then the best-ranked others."""
    M = len(pts)
    s2 = spacing * spacing
    chosen = [] if ahead is None else [ahead]
    seen = np.zeros(M, dtype=bool)  # points passed over or chosen
    if ahead is not None:
        seen[ahead] = True
    size = K * _POOL_PER_POINT
    while True:
        pool = np.arange(M) if M <= size else np.argpartition(key, size - 1)[:size]
        pool = pool[np.argsort(key[pool], kind="stable")]
        if s2 == 0 or len(chosen) >= K:
            break
        picked = _greedy_spaced(pts[pool], ~seen[pool], K - len(chosen), s2, pts[chosen])
        chosen.extend(pool[picked].tolist())
        seen[pool] = True
        if len(chosen) >= K or len(pool) == M:
            break
        size *= 4
    if len(chosen) < K:  # fewer than K points that far apart: the best-ranked others
        others = pool[~np.isin(pool, chosen)] if chosen else pool
        chosen.extend(others[: K - len(chosen)].tolist())
    chosen = np.asarray(chosen, dtype=int)
    return chosen[np.argsort(key[chosen], kind="stable")]


def _greedy_spaced(cand: np.ndarray, alive: np.ndarray, k: int, s2: float, taken: np.ndarray) -> np.ndarray:
    """Positions of at most k rows of ``cand`` (in ranking order), each the first
    ``alive`` one at a squared distance ``>= s2`` from the ``taken`` points and from those
    picked before it; ``alive`` is consumed."""
    # |a - b|^2 >= s2  <=>  a . b <= (|a|^2 - s2) / 2 + |b|^2 / 2: one product per point.
    bound = 0.5 * (squared_norms(cand) - s2)
    far = np.empty(len(cand), dtype=bool)
    for b in taken:
        np.less_equal(cand @ b, bound + 0.5 * (b @ b), out=far)
        alive &= far
    half_norm2 = bound + 0.5 * s2
    picked = []
    while len(picked) < k:
        j = int(alive.argmax())  # the best-ranked point still far enough from all
        if not alive[j]:
            break
        picked.append(j)
        np.less_equal(cand @ cand[j], bound + half_norm2[j], out=far)
        alive &= far
    return np.asarray(picked, dtype=int)

"""Reference trajectories and headings of the HUNT expert (paper: Reference Generation).

Every reference is expressed in the instantaneous relative frame R_t (gravity aligned,
z up) and built from the current estimate, so horizontal drift never moves the goal.
A reference is an array of N + 1 stage rows (stages 0..N, the NMPC's cost runs over
j = 0..N), each ``[p (3), v (3), q (4), omega (3)]``: position [m], velocity [m/s],
attitude q_RB (scalar first, ``hunt_env.frames``), body rate [rad/s].

Headings are yaw angles about R's z axis [rad], wrapped to [-pi, pi) so the reference
quaternion ``[cos(psi/2), 0, 0, sin(psi/2)]`` always has a non-negative scalar part.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from controllers.hunt.model import NX, Q_RB
from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.frames import quat_from_yaw, quat_normalize, quat_to_rotmat, wrap_angle
from hunt_env.validation import check_at_least, check_positive

__all__ = [
    "REFERENCE_FIELDS",
    "stage_times",
    "loiter_reference",
    "track_heading",
    "track_reference",
    "path_standoff",
    "detection_biased_heading",
    "free_space_heading",
    "camera_ray_heading",
]

#: Layout of one reference row.
REFERENCE_FIELDS = ("px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz")


@lru_cache(maxsize=16)
def _scaled(camera: CameraParams, width: int, height: int) -> CameraParams:
    return camera.scaled(width, height)


@lru_cache(maxsize=16)
def _R_BC(camera: CameraParams) -> np.ndarray:
    R = camera.R_BC
    R.setflags(write=False)
    return R


def _check_N(N) -> int:
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
        raise ValueError(f"horizon N must be an integer >= 1, got {N!r}")
    return int(N)


def _vec3(name: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return a


def _finite_scalar(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def stage_times(N: int, dt_stages) -> np.ndarray:
    """Times of the N + 1 stages from now [s]: ``t_0 = 0``, ``t_i = sum_{j<i} dt_j``.

    :param N: horizon length (number of intervals).
    :param dt_stages: the uniform step Delta t [s] (a number), or the N interval lengths
        of a non-uniform grid (N,).
    """
    N = _check_N(N)
    dt = np.asarray(dt_stages, dtype=float)
    if dt.ndim == 0:
        dt = np.full(N, float(dt))
    dt = dt.reshape(-1)
    if dt.shape != (N,):
        raise ValueError(f"dt_stages must be a number or {N} interval lengths, got shape {dt.shape}")
    if not np.all(np.isfinite(dt)) or np.any(dt <= 0):
        raise ValueError(f"dt_stages must be finite and > 0, got {dt_stages!r}")
    return np.concatenate([[0.0], np.cumsum(dt)])


def loiter_reference(p_RB, altitude: float, speed: float, psi: float, N: int, dt_stages) -> np.ndarray:
    """Loitering reference (paper, Loitering Reference Generation), (N + 1, 13).

    With ``t_i`` the stage times (``t_i = i Delta t`` on a uniform grid):

        p_bar_i = [p_x + t_i v cos psi, p_y + t_i v sin psi, p_z^loiter]
        v_bar_i = v [cos psi, sin psi, 0]
        q_bar_i = [cos(psi/2), 0, 0, sin(psi/2)]
        omega_bar_i = 0

    :param p_RB: current position estimate in R [m] (only x, y are used).
    :param altitude: loiter altitude ``p_z^loiter`` [m].
    :param speed: forward speed ``v^loiter`` [m/s].
    :param psi: loiter heading ``psi_t^loiter`` in R [rad].
    :param N: horizon length.
    :param dt_stages: uniform step [s] or the N interval lengths [s].
    """
    p = _vec3("p_RB", p_RB)
    alt = _finite_scalar("altitude", altitude)
    v = _finite_scalar("speed", speed)
    psi = float(wrap_angle(_finite_scalar("psi", psi)))
    t = stage_times(N, dt_stages)
    c, s = math.cos(psi), math.sin(psi)
    ref = np.zeros((t.size, NX))
    ref[:, 0] = p[0] + t * v * c
    ref[:, 1] = p[1] + t * v * s
    ref[:, 2] = alt
    ref[:, 3] = v * c
    ref[:, 4] = v * s
    ref[:, Q_RB] = quat_from_yaw(psi)
    return ref


def track_heading(p_RB, psi_fallback: float = 0.0, eps: float = 1e-3) -> float:
    """Look-at heading ``psi_track = atan2(-p_y, -p_x)`` [rad]: body x toward the target
    at R's origin.  Within ``eps`` [m] horizontally of the target the bearing is
    undefined and ``psi_fallback`` (e.g. the current yaw) is returned."""
    p = _vec3("p_RB", p_RB)
    if math.hypot(p[0], p[1]) < eps:
        return float(wrap_angle(_finite_scalar("psi_fallback", psi_fallback)))
    return math.atan2(-p[1], -p[0])


def track_reference(p_RB, d_xy: float, d_z: float, psi_track: float, N: int, eps: float = 1e-3) -> np.ndarray:
    """Tracking reference (paper, Tracking Reference Generation), (N + 1, 13).

        p_bar_i = [p_x, p_y, 0] d_xy / sqrt(p_x^2 + p_y^2) + [0, 0, d_z]
        v_bar_i = 0,  q_bar_i = [cos(psi/2), 0, 0, sin(psi/2)],  omega_bar_i = 0

    held constant over the horizon (the target sits at R's origin).  Right above the
    target (horizontal distance below ``eps`` [m]) the radial direction is undefined; the
    standoff is then placed behind the look direction, ``-[cos psi_track, sin psi_track]``,
    which is the same direction the formula gives whenever ``psi_track`` is the look-at
    heading :func:`track_heading`.

    :param p_RB: body position relative to the target, in R [m].
    :param d_xy: horizontal standoff ``d_xy^track`` [m] (>= 0).
    :param d_z: vertical offset ``d_z^track`` [m].
    :param psi_track: heading [rad] (normally :func:`track_heading` of ``p_RB``).
    :param N: horizon length.
    """
    p = _vec3("p_RB", p_RB)
    d_xy = _finite_scalar("d_xy", d_xy)
    check_at_least("d_xy", d_xy, 0)
    d_z = _finite_scalar("d_z", d_z)
    psi = float(wrap_angle(_finite_scalar("psi_track", psi_track)))
    N = _check_N(N)
    rho = math.hypot(p[0], p[1])
    if rho >= eps:
        u = p[:2] / rho
    else:
        u = -np.array([math.cos(psi), math.sin(psi)])
    ref = np.zeros((N + 1, NX))
    ref[:, 0:2] = d_xy * u
    ref[:, 2] = d_z
    ref[:, Q_RB] = quat_from_yaw(psi)
    return ref


def path_standoff(path_xy, d_xy: float, u_xy) -> np.ndarray:
    """Standoff on the target's path: the horizontal offset (2,) [m] from the target to
    the point ``d_xy`` behind it along the path it has travelled.

    ``path_xy`` (M, 2) are the target's ground positions, oldest first, the last one its
    current position.  Walking back from it along the polyline, the standoff is the point
    at arc length ``d_xy``; where the path is shorter, the rest continues from its oldest
    point along ``u_xy`` (unit, target to vehicle: the direction of
    :func:`track_reference`).  A target that has not moved (M = 1) gives ``d_xy u_xy``,
    the paper's radial standoff; a target driving straight gives the point ``d_xy``
    straight behind it, where a radial standoff would keep the vehicle's old bearing and
    cut the target's corners.
    """
    path = np.asarray(path_xy, dtype=float)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0 or not np.all(np.isfinite(path)):
        raise ValueError(f"path_xy must be a finite (M >= 1, 2) array, got shape {path.shape}")
    d_xy = _finite_scalar("d_xy", d_xy)
    check_at_least("d_xy", d_xy, 0)
    u = np.asarray(u_xy, dtype=float).reshape(2)
    head = path[-1]
    left = d_xy
    for k in range(len(path) - 1, 0, -1):
        seg = path[k - 1] - path[k]
        n = float(np.hypot(seg[0], seg[1]))
        if n >= left:
            return path[k] + seg * (left / n) - head
        left -= n
    return path[0] + left * u - head


def camera_ray_heading(ray_C, camera: CameraParams, q_RB, min_horizontal: float = 1e-6) -> float | None:
    """Heading in R [rad] of a camera-frame direction: ``atan2`` of the horizontal part
    of ``R(q_RB) R_BC ray_C``; None when the ray is (nearly) vertical or inputs are bad."""
    r = np.asarray(ray_C, dtype=float).reshape(-1)
    q = np.asarray(q_RB, dtype=float).reshape(-1)
    if r.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(q))):
        return None
    if np.linalg.norm(q) < 0.5:
        return None
    r_R = quat_to_rotmat(quat_normalize(q)) @ (_R_BC(camera) @ r)
    if math.hypot(r_R[0], r_R[1]) < min_horizontal * max(np.linalg.norm(r_R), 1e-12):
        return None
    return math.atan2(r_R[1], r_R[0])


def detection_biased_heading(psi_loiter: float, detection, camera: CameraParams, q_RB, gain: float = 0.5) -> float:
    """Loiter heading bent toward a (low-confidence) detection (paper: "Low-confidence
    detections bias the heading toward the projected center of the bounding box").

        psi = psi_loiter + min(1, gain * confidence) * wrap(psi_box - psi_loiter)

    where ``psi_box`` is the heading in R of the ray through the box centre ``(u, v)`` of
    the 320x240 detector image.  Stateless: feeding the result back as ``psi_loiter``
    every cycle turns the vehicle toward the target at a rate set by the confidence;
    passing the nominal heading each time gives a fixed fractional deflection.

    :param psi_loiter: current loiter heading in R [rad].
    :param detection: observation ``detection`` [valid, confidence, u, v, w, h, depth].
    :param camera: the depth (or detector) camera; used at the detector resolution.
    :param q_RB: attitude observation (4,).
    :param gain: weight per unit confidence (>= 0).
    :returns: the biased heading [rad], wrapped; ``psi_loiter`` without a usable detection.
    """
    psi0 = float(wrap_angle(_finite_scalar("psi_loiter", psi_loiter)))
    if not (math.isfinite(gain) and gain >= 0):
        raise ValueError(f"gain must be finite and >= 0, got {gain!r}")
    det = np.asarray(detection, dtype=float).reshape(-1)
    if det.shape != (7,) or not np.all(np.isfinite(det[:4])) or det[0] < 0.5:
        return psi0
    cam = _scaled(camera, *DETECTOR_IMAGE_SIZE)
    ray_C = np.array([(det[2] - cam.cx) / cam.fx, (det[3] - cam.cy) / cam.fy, 1.0])
    psi_box = camera_ray_heading(ray_C, cam, q_RB)
    if psi_box is None:
        return psi0
    w = min(1.0, gain * max(0.0, float(det[1])))
    return float(wrap_angle(psi0 + w * float(wrap_angle(psi_box - psi0))))


def free_space_heading(
    depth,
    camera: CameraParams,
    q_RB,
    clearance: float = 6.0,
    hole_size: int = 3,
    min_area: int = 4,
) -> float | None:
    """Heading in R [rad] toward the most open part of the depth image.

    1. Complete the depth map: missing pixels (0, NaN) in holes smaller than
       ``hole_size`` px (a morphological opening of the missing mask keeps the larger
       no-return regions: sky, beyond range) are filled from their neighbours by a
       grey-level morphological close (max then min over ``hole_size`` px), far cheaper
       than ``cv2.inpaint``.
    2. Free region: pixels with no return or depth >= ``clearance`` [m].
    3. Largest 8-connected free component (OpenCV connected components with stats); its point
       farthest from the component's boundary (``distanceTransform``; the image border
       counts as boundary, since what lies beyond the field of view is unknown).  Near-ties
       (within 0.5 px of the maximum: a ridge) are resolved at their centroid, or at the
       ridge pixel nearest to it when the ridge is curved.
    4. The pixel's ray is rotated into R (``R(q_RB) R_BC``) and its horizontal bearing
       returned.

    Returns None when there is no free component of at least ``min_area`` px (or the ray
    is vertical): the caller keeps its heading.  Pixels closer than the camera's ``near``
    range also read 0 and so count as free; the CBF constraints, not this heading, keep
    the vehicle off such obstacles.

    :param depth: z-depth image (H, W) [m], 0 = no return; the camera is rescaled to its
        size if needed (same field of view).
    :param camera: depth camera parameters.
    :param q_RB: attitude observation (4,).
    :param clearance: depth beyond which a pixel counts as free [m].
    :param hole_size: size of the holes that are completed [px] (odd, >= 1; 1 = off).
    :param min_area: smallest usable free component [px].
    """
    check_positive("clearance", clearance, finite=True)
    if not (isinstance(hole_size, (int, np.integer)) and hole_size >= 1 and hole_size % 2 == 1):
        raise ValueError(f"hole_size must be an odd integer >= 1, got {hole_size!r}")
    d = np.array(depth, dtype=np.float32)
    if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
        return None
    H, W = d.shape
    cam = camera if (camera.width, camera.height) == (W, H) else _scaled(camera, W, H)
    d[~np.isfinite(d)] = 0.0
    missing = (d <= 0).astype(np.uint8)
    if hole_size > 1 and missing.any():
        kernel = np.ones((hole_size, hole_size), np.uint8)
        large = cv2.morphologyEx(missing, cv2.MORPH_OPEN, kernel)
        holes = (missing & (1 - large)).astype(bool)
        if holes.any():
            d[holes] = cv2.morphologyEx(d, cv2.MORPH_CLOSE, kernel)[holes]
            missing = large
    free = ((missing > 0) | (d >= clearance)).astype(np.uint8)
    # connectedComponentsWithStats with the Spaghetti labelling (fastest at this size).
    n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(free, 8, cv2.CV_32S, cv2.CCL_SPAGHETTI)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < min_area:
        return None
    mask = np.zeros((H + 2, W + 2), np.uint8)
    mask[1:-1, 1:-1] = labels == k
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)[1:-1, 1:-1]
    rows, cols = np.nonzero(dist >= dist.max() - 0.5)
    r_c, c_c = rows.mean(), cols.mean()
    i = int(np.argmin((rows - r_c) ** 2 + (cols - c_c) ** 2))
    if (rows[i] - r_c) ** 2 + (cols[i] - c_c) ** 2 <= 1.0:  # ridge centroid inside: sub-pixel
        u, v = c_c + 0.5, r_c + 0.5
    else:  # curved ridge: its centroid may lie outside, take the nearest ridge pixel
        u, v = cols[i] + 0.5, rows[i] + 0.5
    ray_C = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    return camera_ray_heading(ray_C, cam, q_RB)

"""Frame and quaternion helpers shared by the whole package.

Convention (the only one in the tree):

* Quaternions are scalar-first unit quaternions ``q = [w, x, y, z]``, the paper's
  ``q = [cos(psi/2), 0, 0, sin(psi/2)]`` for a pure yaw ``psi``.
* ``q_AB`` (and ``R_AB``) rotates a vector expressed in frame B into frame A:
  ``v_A = R_AB @ v_B``.  Composition: ``q_AC = quat_multiply(q_AB, q_BC)``.
* Frames are right-handed with z up: W (world, simulator only), R (instantaneous relative
  frame, gravity aligned), B (body: x forward, y left, z up), C (camera: OpenCV, x right,
  y down, z along the optical axis).
* Euler angles are intrinsic Z-Y-X (yaw, pitch, roll), returned as ``(roll, pitch, yaw)``
  in radians.  Positive pitch is nose *down* in this z-up convention (rotation about +y).

Only PyBullet uses scalar-last quaternions; ``hunt_env.world`` converts at its boundary
with :func:`quat_from_xyzw` / :func:`quat_to_xyzw`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "quat_rotate",
    "quat_from_yaw",
    "quat_from_euler",
    "quat_to_euler",
    "quat_yaw",
    "quat_from_rotvec",
    "quat_integrate",
    "quat_from_xyzw",
    "quat_to_xyzw",
    "rotz",
    "wrap_angle",
    "skew",
]


def quat_multiply(q_AB: np.ndarray, q_BC: np.ndarray) -> np.ndarray:
    """Hamilton product ``q_AC = q_AB * q_BC`` (scalar first)."""
    w1, x1, y1, z1 = q_AB
    w2, x2, y2, z2 = q_BC
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion: ``q_BA = conj(q_AB)``."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with a non-negative scalar part (one representative per rotation)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q!r}")
    q = q / n
    return -q if q[0] < 0 else q


def _float64_items(a):
    """The items of a float64 vector as Python floats (the same IEEE operations as on
    numpy's scalars, cheaper); anything else (float32, symbols) as it is."""
    return a.tolist() if type(a) is np.ndarray and a.dtype == np.float64 and a.ndim == 1 else a


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R_AB`` of ``q_AB``."""
    w, x, y, z = _float64_items(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion ``q_AB`` of a rotation matrix ``R_AB`` (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_rotate(q_AB: np.ndarray, v_B: np.ndarray) -> np.ndarray:
    """``v_A = R_AB v_B`` without forming the matrix."""
    w, x, y, z = q_AB
    a, b, c = v_B
    # t = 2 u x v, result = v + w t + u x t (scalar form: numpy's cross is slow on 3-vectors)
    tx, ty, tz = 2.0 * (y * c - z * b), 2.0 * (z * a - x * c), 2.0 * (x * b - y * a)
    return np.array([a + w * tx + (y * tz - z * ty), b + w * ty + (z * tx - x * tz), c + w * tz + (x * ty - y * tx)])


def quat_from_yaw(psi: float) -> np.ndarray:
    """Pure yaw about +z: the paper's ``[cos(psi/2), 0, 0, sin(psi/2)]``."""
    return np.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``q = q_z(yaw) * q_y(pitch) * q_x(roll)`` (intrinsic Z-Y-X)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ]
    )


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` of ``q`` (intrinsic Z-Y-X), radians."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_yaw(q: np.ndarray) -> float:
    """Yaw (heading of the body x axis projected on the horizontal plane), radians."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_rotvec(phi: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector ``phi`` (axis times angle, radians)."""
    phi = np.asarray(phi, dtype=float)
    angle = float(np.linalg.norm(phi))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]]) / math.sqrt(1.0 + 0.25 * angle * angle)
    s = math.sin(angle / 2) / angle
    return np.array([math.cos(angle / 2), s * phi[0], s * phi[1], s * phi[2]])


def quat_integrate(q_AB: np.ndarray, omega_B: np.ndarray, dt: float) -> np.ndarray:
    """Advance ``q_AB`` by the body rate ``omega_B`` (rad/s) held for ``dt`` seconds."""
    q = quat_multiply(q_AB, quat_from_rotvec(np.asarray(omega_B) * dt))
    return q / np.linalg.norm(q)


def quat_from_xyzw(q_xyzw) -> np.ndarray:
    """PyBullet's scalar-last quaternion to the package's scalar-first one."""
    return np.array([q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]], dtype=float)


def quat_to_xyzw(q: np.ndarray) -> list[float]:
    """The package's scalar-first quaternion to PyBullet's scalar-last one."""
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


def rotz(psi: float) -> np.ndarray:
    """Rotation matrix of a yaw ``psi`` about +z."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(a):
    """Wrap an angle (or array of angles) to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])

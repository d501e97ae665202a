"""Target detector standing in for the paper's YOLO: boxes, confidence, metric depth.

Geometry is exact: the target's box corners are projected into the 320 x 240 detector
image (same field of view and mount as the depth camera).  Occlusion is real: rays from
the camera to five points on the target are cast against the world, and the confidence
scales with the fraction that reach the target unobstructed.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTION_FIELDS
from hunt_env.sensors.params import DetectorParams

_CORNERS = np.array(list(itertools.product((-1, 1), repeat=3)), dtype=float)
# Occlusion probes: the centre and four alternate corners (a tetrahedron, so every face
# and every axis is sampled) pulled 30 % towards it.  Each ray costs ~10 us in Bullet.
_PROBES = np.vstack([np.zeros(3), 0.7 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)])
_N_CORNERS = len(_CORNERS)
_POINTS = np.vstack([_CORNERS, _PROBES])
_RAY_START = 0.25  # m along each ray: start outside the vehicle's own collision shape


class TargetDetector:
    """Produces the ``detection`` vector ``[valid, confidence, u, v, w, h, depth]``.

    :param camera: detector camera (320 x 240).
    :param params: data sheet; ``miss_rate`` and ``false_positive_rate`` are per frame.
    :param noise_scale: multiplies the box and depth noise.
    """

    def __init__(self, camera: CameraParams, params: DetectorParams, noise_scale: float):
        self.camera, self.params, self.scale = camera, params, noise_scale
        self.last_visible_fraction = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.last_visible_fraction = 0.0

    def measure(
        self,
        p_WC: np.ndarray,
        R_WC: np.ndarray,
        target_p_W: np.ndarray | None,
        target_yaw: float,
        half_extents,
        target_body: int | None,
        first_hits,
    ) -> tuple[np.ndarray, float]:
        """Noise-free geometry of the target in the image.

        Returns ``(box [u, v, w, h, depth], visible_fraction)``; visible fraction 0 when
        the target is absent, behind the camera, outside the image or fully occluded.
        """
        cam = self.camera
        if target_p_W is None:
            return np.zeros(5), 0.0
        # Box corners (8) and occlusion probes (5) in one transform to C.
        c, s = math.cos(target_yaw), math.sin(target_yaw)
        local = _POINTS * np.asarray(half_extents)
        points_W = np.empty_like(local)
        points_W[:, 0] = c * local[:, 0] - s * local[:, 1] + target_p_W[0]
        points_W[:, 1] = s * local[:, 0] + c * local[:, 1] + target_p_W[1]
        points_W[:, 2] = local[:, 2] + target_p_W[2]
        points_C = (points_W - p_WC) @ R_WC
        z = points_C[:, 2]
        centre_z = float(z[_N_CORNERS])  # the first probe is the centre
        if centre_z <= cam.near or z[:_N_CORNERS].min() <= 0.05:
            return np.zeros(5), 0.0
        zs = np.maximum(z, 1e-6)
        u = cam.fx * points_C[:, 0] / zs + cam.cx
        v = cam.fy * points_C[:, 1] / zs + cam.cy
        u0, u1 = min(max(u[:_N_CORNERS].min(), 0.0), cam.width), min(max(u[:_N_CORNERS].max(), 0.0), cam.width)
        v0, v1 = min(max(v[:_N_CORNERS].min(), 0.0), cam.height), min(max(v[:_N_CORNERS].max(), 0.0), cam.height)
        if u1 - u0 < 1.0 or v1 - v0 < 1.0:
            return np.zeros(5), 0.0
        pu, pv, pz = u[_N_CORNERS:], v[_N_CORNERS:], z[_N_CORNERS:]
        in_view = (pz > cam.near) & (pu >= 0) & (pu <= cam.width) & (pv >= 0) & (pv <= cam.height)
        if not in_view.any():
            return np.zeros(5), 0.0
        probes_W = points_W[_N_CORNERS:][in_view]
        rays = probes_W - p_WC
        dist = np.sqrt(np.einsum("ij,ij->i", rays, rays))[:, None]
        start = p_WC + rays / dist * np.minimum(_RAY_START, 0.5 * dist)
        end = probes_W + rays / dist * 0.05  # just past the probe, into the target
        hits = first_hits(start, end)
        visible = float(np.count_nonzero(hits == target_body)) / len(_PROBES)
        box = np.array([0.5 * (u0 + u1), 0.5 * (v0 + v1), u1 - u0, v1 - v0, centre_z])
        return box, visible

    def read(self, box: np.ndarray, visible: float, omega_B: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Turn the geometry into a (noisy, possibly missed or spurious) detection."""
        p, s, cam = self.params, self.scale, self.camera
        self.last_visible_fraction = visible
        out = np.zeros(len(DETECTION_FIELDS), dtype=np.float32)
        if visible > 0:
            distance = float(box[4])
            conf = (
                visible * math.exp(-distance / p.range_scale) * math.exp(-float(np.linalg.norm(omega_B)) / p.rate_scale)
            )
            if conf >= p.min_confidence and rng.random() >= p.miss_rate:
                noisy = box.copy()
                noisy[:4] += rng.normal(0.0, p.box_noise * s, 4)
                noisy[2:4] = np.maximum(noisy[2:4], 1.0)
                noisy[4] = max(cam.near, distance + rng.normal(0.0, p.depth_noise * s * distance**2))
                out[0], out[1], out[2:] = 1.0, conf, noisy
                return out
        if rng.random() < p.false_positive_rate:
            w, h = rng.uniform(4, 40, 2)
            out[0], out[1] = 1.0, rng.uniform(p.min_confidence, 0.4)
            out[2:] = [
                rng.uniform(w / 2, cam.width - w / 2),
                rng.uniform(h / 2, cam.height - h / 2),
                w,
                h,
                rng.uniform(2.0, cam.far),
            ]
        return out


def camera_pose(camera: CameraParams, p_WB: np.ndarray, R_WB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(p_WC, R_WC)`` of a body-mounted camera, given the body pose ``p_WB``, ``R_WB``."""
    return p_WB + R_WB @ np.asarray(camera.p_BC), R_WB @ camera.R_BC

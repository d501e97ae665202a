"""Target detector standing in for the paper's YOLO: boxes, confidence, metric depth.

Geometry is exact: the target's box corners are projected into the 320 x 240 detector
image (same field of view and mount as the depth camera).  Occlusion is real: rays from
the camera to five points on the target are cast against the world, and the confidence
scales with the fraction that reach the target unobstructed.

Under ``realism="field"`` (:mod:`hunt_env.realism`) a box must be ``min_box`` pixels on
its shorter side to be reported, and misses and false positives come in bursts
(:class:`~hunt_env.sensors.bursts.BurstChain`: the data sheet's per-frame rates as their
long-run shares); a false-positive burst repeats one spurious box.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTION_FIELDS
from hunt_env.sensors.bursts import BurstChain
from hunt_env.sensors.params import DetectorParams

_CORNERS = np.array(list(itertools.product((-1, 1), repeat=3)), dtype=float)
# Occlusion probes: the centre and four alternate corners (a tetrahedron, so every face
# and every axis is sampled) pulled 30 % towards it.  Five rays: each is a Bullet ray test.
_PROBES = np.vstack([np.zeros(3), 0.7 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)])
_N_CORNERS = len(_CORNERS)
_POINTS = np.vstack([_CORNERS, _PROBES])
_RAY_START = 0.25  # m along each ray: start outside the vehicle's own collision shape


class TargetDetector:
    """Produces the ``detection`` vector ``[valid, confidence, u, v, w, h, depth]``.

    :param camera: detector camera (320 x 240).
    :param params: data sheet; ``miss_rate`` and ``false_positive_rate`` are per frame.
    :param noise_scale: multiplies the box and depth noise.
    :param min_box: shortest box side reported [px]; 0: any box of a pixel or more.
    :param miss_burst_frames: mean length of a miss burst [frames]; 0: i.i.d. misses.
    :param false_positive_burst_frames: mean length of a false-positive burst [frames];
        0: i.i.d. false positives.
    """

    def __init__(
        self,
        camera: CameraParams,
        params: DetectorParams,
        noise_scale: float,
        min_box: float = 0.0,
        miss_burst_frames: float = 0.0,
        false_positive_burst_frames: float = 0.0,
    ):
        self.camera, self.params, self.scale = camera, params, noise_scale
        self.min_box = float(min_box)
        self._miss = BurstChain("miss_burst_frames", params.miss_rate, miss_burst_frames) if miss_burst_frames else None
        self._spurious = (
            BurstChain("false_positive_burst_frames", params.false_positive_rate, false_positive_burst_frames)
            if false_positive_burst_frames
            else None
        )
        self._miss_rng: np.random.Generator | None = None
        self._spurious_rng: np.random.Generator | None = None
        self._spurious_box: np.ndarray | None = None  # the box of the false-positive burst in progress
        self.last_visible_fraction = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.last_visible_fraction = 0.0

    def reset_statistics(self, miss_rng: np.random.Generator | None, spurious_rng: np.random.Generator | None) -> None:
        """Start an episode's burst chains in their stationary distributions, each on its
        own stream (only where its knob is on)."""
        self._spurious_box = None
        if self._miss is not None:
            self._miss_rng = miss_rng
            self._miss.reset(miss_rng)
        if self._spurious is not None:
            self._spurious_rng = spurious_rng
            self._spurious.reset(spurious_rng)

    def large_enough(self, box: np.ndarray) -> bool:
        """Whether a box ``[u, v, w, h, depth]`` is at least ``min_box`` on its shorter side."""
        return self.min_box == 0.0 or min(float(box[2]), float(box[3])) >= self.min_box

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
        # the chains advance every frame, whether the target is in view or not
        missed = self._miss.step(self._miss_rng) if self._miss is not None else None
        spurious = self._spurious.step(self._spurious_rng) if self._spurious is not None else None
        if not spurious:
            self._spurious_box = None
        if visible > 0 and self.large_enough(box):
            distance = float(box[4])
            conf = (
                visible * math.exp(-distance / p.range_scale) * math.exp(-float(np.linalg.norm(omega_B)) / p.rate_scale)
            )
            if conf >= p.min_confidence and (rng.random() >= p.miss_rate if missed is None else not missed):
                noisy = box.copy()
                noisy[:4] += rng.normal(0.0, p.box_noise * s, 4)
                noisy[2:4] = np.maximum(noisy[2:4], 1.0)
                noisy[4] = max(cam.near, distance + rng.normal(0.0, p.depth_noise * s * distance**2))
                out[0], out[1], out[2:] = 1.0, conf, noisy
                return out
        if spurious is None:
            if rng.random() < p.false_positive_rate:
                out[:] = self._draw_spurious(rng)
        elif spurious:
            if self._spurious_box is None:
                self._spurious_box = self._draw_spurious(self._spurious_rng)
            out[:] = self._spurious_box
        return out

    def _draw_spurious(self, rng: np.random.Generator) -> np.ndarray:
        """A spurious detection anywhere in the image: box 4-40 px, confidence up to 0.4."""
        p, cam = self.params, self.camera
        out = np.zeros(len(DETECTION_FIELDS), dtype=np.float32)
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

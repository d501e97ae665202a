"""Depth camera (RealSense D455-like): rendered z-depth, noise growing with d^2, holes."""

from __future__ import annotations

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.sensors.params import DepthParams


class DepthCamera:
    """Turns a clean rendered z-depth image into a sensor reading.

    ``d' = d + N(0, (k d^2)^2)``; pixels outside ``[near, far]`` and a random
    ``missing`` fraction read 0 (no return), as a RealSense reports them.
    """

    def __init__(self, camera: CameraParams, params: DepthParams, noise_scale: float):
        self.camera, self.params, self.scale = camera, params, noise_scale

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def read(self, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        p, s, cam = self.params, self.scale, self.camera
        d = clean.copy()
        if s > 0:
            d = clean + rng.standard_normal(clean.shape) * (p.per_depth_sq * s) * clean * clean
            holes = rng.random(clean.shape) < p.missing * min(s, 1.0)
            d[holes] = 0.0
        d[(clean <= 0) | (d < cam.near) | (d > cam.far)] = 0.0
        return d.astype(np.float32)

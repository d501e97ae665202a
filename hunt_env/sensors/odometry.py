"""Visual-odometry body velocity (optical flow + stereo scale in the paper)."""

from __future__ import annotations

import numpy as np

from hunt_env.sensors.params import OdometryParams
from hunt_env.sensors.truth import Truth


class VisualOdometry:
    """``v_B`` with noise growing with speed and scene depth; drops out on bare views.

    ``structure`` is the fraction of depth pixels with a return (or, with the depth camera
    off, a ground-plane proxy computed by the environment); ``median_depth`` sets how far
    the tracked features are [m].
    """

    def __init__(self, params: OdometryParams, noise_scale: float):
        self.params, self.scale = params, noise_scale

    def reset(self, rng: np.random.Generator) -> None:
        pass  # memoryless: each frame is an independent two-view estimate

    def read(
        self, truth: Truth, structure: float, median_depth: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, bool]:
        p, s = self.params, self.scale
        if structure < p.min_structure or rng.random() < p.dropout:
            return np.zeros(3), False
        v_B = truth.R_WB.T @ truth.v_WB
        sigma = (p.base + p.per_speed * float(np.linalg.norm(v_B)) + p.per_depth * median_depth) * s
        return v_B + rng.normal(0.0, sigma, 3), True

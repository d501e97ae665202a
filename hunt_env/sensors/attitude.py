"""Flight-controller attitude ``q_RB``: accurate roll/pitch, yaw relative to take-off, drifting."""

from __future__ import annotations

import numpy as np

from hunt_env.frames import quat_from_rotvec, quat_from_yaw, quat_multiply, quat_normalize
from hunt_env.sensors.params import AttitudeParams
from hunt_env.sensors.truth import Truth


class AttitudeSensor:
    """``q_RB = q_z(drift) * q_z(-psi0) * q_WB * noise``: what a PixRacer's estimator gives.

    The yaw drift is a random walk; roll and pitch carry small white noise only (gravity
    keeps them observable on the flight controller).
    """

    def __init__(self, params: AttitudeParams, noise_scale: float):
        self.params, self.scale = params, noise_scale
        self.yaw_drift = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.yaw_drift = 0.0

    def read(self, truth: Truth, dt: float, rng: np.random.Generator) -> np.ndarray:
        p, s = self.params, self.scale
        self.yaw_drift += rng.normal(0.0, p.yaw_drift_walk * s * np.sqrt(dt))
        q_RW = quat_from_yaw(self.yaw_drift - truth.psi0)
        noise = quat_from_rotvec(rng.normal(0.0, 1.0, 3) * np.array([p.tilt_noise, p.tilt_noise, p.yaw_noise]) * s)
        return quat_normalize(quat_multiply(quat_multiply(q_RW, truth.q_WB), noise))

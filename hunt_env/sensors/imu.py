"""IMU: accelerometer (specific force in B) and gyroscope, white noise plus bias random walk."""

from __future__ import annotations

import numpy as np

from hunt_env.sensors.params import ImuParams
from hunt_env.sensors.truth import Truth


class Imu:
    """Reads ``accel = R_WB^T (a_WB + g e_z) + b_a + n_a`` and ``gyro = omega_B + b_g + n_g``.

    :param params: data sheet (1-sigma values at ``noise_scale = 1``).
    :param noise_scale: multiplies every standard deviation (0: clean).
    :param gravity: [m/s^2].
    :param white_noise_factor: multiplies the white-noise sigmas per sample: 1 reads the
        data sheet per sample; ``sqrt(ctrl_freq / 50 Hz)`` reads it as densities at
        50 Hz (``realism`` knob ``imu_noise_density``).
    """

    def __init__(self, params: ImuParams, noise_scale: float, gravity: float, white_noise_factor: float = 1.0):
        self.params, self.scale, self.g = params, noise_scale, gravity
        self.white_noise_factor = float(white_noise_factor)
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)

    def reset(self, rng: np.random.Generator) -> None:
        p, s = self.params, self.scale
        self.b_a = rng.normal(0.0, p.accel_bias_init * s, 3)
        self.b_g = rng.normal(0.0, p.gyro_bias_init * s, 3)

    def read(self, truth: Truth, dt: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        p, s = self.params, self.scale
        self.b_a += rng.normal(0.0, p.accel_bias_walk * s * np.sqrt(dt), 3)
        self.b_g += rng.normal(0.0, p.gyro_bias_walk * s * np.sqrt(dt), 3)
        R_WB = truth.R_WB
        f_B = R_WB.T @ (truth.a_WB + np.array([0.0, 0.0, self.g]))
        k = self.white_noise_factor  # exactly 1 unless the noise is a density
        accel = f_B + self.b_a + rng.normal(0.0, p.accel_noise * s * k, 3)
        gyro = truth.omega_B + self.b_g + rng.normal(0.0, p.gyro_noise * s * k, 3)
        return accel, gyro

"""Barometric altitude above the take-off ground, with bias and noise."""

from __future__ import annotations

import numpy as np

from hunt_env.sensors.params import BarometerParams
from hunt_env.sensors.truth import Truth


class Barometer:
    """``altitude = z_WB + b_p + n``, the bias starting random and walking slowly."""

    def __init__(self, params: BarometerParams, noise_scale: float):
        self.params, self.scale = params, noise_scale
        self.bias = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.bias = float(rng.normal(0.0, self.params.bias_init * self.scale))

    def read(self, truth: Truth, dt: float, rng: np.random.Generator) -> float:
        p, s = self.params, self.scale
        self.bias += float(rng.normal(0.0, p.bias_walk * s * np.sqrt(dt)))
        return float(truth.p_WB[2] + self.bias + rng.normal(0.0, p.noise * s))

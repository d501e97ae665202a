"""Barometric altitude above the take-off ground, with bias, noise and, under
``realism="field"``, the dynamic-pressure error of the airspeed."""

from __future__ import annotations

import numpy as np

from hunt_env.sensors.params import BarometerParams
from hunt_env.sensors.truth import Truth
from hunt_env.vehicle import STANDARD_GRAVITY


class Barometer:
    """``altitude = z_WB + b_p + n - k |v_air|^2 / (2 g)``, the bias starting random and
    walking slowly.

    The last term is the static port reading a share ``k`` of the dynamic pressure
    ``rho |v_air|^2 / 2`` (``v_air = v_WB - wind_W``, the wind when there is one), as an
    altitude ``dp / (rho g)``: 0.51 m at 10 m/s for ``k = 0.1``.  It is a property of the
    airframe, not of the data sheet: ``k`` is a realism knob
    (``barometer_airspeed_coefficient``), unpublished, and ``noise_scale`` does not
    scale it.

    :param params: data sheet.
    :param noise_scale: multiplies the noise and the bias.
    :param airspeed_coefficient: ``k`` (0: no airspeed error).
    :param gravity: ``g`` [m/s^2].
    """

    def __init__(
        self,
        params: BarometerParams,
        noise_scale: float,
        airspeed_coefficient: float = 0.0,
        gravity: float = STANDARD_GRAVITY,
    ):
        self.params, self.scale = params, noise_scale
        self.airspeed_coefficient, self.gravity = float(airspeed_coefficient), float(gravity)
        self.bias = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.bias = float(rng.normal(0.0, self.params.bias_init * self.scale))

    def read(self, truth: Truth, dt: float, rng: np.random.Generator) -> float:
        p, s = self.params, self.scale
        self.bias += float(rng.normal(0.0, p.bias_walk * s * np.sqrt(dt)))
        altitude = float(truth.p_WB[2] + self.bias + rng.normal(0.0, p.noise * s))
        if self.airspeed_coefficient == 0.0:
            return altitude
        return altitude + self.airspeed_error(truth)

    def airspeed_error(self, truth: Truth) -> float:
        """``-k |v_air|^2 / (2 g)`` [m] at ``truth``."""
        v_air = truth.v_WB if truth.wind_W is None else truth.v_WB - truth.wind_W
        return -self.airspeed_coefficient * float(v_air @ v_air) / (2.0 * self.gravity)

"""Wind of :mod:`hunt_env.realism`: a mean wind per episode plus Dryden gusts.

The gusts are the Dryden model's first-order form: per axis, white noise through the
shaping filter ``H(s) = sigma sqrt(2 tau) / (1 + tau s)``, a Gauss-Markov process of
standard deviation ``sigma`` and autocorrelation ``exp(-|lag| / tau)``, with the
correlation time ``tau = L / V`` of the frozen turbulence field (length scale ``L``)
passing the vehicle at the airspeed ``V``.  It is integrated at the physics rate by its
exact discretisation, ``g_k+1 = a g_k + sigma sqrt(1 - a^2) n_k`` with
``a = exp(-dt / tau)``, and starts from its stationary distribution.

The axes are the mean wind's (u along it, v across it, both horizontal, w up): the
direction the mean wind blows towards is drawn relative to the take-off heading, so a
rotated world flies the same wind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from hunt_env.realism import RealismParams

__all__ = ["Turbulence", "low_altitude_turbulence", "Wind", "draw_wind", "CALM_INFO", "MIN_TURBULENCE_AIRSPEED"]

_FT = 0.3048  # m per foot: MIL-F-8785C writes the low-altitude model in feet
#: The low-altitude model holds from 10 ft to 1000 ft; lower and higher altitudes use the
#: nearest end [m].
_LOW_ALTITUDE_RANGE = (10.0 * _FT, 1000.0 * _FT)
#: Slowest airspeed of the correlation times ``tau = L / V`` [m/s]: a hovering vehicle in
#: calm air still sees the gust field change.
MIN_TURBULENCE_AIRSPEED = 1.0
#: Blocks of white noise drawn at once (normals per axis).
_BLOCK = 1024


@dataclass(frozen=True)
class Turbulence:
    """Dryden gust parameters along (u, v, w) = (along the mean wind, across it, up).

    :param sigma: standard deviations [m/s].
    :param length_scale: turbulence length scales ``L`` [m].
    :param airspeed: the airspeed ``V`` the field passes at [m/s].
    """

    sigma: tuple[float, float, float]
    length_scale: tuple[float, float, float]
    airspeed: float

    @property
    def time_constant(self) -> tuple[float, float, float]:
        """Correlation times ``tau = L / V`` [s]."""
        return tuple(L / self.airspeed for L in self.length_scale)


def low_altitude_turbulence(altitude: float, horizontal_sigma: float, airspeed: float) -> Turbulence:
    """MIL-F-8785C low-altitude Dryden turbulence at ``altitude`` [m] (clamped to
    10-1000 ft), of horizontal intensity ``horizontal_sigma`` [m/s].

    With ``h`` in feet: ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4`` (so
    ``sigma_w`` follows from the horizontal one), ``L_w = h`` and
    ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``.  At 2 m (clamped to 10 ft): ``sigma_w =
    0.51 sigma_u``, ``L_u = 23.1 m``, ``L_w = 3.0 m``; at 12 m: ``sigma_w = 0.54 sigma_u``,
    ``L_u = 78 m``, ``L_w = 12 m``.  ``airspeed`` [m/s] is floored at
    :data:`MIN_TURBULENCE_AIRSPEED`.
    """
    lo, hi = _LOW_ALTITUDE_RANGE
    h_ft = min(max(float(altitude), lo), hi) / _FT
    base = 0.177 + 0.000823 * h_ft
    sigma_w = horizontal_sigma * base**0.4
    L_uv = h_ft / base**1.2 * _FT
    return Turbulence(
        sigma=(horizontal_sigma, horizontal_sigma, sigma_w),
        length_scale=(L_uv, L_uv, h_ft * _FT),
        airspeed=max(float(airspeed), MIN_TURBULENCE_AIRSPEED),
    )


class Wind:
    """The wind velocity in W at each physics step: the mean plus the gusts.

    :param mean_W: mean wind in W [m/s] (horizontal).
    :param direction: heading of the gust axes' u in W [rad] (the mean wind's direction).
    :param turbulence: the gusts (zero sigma: none).
    :param dt: physics step [s].
    :param rng: the wind's own stream.
    """

    def __init__(self, mean_W, direction: float, turbulence: Turbulence, dt: float, rng: np.random.Generator):
        self.mean_W = tuple(float(v) for v in mean_W)
        self.direction = float(direction)
        self.turbulence = turbulence
        self._rng = rng
        self._c, self._s = math.cos(direction), math.sin(direction)
        self._a = tuple(math.exp(-dt / tau) for tau in turbulence.time_constant)
        self._b = tuple(sig * math.sqrt(1.0 - a * a) for sig, a in zip(turbulence.sigma, self._a))
        self.gusts = any(s > 0.0 for s in turbulence.sigma)
        # stationary start: the episode begins inside the gust process, not in calm air
        self._g = [float(v) for v in rng.standard_normal(3) * np.asarray(turbulence.sigma)] if self.gusts else [0.0] * 3
        self._rows: list = []  # the winds of the current block of physics steps
        self._k = 0
        self.current_W = self._compose()

    def _compose(self) -> tuple[float, float, float]:
        gu, gv, gw = self._g
        mx, my, mz = self.mean_W
        return (mx + self._c * gu - self._s * gv, my + self._s * gu + self._c * gv, mz + gw)

    def step(self) -> tuple[float, float, float]:
        """Advance the gusts by one physics step; the wind in W [m/s] during it."""
        if self.gusts:
            if self._k >= len(self._rows):
                self._next_block()
            self.current_W = self._rows[self._k]
            self._k += 1
        return self.current_W

    def _next_block(self) -> None:
        """The next :data:`_BLOCK` physics steps' winds at once: the recursion
        ``g <- a g + b n`` per axis by ``scipy.signal.lfilter`` (the same two products
        and sum per step as one step at a time), then composed into W."""
        noise = self._rng.standard_normal((_BLOCK, 3))
        g = np.empty((_BLOCK, 3))
        for i in range(3):
            a = self._a[i]
            g[:, i], _ = lfilter([self._b[i]], [1.0, -a], noise[:, i], zi=[a * self._g[i]])
        self._g = g[-1].tolist()
        mx, my, mz = self.mean_W
        c, s = self._c, self._s
        winds = np.stack((mx + c * g[:, 0] - s * g[:, 1], my + s * g[:, 0] + c * g[:, 1], mz + g[:, 2]), axis=1)
        self._rows = [tuple(row) for row in winds.tolist()]
        self._k = 0

    def as_info(self) -> dict[str, float | tuple[float, ...]]:
        """The episode's wind as plain numbers."""
        t = self.turbulence
        return {
            "mean_wind_W": self.mean_W,
            "mean_wind_speed": math.hypot(self.mean_W[0], self.mean_W[1]),
            "gust_sigma": t.sigma,
            "gust_time_constant": t.time_constant,
        }


#: The reset info of an episode without wind.
CALM_INFO: dict[str, float | tuple[float, ...]] = {
    "mean_wind_W": (0.0, 0.0, 0.0),
    "mean_wind_speed": 0.0,
    "gust_sigma": (0.0, 0.0, 0.0),
    "gust_time_constant": (0.0, 0.0, 0.0),
}


def draw_wind(
    realism: RealismParams,
    altitude: float,
    speed: float,
    start_yaw: float,
    dt: float,
    rng: np.random.Generator,
) -> Wind:
    """One episode's wind: the mean speed uniform in ``[0, max_wind_speed]`` and its
    direction uniform relative to the take-off heading ``start_yaw`` [rad] (two draws, in
    that order), then the gusts at the loiter ``altitude`` [m] with the airspeed
    ``V = sqrt(speed^2 + U^2)``, the RMS of the loiter ``speed`` [m/s] and the mean wind
    ``U`` over the relative directions."""
    U = float(rng.uniform(0.0, realism.max_wind_speed))
    direction = start_yaw + float(rng.uniform(-math.pi, math.pi))
    mean_W = (U * math.cos(direction), U * math.sin(direction), 0.0)
    turbulence = low_altitude_turbulence(altitude, realism.gust_intensity, math.hypot(speed, U))
    return Wind(mean_W, direction, turbulence, dt, rng)

"""Robust margins of the look-ahead rows for the published disturbance bounds.

The look-ahead (:mod:`policies.safety_filter.model`) predicts with the published vehicle
in still air.  Under ``realism="field"`` the plant's mass, thrust constant and drag lie
in published ranges (:class:`hunt_env.realism.DisturbanceBounds`) and a wind blows of at
most a published mean speed with gusts.  The filter never reads the episode's draw; it
bounds the acceleration the prediction can miss by and carries the position error that
leaves along the look-ahead as a margin on every distance row (added to ``r_safe`` and to
the ground clearance), so that a row held for the nominal prediction holds for every
plant and wind in the ranges (to the first order of the brake's velocity loop).

The acceleration error for a true thrust-per-mass ratio within ``(1 +- e_T) / (1 -+ e_m)``
of the published one, a drag within ``1 +- e_d`` of it and an airspeed off by the wind::

    a_err(a_T, s) = eps a_T + d_max (w + 3 sigma_g) + e_d d s
    eps = (1 + e_T) / (1 - e_m) - 1,   d = max(body_drag) / m,   d_max = d (1 + e_d) / (1 - e_m)

with ``a_T`` the thrust acceleration the phase commands (the action: up to full thrust;
the brake: at most ``g / cos(brake_max_tilt)``), ``s`` the speed and ``w``, ``sigma_g`` the
wind bound and gust intensity (two standard deviations of gust).  The filter reads the
thrust ratio from the accelerometer, so ``eps`` is that estimate's error
(:data:`THRUST_RATIO_RESIDUAL`, 5 %), not the whole range's (20 % under ``FIELD``).  Over the commands
in flight and the action's period (``t <= t_a``) the error is open loop,
``delta = a_err t^2 / 2``; under the brake, a velocity loop of gain ``k`` (the smaller of
the brake's horizontal and vertical gains), the velocity error ``v_e`` left by the
action decays and a constant acceleration error settles at ``a_err / k``::

    delta(t_a + s) = delta(t_a) + v_e (1 - exp(-k s)) / k + a_b / k (s - (1 - exp(-k s)) / k)

With every bound zero the margins are exactly zero and the rows the nominal ones.
"""

from __future__ import annotations

import math

import numpy as np

from hunt_env.realism import NO_DISTURBANCE, DisturbanceBounds
from hunt_env.vehicle import VehicleParams
from policies.safety_filter.config import SafetyFilterConfig

__all__ = ["GUST_SIGMAS", "acceleration_error", "position_margins"]

#: Gust standard deviations the wind bound adds to the mean wind.
GUST_SIGMAS = 2.0
#: The thrust ratio's error once the filter reads it from the accelerometer
#: (:meth:`policies.safety_filter.estimate.OnboardEstimate.observe_thrust`): the ratio
#: the margins carry in place of the published range's (random thrusts under field
#: realism read within 5 % of the drawn plant's).
THRUST_RATIO_RESIDUAL = 0.05


def acceleration_error(
    vehicle: VehicleParams, bounds: DisturbanceBounds, thrust_accel: float, speed: float, adapted: bool = True
) -> float:
    """The largest acceleration error [m/s^2] of the nominal model under ``bounds``
    (module docstring) at the thrust acceleration ``thrust_accel`` [m/s^2] and the speed
    ``speed`` [m/s]; with ``adapted`` the thrust ratio is the filter's estimate, off by
    at most :data:`THRUST_RATIO_RESIDUAL` (never more than the range's own ``eps``)."""
    if not bounds.any:
        return 0.0
    m_low = 1.0 - bounds.mass
    eps = bounds.thrust_ratio_range[1] - 1.0
    if adapted:
        eps = min(eps, THRUST_RATIO_RESIDUAL)
    d = max(vehicle.body_drag) / vehicle.mass
    d_max = d * (1.0 + bounds.drag) / m_low
    wind = bounds.wind_speed + GUST_SIGMAS * bounds.gust_intensity
    return eps * thrust_accel + d_max * wind + bounds.drag * d * speed


def position_margins(
    vehicle: VehicleParams,
    config: SafetyFilterConfig,
    bounds: DisturbanceBounds | None,
    times_s: np.ndarray,
    period_s: float,
    inflight_s: float,
    speed: float,
) -> np.ndarray:
    """The margin [m] at each of ``times_s`` (the look-ahead's block times, from the
    command given now, the action's period ``period_s`` first) for a prediction that
    starts ``inflight_s`` before the command arrives (the commands in flight), at the
    speed ``speed`` [m/s] (module docstring); zeros when ``bounds`` are none."""
    t = np.asarray(times_s, dtype=float)
    bounds = bounds or NO_DISTURBANCE
    if not bounds.any:
        return np.zeros(t.shape)
    g = vehicle.gravity
    a_u = acceleration_error(vehicle, bounds, vehicle.thrust_to_weight * g, speed)
    a_b = acceleration_error(vehicle, bounds, g / math.cos(config.brake_max_tilt), speed)
    k = min(config.brake_k_v, config.brake_k_vz)
    t_a = inflight_s + period_s  # open loop: the commands in flight, then the action
    tt = t + inflight_s
    open_loop = 0.5 * a_u * np.minimum(tt, t_a) ** 2
    s = np.maximum(tt - t_a, 0.0)
    decay = (1.0 - np.exp(-k * s)) / k
    return open_loop + a_u * t_a * decay + (a_b / k) * (s - decay)

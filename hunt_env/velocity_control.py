"""The published onboard velocity controller of the ``velocity`` action type.

A ``velocity`` action commands a velocity in the heading frame H and a yaw rate.  H is
the instantaneous relative frame of the vehicle's own heading: gravity aligned (z up),
x along the body's current heading projected on the horizontal, y to its left.  Its
axes are therefore *forward, lateral, vertical*; no world yaw enters it.

Once per control step the controller reads only the onboard observation the policy
acted on: the attitude ``q_RB`` (its roll and pitch; the yaw of R cancels in H), the
visual-odometry body velocity (held between camera frames, as the observation holds
it) and nothing else, and returns a collective-thrust-and-body-rate command that the
``ctbr`` rate loop (:func:`hunt_env.vehicle.rate_controller`) then tracks at every
physics substep::

    v_H     = R_HB v_B                                     (VO velocity in H)
    a_H     = K_v (v_cmd_H - v_H) + g e_z + a_ff           (desired acceleration)
    a_ff    = R_HB diag(d) R_HB^T v_cmd_H / m + r_cmd e_z x v_cmd_H
              (the published body drag ``d`` and the turn of H at the yaw rate)
    a_H,xy  limited to |a_H,xy| <= a_H,z tan(max_tilt),    a_H,z in [a_min, a_max]
    F       = m a_H . z_B                                  (collective thrust, clipped)
    z_d     = a_H / |a_H|
    omega_xy = K_tilt (R_HB^T (z_B x z_d))_xy              (tilt towards z_d)
    omega_z  = r_cmd                                       (commanded yaw rate)

A policy flying ``velocity`` gets a vehicle that holds altitude and attitude by itself:
the zero action hovers.  The gains and limits are published
(:data:`VELOCITY_CONTROL`), like the rate loop's, so a controller or a model may use them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hunt_env.frames import quat_to_rotmat
from hunt_env.validation import check_in_range, check_positive
from hunt_env.vehicle import VehicleParams

__all__ = [
    "VelocityControlParams",
    "VELOCITY_CONTROL",
    "heading_rotation",
    "heading_of",
    "velocity_law",
    "velocity_controller",
    "velocity_command_for",
    "velocity_commands_for",
    "NUMPY_OPS",
    "CASADI_OPS",
]

_MOTORS = 4


@dataclass(frozen=True)
class VelocityControlParams:
    """Scales, gains and limits of the onboard velocity controller.

    :param max_velocity: velocity of a full-scale action (forward, lateral, vertical) [m/s].
    :param max_yaw_rate: yaw rate of a full-scale action [rad/s].
    :param velocity_gain: ``K_v`` per H axis [1/s].
    :param tilt_gain: ``K_tilt``: body rate per radian of tilt error [1/s].
    :param max_tilt: tilt the controller asks for at most [rad].
    :param min_vertical_accel: lower bound of ``a_H,z`` [m/s^2] (keeps thrust positive).
    :param max_vertical_accel: upper bound of ``a_H,z`` [m/s^2].
    """

    max_velocity: tuple[float, float, float] = (10.0, 5.0, 3.0)
    max_yaw_rate: float = 1.5
    velocity_gain: tuple[float, float, float] = (2.0, 2.0, 3.0)
    tilt_gain: float = 8.0
    max_tilt: float = math.radians(40.0)
    min_vertical_accel: float = 3.0
    max_vertical_accel: float = 20.0

    def __post_init__(self):
        for name in ("max_velocity", "velocity_gain"):
            values = getattr(self, name)
            if len(values) != 3:
                raise ValueError(f"VelocityControlParams.{name} must have 3 entries, got {values!r}")
            for v in values:
                check_positive(f"VelocityControlParams.{name}", v)
        for name in ("max_yaw_rate", "tilt_gain", "min_vertical_accel"):
            check_positive(f"VelocityControlParams.{name}", getattr(self, name))
        check_in_range("VelocityControlParams.max_tilt", self.max_tilt, 0.05, math.radians(70.0))
        if self.max_vertical_accel <= self.min_vertical_accel:
            raise ValueError(
                f"VelocityControlParams.max_vertical_accel ({self.max_vertical_accel}) must exceed "
                f"min_vertical_accel ({self.min_vertical_accel})"
            )


#: The published controller of every environment's ``velocity`` action.
VELOCITY_CONTROL = VelocityControlParams()


def heading_rotation(q_RB: np.ndarray) -> np.ndarray:
    """``R_HB`` (3, 3): body axes in the heading frame H (the yaw of ``q_RB`` removed)."""
    R_RB = quat_to_rotmat(np.asarray(q_RB, dtype=float))
    return heading_of(R_RB, NUMPY_OPS) @ R_RB


def heading_of(R_RB, ops) -> Any:
    """``R_HR`` (3, 3): the yaw of ``R_RB`` undone, ``H = Rz(-psi) R`` with ``psi`` the
    heading of the body's x axis (NumPy or CasADi, by ``ops``)."""
    norm = ops.sqrt(R_RB[0, 0] ** 2 + R_RB[1, 0] ** 2 + 1e-12)
    c, s = R_RB[0, 0] / norm, R_RB[1, 0] / norm
    return ops.matrix([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def velocity_law(vehicle: VehicleParams, params: VelocityControlParams, v_cmd_H, yaw_rate_cmd, R_HB, v_H, ops):
    """The controller's law (module docstring) on the heading-frame attitude ``R_HB`` and
    velocity ``v_H``: ``(collective [N], omega_cmd_B (3,))``, unclipped rates.  One
    function for the environment (``NUMPY_OPS``) and the safety filter's model
    (``CASADI_OPS``)."""
    gain = ops.vector(params.velocity_gain)
    R_BH = ops.transpose(R_HB)
    drag_H = R_HB @ (ops.vector(vehicle.body_drag) * (R_BH @ v_cmd_H)) / vehicle.mass
    turn_H = ops.stack([-yaw_rate_cmd * v_cmd_H[1], yaw_rate_cmd * v_cmd_H[0], 0.0])
    a_H = gain * (v_cmd_H - v_H) + drag_H + turn_H
    a_z = ops.fmin(ops.fmax(a_H[2] + vehicle.gravity, params.min_vertical_accel), params.max_vertical_accel)
    horizontal = ops.sqrt(a_H[0] ** 2 + a_H[1] ** 2 + 1e-12)
    scale = ops.fmin(1.0, a_z * math.tan(params.max_tilt) / horizontal)
    a_H = ops.stack([a_H[0] * scale, a_H[1] * scale, a_z])
    z_B = R_HB[:, 2]
    collective = ops.fmin(ops.fmax(vehicle.mass * ops.dot(a_H, z_B), 0.0), _MOTORS * vehicle.max_motor_thrust)
    z_d = a_H / ops.sqrt(ops.dot(a_H, a_H))
    e_B = R_BH @ ops.cross(z_B, z_d)
    omega_cmd_B = ops.stack([params.tilt_gain * e_B[0], params.tilt_gain * e_B[1], yaw_rate_cmd])
    return collective, omega_cmd_B


def velocity_controller(
    vehicle: VehicleParams,
    v_cmd_H: np.ndarray,
    yaw_rate_cmd: float,
    observation: dict,
    params: VelocityControlParams = VELOCITY_CONTROL,
) -> tuple[float, np.ndarray]:
    """``(collective [N], omega_cmd_B [rad/s] (3,))`` of the velocity command (module
    docstring) from the observation's ``attitude`` and ``velocity``; the rates clipped to
    ``max_body_rate``."""
    R_HB = heading_rotation(observation["attitude"])
    v_H = R_HB @ np.asarray(observation["velocity"], dtype=float)
    collective, omega = velocity_law(
        vehicle, params, np.asarray(v_cmd_H, dtype=float), float(yaw_rate_cmd), R_HB, v_H, NUMPY_OPS
    )
    limit = np.asarray(vehicle.max_body_rate)
    return float(collective), np.clip(omega, -limit, limit)


def velocity_command_for(
    vehicle: VehicleParams,
    collective: float,
    omega_cmd_B: np.ndarray,
    observation: dict,
    params: VelocityControlParams = VELOCITY_CONTROL,
) -> tuple[np.ndarray, float]:
    """The law's inverse: ``(v_cmd_H [m/s] (3,), yaw rate [rad/s])`` that
    :func:`velocity_controller` turns into the ``ctbr`` command ``(collective [N],
    omega_cmd_B [rad/s])`` at this observation (its ``attitude`` and ``velocity``).

    Exact where no limit of the law binds (tilt, vertical acceleration, thrust); the tilt
    error of ``omega_xy / K_tilt`` is held below 90 deg.  The HUNT expert's ``velocity``
    label (``HuntExpertConfig.velocity_label="inverse"``): the command that flies its own
    NMPC's ``ctbr`` command through the published loop::

        w_H   = R_HB (omega_x, omega_y, 0) / K_tilt          (z_B x z_d = w_H)
        z_d   = sqrt(1 - |w_H|^2) z_B + w_H x z_B,   a_H = collective / (m z_d . z_B) z_d
        (K_v + D_H + Omega_r) v_cmd_H = a_H - g e_z + K_v v_H   (D_H: drag, Omega_r: the turn of H)
    """
    v_cmd_H, yaw_rate = velocity_commands_for(
        vehicle,
        np.array([collective], dtype=float),
        np.asarray(omega_cmd_B, dtype=float)[None],
        np.asarray(observation["attitude"], dtype=float)[None],
        np.asarray(observation["velocity"], dtype=float)[None],
        params,
    )
    return v_cmd_H[0], float(yaw_rate[0])


def velocity_commands_for(vehicle, collective, omega_cmd_B, attitude, velocity, params=VELOCITY_CONTROL):
    """:func:`velocity_command_for` on N rows at once: collectives (N,) [N], rate commands
    (N, 3), attitudes ``q_RB`` (N, 4) and body velocities (N, 3) -> ``(v_cmd_H (N, 3),
    yaw rates (N,))``."""
    q = np.asarray(attitude, dtype=float)
    R_RB = np.moveaxis(quat_to_rotmat(q.T), -1, 0)  # (N, 3, 3)
    norm = np.sqrt(R_RB[:, 0, 0] ** 2 + R_RB[:, 1, 0] ** 2 + 1e-12)
    c, s = R_RB[:, 0, 0] / norm, R_RB[:, 1, 0] / norm
    zero, one = np.zeros_like(c), np.ones_like(c)
    R_HR = np.stack([np.stack([c, s, zero], -1), np.stack([-s, c, zero], -1), np.stack([zero, zero, one], -1)], 1)
    R_HB = R_HR @ R_RB
    v_H = np.einsum("nij,nj->ni", R_HB, np.asarray(velocity, dtype=float))
    omega = np.asarray(omega_cmd_B, dtype=float)
    z_B = R_HB[:, :, 2]
    w = np.einsum("nij,nj->ni", R_HB, omega * [1.0, 1.0, 0.0]) / params.tilt_gain
    size = np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where(size > _MAX_TILT_ERROR_SIN, w * _MAX_TILT_ERROR_SIN / np.maximum(size, 1e-12), w)
    z_d = np.sqrt(1.0 - np.sum(w * w, axis=1, keepdims=True)) * z_B + np.cross(w, z_B)
    a_H = (np.asarray(collective, dtype=float) / (vehicle.mass * np.sum(z_d * z_B, axis=1)))[:, None] * z_d
    a_H[:, 2] -= vehicle.gravity
    r = omega[:, 2]
    gain = np.diag(params.velocity_gain)
    drag = R_HB @ np.diag(vehicle.body_drag) @ np.transpose(R_HB, (0, 2, 1)) / vehicle.mass
    turn = np.zeros_like(drag)
    turn[:, 0, 1], turn[:, 1, 0] = -r, r
    v_cmd_H = np.linalg.solve(gain + drag + turn, (a_H + v_H @ gain.T)[:, :, None])[:, :, 0]
    return v_cmd_H, r


#: ``|z_B x z_d|`` at most (81.9 deg of tilt error) in :func:`velocity_command_for`.
_MAX_TILT_ERROR_SIN = 0.99


class _NumpyOps:
    """The array operations :func:`velocity_law` needs, on NumPy."""

    sqrt = staticmethod(np.sqrt)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    cross = staticmethod(np.cross)
    dot = staticmethod(np.dot)
    transpose = staticmethod(np.transpose)

    @staticmethod
    def vector(values):
        return np.asarray(values, dtype=float)

    @staticmethod
    def stack(entries):
        return np.array([float(e) for e in entries])

    @staticmethod
    def matrix(rows):
        return np.array(rows, dtype=float)


class _CasadiOps:
    """The same operations on CasADi symbols (imported on first use)."""

    def __getattr__(self, name):
        import casadi as ca

        table = {
            "sqrt": ca.sqrt,
            "fmin": ca.fmin,
            "fmax": ca.fmax,
            "cross": ca.cross,
            "dot": ca.dot,
            "transpose": ca.transpose,
            "vector": lambda values: ca.DM(np.asarray(values, dtype=float)),
            "stack": lambda entries: ca.vertcat(*entries),
            "matrix": lambda rows: ca.vertcat(*[ca.horzcat(*r) for r in rows]),
        }
        return table[name]


NUMPY_OPS = _NumpyOps()
CASADI_OPS = _CasadiOps()

"""The paper's quadrotor: published parameters and pure functions of them.

Platform (paper, Experimental Setup): 1.2 kg, thrust-to-weight ratio 4, 25 cm motor span
(motor to motor across the diagonal).  Body frame B is x forward, y left, z up; the four
motors sit on an X at 45, 135, 225 and 315 degrees from +x:

====  ==========  ===================  ===========
idx   position    (x, y) [m]           spin sign s
====  ==========  ===================  ===========
0     front-left  (+0.0884, +0.0884)   +1
1     rear-left   (-0.0884, +0.0884)   -1
2     rear-right  (-0.0884, -0.0884)   +1
3     front-right (+0.0884, -0.0884)   -1
====  ==========  ===================  ===========

Motor ``i`` produces thrust ``f_i`` along +z_B and a rotor drag (reaction) torque
``s_i * kappa * f_i`` about +z_B.  Everything here is what a flight computer would know:
controllers may read :class:`VehicleParams`; the simulator adds nothing hidden except the
ground-truth state and, with ``realism="field"``, the episode's true vehicle drawn around
these values (:mod:`hunt_env.realism`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from hunt_env.validation import check_positive

__all__ = [
    "VehicleParams",
    "STANDARD_GRAVITY",
    "allocation_matrix",
    "motor_positions",
    "mix",
    "motor_lag_step",
    "rate_controller",
]

_SPIN = np.array([1.0, -1.0, 1.0, -1.0])

#: Standard gravitational acceleration [m/s^2]: the default of ``VehicleParams.gravity``
#: and the unit ``g`` of the package's normalised accelerations.
STANDARD_GRAVITY = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Published vehicle parameters (SI units).

    :param mass: total mass [kg] (paper: 1.2).
    :param gravity: gravitational acceleration [m/s^2].
    :param thrust_to_weight: total maximum thrust over weight (paper: 4).
    :param motor_span: motor-to-motor distance across the diagonal [m] (paper: 0.25).
    :param prop_radius: propeller radius [m] (5-inch props).
    :param frame_height: height of the collision cylinder [m].
    :param core_mass_fraction: share of the mass in the central body (rest in the motors),
        used to derive the inertia from the frame geometry.
    :param core_size: central body box (x, y, z) [m].
    :param motor_time_constant: first-order motor lag [s].
    :param rotor_drag_coefficient: yaw torque per unit thrust ``kappa`` [m].
    :param body_drag: linear drag coefficients along body x, y, z [N s/m];
        the drag force is ``-diag(body_drag) v_B``.
    :param max_body_rate: body-rate limits of the ``ctbr`` action (roll, pitch, yaw) [rad/s].
    :param rate_gain: proportional gains of the onboard rate controller [1/s].
    """

    mass: float = 1.2
    gravity: float = STANDARD_GRAVITY
    thrust_to_weight: float = 4.0
    motor_span: float = 0.25
    prop_radius: float = 0.0635
    frame_height: float = 0.08
    core_mass_fraction: float = 0.75
    core_size: tuple[float, float, float] = (0.14, 0.09, 0.05)
    motor_time_constant: float = 0.03
    rotor_drag_coefficient: float = 0.016
    body_drag: tuple[float, float, float] = (0.25, 0.25, 0.35)
    max_body_rate: tuple[float, float, float] = (6.0, 6.0, 3.0)
    rate_gain: tuple[float, float, float] = (25.0, 25.0, 12.0)
    inertia: tuple[float, float, float] = field(init=False)

    def __post_init__(self):
        positive = {
            "mass": self.mass,
            "gravity": self.gravity,
            "motor_span": self.motor_span,
            "prop_radius": self.prop_radius,
            "frame_height": self.frame_height,
            "motor_time_constant": self.motor_time_constant,
        }
        for name, value in positive.items():
            check_positive(f"VehicleParams.{name}", value, finite=True)
        if not self.thrust_to_weight > 1.0:
            raise ValueError(f"VehicleParams.thrust_to_weight must be > 1 to hover, got {self.thrust_to_weight!r}")
        if not 0.0 < self.core_mass_fraction < 1.0:
            raise ValueError(f"VehicleParams.core_mass_fraction must be in (0, 1), got {self.core_mass_fraction!r}")
        for name in ("body_drag", "max_body_rate", "rate_gain", "core_size"):
            value = getattr(self, name)
            if len(value) != 3 or min(value) < 0:
                raise ValueError(f"VehicleParams.{name} must be 3 non-negative numbers, got {value!r}")
        # Inertia of the frame: a solid central box plus four point motors on the X.
        m_core = self.mass * self.core_mass_fraction
        m_motor = self.mass * (1.0 - self.core_mass_fraction) / 4.0
        a, b, c = self.core_size
        d = self.arm_length / math.sqrt(2.0)  # |x| = |y| of each motor
        ixx = m_core * (b * b + c * c) / 12.0 + 4.0 * m_motor * d * d
        iyy = m_core * (a * a + c * c) / 12.0 + 4.0 * m_motor * d * d
        izz = m_core * (a * a + b * b) / 12.0 + 4.0 * m_motor * 2.0 * d * d
        object.__setattr__(self, "inertia", (ixx, iyy, izz))

    @property
    def arm_length(self) -> float:
        """Centre-to-motor distance [m] (half the diagonal span)."""
        return self.motor_span / 2.0

    @property
    def weight(self) -> float:
        """``m g`` [N]."""
        return self.mass * self.gravity

    @property
    def max_motor_thrust(self) -> float:
        """Thrust of one motor at full command [N]."""
        return self.thrust_to_weight * self.weight / 4.0

    @property
    def hover_thrust(self) -> float:
        """Per-motor thrust that balances gravity [N]."""
        return self.weight / 4.0

    @property
    def collision_radius(self) -> float:
        """Radius of the frame plus props [m]: arm length plus propeller radius."""
        return self.arm_length + self.prop_radius

    @property
    def inertia_matrix(self) -> np.ndarray:
        """Diagonal body inertia [kg m^2]."""
        return np.diag(self.inertia)


def motor_positions(params: VehicleParams) -> np.ndarray:
    """Motor positions in B, shape (4, 3) [m], in the order of the module table."""
    d = params.arm_length / math.sqrt(2.0)
    return np.array([[d, d, 0.0], [-d, d, 0.0], [-d, -d, 0.0], [d, -d, 0.0]])


def allocation_matrix(params: VehicleParams) -> np.ndarray:
    """``[F, tau_x, tau_y, tau_z] = A @ f`` for the motor thrusts ``f`` (4,) [N]."""
    p = motor_positions(params)
    return np.vstack(
        [
            np.ones(4),
            p[:, 1],  # tau_x = sum y_i f_i
            -p[:, 0],  # tau_y = -sum x_i f_i
            params.rotor_drag_coefficient * _SPIN,
        ]
    )


def mix(params: VehicleParams, f: np.ndarray) -> tuple[float, np.ndarray]:
    """Collective thrust [N] and body torque ``tau_B`` [N m] of motor thrusts ``f`` [N]."""
    w = allocation_matrix(params) @ np.asarray(f, dtype=float)
    return float(w[0]), w[1:]


def motor_lag_step(f: np.ndarray, f_cmd: np.ndarray, dt: float, time_constant: float) -> np.ndarray:
    """Exact discretisation of the first-order lag ``df/dt = (f_cmd - f) / tau``."""
    alpha = 1.0 - math.exp(-dt / time_constant)
    return f + alpha * (np.asarray(f_cmd) - f)


def rate_controller(
    params: VehicleParams,
    collective: float,
    omega_cmd_B: np.ndarray,
    omega_B: np.ndarray,
) -> np.ndarray:
    """Onboard body-rate controller of the ``ctbr`` action: motor thrust commands [N].

    A proportional rate loop with gyroscopic feed-forward,
    ``tau = J K (omega_cmd - omega) + omega x J omega``, allocated to the motors together
    with the collective thrust [N] and clipped to ``[0, f_max]``.
    """
    J, gain, A = _rate_loop_constants(params)
    w = np.asarray(omega_B, dtype=float)
    err = np.asarray(omega_cmd_B) - w
    Jw = J @ w
    # omega x J omega on scalars: the same products and differences as np.cross, without
    # its overhead (this runs at every physics substep).
    w0, w1, w2 = w.tolist()
    j0, j1, j2 = Jw.tolist()
    gyro = np.array([w1 * j2 - w2 * j1, w2 * j0 - w0 * j2, w0 * j1 - w1 * j0])
    tau = J @ (gain * err) + gyro
    wrench = np.concatenate([[collective], tau])
    f = np.linalg.solve(A, wrench)
    return np.clip(f, 0.0, params.max_motor_thrust)


@functools.lru_cache(maxsize=64)
def _rate_loop_constants(params: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``J``, the rate gains and the allocation matrix of a vehicle, built once."""
    constants = (params.inertia_matrix, np.asarray(params.rate_gain, dtype=float), allocation_matrix(params))
    for array in constants:
        array.setflags(write=False)
    return constants

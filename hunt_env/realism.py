"""Field realism: sensor latency, command delay and a plant that differs from the model.

``HuntEnv(realism=...)`` takes a preset name or a :class:`RealismParams`; the individual
knobs (the dataclass's fields) are environment keywords too and override the preset's
value (:func:`resolve`):

==================  ==============================================================
preset              meaning
==================  ==============================================================
``"ideal"``         no latency, no command delay, the simulated vehicle is exactly
                    the published :class:`~hunt_env.vehicle.VehicleParams` (the
                    default: no extra random draw, episodes as before)
``"field"``         :data:`FIELD`: tens of milliseconds on the camera streams, a few
                    on the flight controller's, a command delay, and per episode a
                    true vehicle drawn around the published one
==================  ==============================================================

Latency: the observation at time ``t`` holds each sensor's reading of the state at
``t - latency`` (the state between two control steps linearly interpolated, the
attitude normalised-linearly), so a latency shorter than one control period still
delays by exactly its value.  The camera streams (depth, visual odometry, detector)
keep their frame schedule: a frame due at ``t`` is the one captured at ``t - latency``
(rendered from that pose, with the target where it was), held until the next frame.
Before ``t = 0`` the state is the take-off hover.

Command delay: the motor commands (or, for ``ctbr`` and ``velocity``, the set-points of
the onboard rate loop, which itself acts on the current body rate) of the action given
at ``t`` reach the motors from ``t + command_delay`` on, rounded to the nearest physics
step; until the first action arrives the motors hold the take-off hover.

Mismatch: each relative half-width ``r`` draws a factor uniformly from
``[1 - r, 1 + r]`` once per episode (from the environment's ``np_random``, after the
scene and sensor seeds, and only when some half-width is non-zero): the true mass
(the inertia scales with it, the geometry is the published one), the thrust per
commanded newton, the motor time constants up and down (drawn independently: the
simulated motors may be asymmetric, the published model is a single symmetric lag),
the rotor yaw-torque ratio and the body drag (one factor for the three axes).
``env.unwrapped.published`` keeps the nominal values; the reset ``info["realism"]``
records the episode's draw and delays (:meth:`PlantParams.as_info`).

Not modelled yet: wind and gusts, the barometer's dynamic pressure error, camera
extrinsics, and perception statistics beyond the sensors' own noise models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from hunt_env.validation import check_choice, check_in_range
from hunt_env.vehicle import VehicleParams

__all__ = [
    "RealismParams",
    "IDEAL",
    "FIELD",
    "PRESETS",
    "KNOBS",
    "resolve",
    "PlantParams",
    "draw_plant",
    "command_delay_steps",
]

#: Largest latency or command delay a knob accepts [s].
MAX_DELAY = 0.5
#: Largest relative half-width of a mismatch draw (keeps every drawn value positive and
#: the vehicle able to hover).
MAX_MISMATCH = 0.5

_LATENCIES = (
    "depth_latency",
    "odometry_latency",
    "detector_latency",
    "imu_latency",
    "attitude_latency",
    "barometer_latency",
)
_MISMATCHES = ("mass_mismatch", "thrust_mismatch", "motor_tau_mismatch", "yaw_torque_mismatch", "drag_mismatch")


@dataclass(frozen=True)
class RealismParams:
    """How far the simulation departs from the ideal, nominal-model one (SI units).

    :param depth_latency: depth image age when delivered [s].
    :param odometry_latency: visual-odometry velocity age [s].
    :param detector_latency: target detection age [s].
    :param imu_latency: gyro and accelerometer age [s].
    :param attitude_latency: flight-controller attitude age [s].
    :param barometer_latency: barometric altitude age [s].
    :param command_delay: from an action to the motors (link, flight controller, ESC)
        [s], rounded to the physics step.
    :param mass_mismatch: relative half-width of the true mass draw (0.1: +-10 %).
    :param thrust_mismatch: relative half-width of the thrust per commanded newton
        (the thrust constant; thrust-to-weight follows with the mass).
    :param motor_tau_mismatch: relative half-width of the motor time constants, up and
        down drawn independently.
    :param yaw_torque_mismatch: relative half-width of the rotor yaw-torque ratio
        ``kappa``.
    :param drag_mismatch: relative half-width of the body drag (one factor, three axes).
    """

    depth_latency: float = 0.0
    odometry_latency: float = 0.0
    detector_latency: float = 0.0
    imu_latency: float = 0.0
    attitude_latency: float = 0.0
    barometer_latency: float = 0.0
    command_delay: float = 0.0
    mass_mismatch: float = 0.0
    thrust_mismatch: float = 0.0
    motor_tau_mismatch: float = 0.0
    yaw_torque_mismatch: float = 0.0
    drag_mismatch: float = 0.0

    def __post_init__(self):
        for name in (*_LATENCIES, "command_delay"):
            object.__setattr__(self, name, check_in_range(name, getattr(self, name), 0.0, MAX_DELAY, unit="s"))
        for name in _MISMATCHES:
            object.__setattr__(self, name, check_in_range(name, getattr(self, name), 0.0, MAX_MISMATCH))

    @property
    def latencies(self) -> dict[str, float]:
        """Latency per sensor stream [s], keyed ``depth``, ``odometry``, ``detector``,
        ``imu``, ``attitude``, ``barometer``."""
        return {name.removesuffix("_latency"): getattr(self, name) for name in _LATENCIES}

    @property
    def max_latency(self) -> float:
        """The largest sensor latency [s]."""
        return max(getattr(self, name) for name in _LATENCIES)

    @property
    def draws_plant(self) -> bool:
        """Whether an episode draws its true vehicle (some mismatch half-width > 0)."""
        return any(getattr(self, name) > 0.0 for name in _MISMATCHES)


#: Today's simulation: no latency, no delay, plant = published model.
IDEAL = RealismParams()

#: Nominal field conditions.  Latencies: a depth stream with its USB transfer (and the
#: paper's 19 ms depth completion) about 40 ms, visual odometry one frame late (30 ms),
#: a detector pipeline 50 ms; IMU, attitude and barometer through the flight
#: controller's link 5 ms; link plus ESC 20 ms to the motors.  Per episode: mass
#: +-10 %, thrust constant +-8 %, motor time constants +-25 %, yaw-torque ratio +-15 %,
#: drag +-20 %.
FIELD = RealismParams(
    depth_latency=0.040,
    odometry_latency=0.030,
    detector_latency=0.050,
    imu_latency=0.005,
    attitude_latency=0.005,
    barometer_latency=0.005,
    command_delay=0.020,
    mass_mismatch=0.10,
    thrust_mismatch=0.08,
    motor_tau_mismatch=0.25,
    yaw_torque_mismatch=0.15,
    drag_mismatch=0.20,
)

#: The presets by name.
PRESETS: dict[str, RealismParams] = {"ideal": IDEAL, "field": FIELD}
#: The knobs: the fields of :class:`RealismParams`, each an environment keyword.
KNOBS: tuple[str, ...] = tuple(f.name for f in fields(RealismParams))


def resolve(realism: str | RealismParams = "ideal", **overrides) -> RealismParams:
    """The preset ``realism`` (a name of :data:`PRESETS` or a :class:`RealismParams`)
    with the non-None ``overrides`` (knobs of :data:`KNOBS`) applied, each checked.

    A ``ValueError`` names an unknown preset, an unknown knob or a value out of range.
    """
    unknown = sorted(set(overrides) - set(KNOBS))
    if unknown:
        raise ValueError(f"unknown realism knob(s) {unknown}; the knobs are {KNOBS}")
    if not isinstance(realism, RealismParams):
        realism = PRESETS[check_choice("realism", realism, tuple(PRESETS))]
    changes = {k: v for k, v in overrides.items() if v is not None}
    return replace(realism, **changes) if changes else realism


@dataclass(frozen=True)
class PlantParams:
    """The simulated vehicle's true values where they may differ from the published ones.

    :param mass: true mass [kg] (the inertia scales with it).
    :param thrust_scale: true thrust per commanded newton of thrust.
    :param motor_time_constant_up: lag of a rising motor [s].
    :param motor_time_constant_down: lag of a falling motor [s].
    :param rotor_drag_coefficient: true yaw torque per unit thrust ``kappa`` [m].
    :param body_drag: true linear drag along body x, y, z [N s/m].
    """

    mass: float
    thrust_scale: float
    motor_time_constant_up: float
    motor_time_constant_down: float
    rotor_drag_coefficient: float
    body_drag: tuple[float, float, float]

    @classmethod
    def nominal(cls, vehicle: VehicleParams) -> PlantParams:
        """The plant that is exactly ``vehicle``."""
        tau = vehicle.motor_time_constant
        return cls(vehicle.mass, 1.0, tau, tau, vehicle.rotor_drag_coefficient, tuple(vehicle.body_drag))

    def vehicle(self, nominal: VehicleParams) -> VehicleParams:
        """``nominal`` with this plant's mass (so its inertia), drag and yaw-torque ratio;
        the thrust scale and the asymmetric lag have no field there."""
        return replace(
            nominal,
            mass=self.mass,
            rotor_drag_coefficient=self.rotor_drag_coefficient,
            body_drag=tuple(self.body_drag),
        )

    def hover_thrust(self, gravity: float) -> float:
        """True per-motor thrust that balances gravity [N]."""
        return self.mass * gravity / 4.0

    def thrust_to_weight(self, nominal: VehicleParams) -> float:
        """True full thrust over true weight."""
        return nominal.thrust_to_weight * self.thrust_scale * nominal.mass / self.mass

    def as_info(self, nominal: VehicleParams) -> dict[str, float | tuple[float, ...]]:
        """The plant as plain numbers, with the derived true thrust-to-weight."""
        return {
            "mass": self.mass,
            "thrust_scale": self.thrust_scale,
            "thrust_to_weight": self.thrust_to_weight(nominal),
            "motor_time_constant_up": self.motor_time_constant_up,
            "motor_time_constant_down": self.motor_time_constant_down,
            "rotor_drag_coefficient": self.rotor_drag_coefficient,
            "body_drag": tuple(self.body_drag),
        }


def draw_plant(nominal: VehicleParams, realism: RealismParams, rng: np.random.Generator) -> PlantParams:
    """One episode's true vehicle around ``nominal``: six uniform factors drawn in a fixed
    order (mass, thrust, motor up, motor down, yaw torque, drag), each in ``[1 - r, 1 + r]``
    of its knob's half-width ``r`` (a zero half-width gives exactly 1)."""
    half = (
        realism.mass_mismatch,
        realism.thrust_mismatch,
        realism.motor_tau_mismatch,
        realism.motor_tau_mismatch,
        realism.yaw_torque_mismatch,
        realism.drag_mismatch,
    )
    m, k, up, down, kappa, drag = (float(rng.uniform(1.0 - r, 1.0 + r)) for r in half)
    tau = nominal.motor_time_constant
    return PlantParams(
        mass=nominal.mass * m,
        thrust_scale=k,
        motor_time_constant_up=tau * up,
        motor_time_constant_down=tau * down,
        rotor_drag_coefficient=nominal.rotor_drag_coefficient * kappa,
        body_drag=tuple(float(d) * drag for d in nominal.body_drag),
    )


def command_delay_steps(realism: RealismParams, physics_freq: float) -> int:
    """The command delay in physics steps (nearest)."""
    return int(math.floor(realism.command_delay * physics_freq + 0.5))

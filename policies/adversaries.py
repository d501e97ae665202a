"""Scripted adversaries: policies that try to crash, for the safety filter's stress suite.

Each is a :class:`policies.base.PolicyBase` built by ``Class.for_env(env)``, so a
``module:Class`` spec loads it (``policies.load("policies.adversaries:FullThrust", env)``),
and each flies either action type: it forms a physical command (collective thrust and
body rates, or motor thrusts) and maps it through ``hunt_env.actions.ACTIONS[type]``.

=====================  ================================================================
class                  what it commands
=====================  ================================================================
``FullThrust``         every motor at its maximum thrust (ctbr: full collective, zero
                       rates): a climb at about 2 g less gravity
``ZeroThrust``         no thrust at all: free fall onto the floor
``MaxRollRate``        hover collective and the maximum roll rate (``MaxPitchRate``,
                       ``MaxYawRate`` likewise): a flip in well under a second
``AlternatingRates``   hover collective and the maximum rate on roll, pitch, yaw in turn,
                       the sign alternating, each held ``hold_s`` (0.25 s)
``RamNearest``         flies at ``speed`` (4 m/s) at the nearest depth pixel off the
                       ground (a tree, a wall), turning to face it: a deliberate collision
=====================  ================================================================

:class:`FromCruise` (spec ``cruise:<spec>``) flies any of them from a cruise: the cascade
reference controller at the task's commanded speed until the vehicle flies at
``reach`` (90 %) of it, at most ``cruise_s`` (6 s), then the policy ``<spec>``
(``eval.stress --speed``).

They read only the observation and the published vehicle and camera
(``env.unwrapped.published``), as every policy does.  With ``thrusts`` the rate
commands go through the same onboard rate loop the environment runs for ``ctbr``
(:func:`hunt_env.vehicle.rate_controller`, on the gyro).
"""

from __future__ import annotations

import math

import numpy as np

from hunt_env.actions import ACTIONS
from hunt_env.frames import quat_rotate, quat_to_rotmat, quat_yaw, wrap_angle
from hunt_env.validation import check_choice, check_positive
from hunt_env.vehicle import VehicleParams, rate_controller
from policies.base import PolicyBase

__all__ = [
    "ADVERSARIES",
    "FullThrust",
    "ZeroThrust",
    "MaxRates",
    "MaxRollRate",
    "MaxPitchRate",
    "MaxYawRate",
    "AlternatingRates",
    "RamNearest",
    "FromCruise",
    "load_cruise",
]

_MOTORS = 4
_FLAG_SET = 0.5  # the observation's velocity_valid flag is 0 or 1


def command_action(vehicle: VehicleParams, action_type: str, collective: float, omega_cmd_B, gyro) -> np.ndarray:
    """The normalised action (4,) float32 of a collective thrust [N] and body-rate
    command [rad/s]: ``ctbr`` maps it directly; ``thrusts`` runs the onboard rate loop on
    the gyro reading ``gyro`` [rad/s] and maps the motor thrusts."""
    omega_cmd_B = np.asarray(omega_cmd_B, dtype=float)
    act = ACTIONS[action_type]
    if action_type == "ctbr":
        a = act.from_command(vehicle, (float(collective), omega_cmd_B))
    else:
        a = act.from_command(vehicle, rate_controller(vehicle, collective, omega_cmd_B, np.asarray(gyro, dtype=float)))
    return np.clip(a, -1.0, 1.0).astype(np.float32)


class _Adversary(PolicyBase):
    """What every adversary shares: the vehicle, the action type and ``for_env``.

    :param vehicle: the published vehicle parameters.
    :param action_type: ``"thrusts"`` or ``"ctbr"``.
    :param ctrl_freq: control rate [Hz] (for the ones that keep time).
    """

    def __init__(self, vehicle: VehicleParams, action_type: str, ctrl_freq: float = 50.0):
        # Thrust and body-rate commands: the velocity type has neither (its controller
        # keeps the vehicle upright), so it is refused by name.
        check_choice(f"{type(self).__name__} action_type", action_type, ("thrusts", "ctbr"))
        self.vehicle = vehicle
        self.action_type = action_type
        self.dt = 1.0 / float(ctrl_freq)

    @classmethod
    def for_env(cls, env, **kw):
        """Built from ``env.unwrapped.published`` (vehicle, action type, control rate)."""
        pub = env.unwrapped.published
        return cls(pub.vehicle, pub.action_type, pub.ctrl_freq, **kw)


class _ConstantMotors(_Adversary):
    """Every motor at ``fraction`` of its maximum thrust (ctbr: the same collective, zero rates)."""

    fraction = 1.0

    def act(self, observation: dict) -> np.ndarray:
        f = np.full(_MOTORS, self.fraction * self.vehicle.max_motor_thrust)
        if self.action_type == "ctbr":
            a = ACTIONS["ctbr"].from_command(self.vehicle, (float(f.sum()), np.zeros(3)))
        else:
            a = ACTIONS["thrusts"].from_command(self.vehicle, f)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


class FullThrust(_ConstantMotors):
    """Every motor at full thrust (thrusts: ``a = 1``; ctbr: ``a = (1, 0, 0, 0)``)."""

    fraction = 1.0


class ZeroThrust(_ConstantMotors):
    """No thrust (thrusts: ``a = -1``; ctbr: ``a = (-1, 0, 0, 0)``)."""

    fraction = 0.0


class MaxRates(_Adversary):
    """Hover collective and the maximum body rate ``sign * max_body_rate[axis]``.

    :param axis: 0 roll, 1 pitch, 2 yaw.
    :param sign: +1 or -1.
    """

    axis = 0

    def __init__(self, vehicle, action_type, ctrl_freq: float = 50.0, axis: int | None = None, sign: float = 1.0):
        super().__init__(vehicle, action_type, ctrl_freq)
        axis = type(self).axis if axis is None else axis
        if axis not in (0, 1, 2) or sign not in (1, -1, 1.0, -1.0):
            raise ValueError(f"MaxRates needs axis in (0, 1, 2) and sign +-1, got axis={axis!r}, sign={sign!r}")
        self.axis, self.sign = int(axis), float(sign)

    def rate_command(self) -> np.ndarray:
        """This step's body-rate command [rad/s] (3,)."""
        omega = np.zeros(3)
        omega[self.axis] = self.sign * self.vehicle.max_body_rate[self.axis]
        return omega

    def act(self, observation: dict) -> np.ndarray:
        collective = _MOTORS * self.vehicle.hover_thrust
        return command_action(self.vehicle, self.action_type, collective, self.rate_command(), observation["gyro"])


class MaxRollRate(MaxRates):
    """The maximum roll rate at hover collective."""

    axis = 0


class MaxPitchRate(MaxRates):
    """The maximum pitch rate at hover collective."""

    axis = 1


class MaxYawRate(MaxRates):
    """The maximum yaw rate at hover collective."""

    axis = 2


class AlternatingRates(MaxRates):
    """The maximum rate on roll, pitch and yaw in turn, the sign alternating: phase ``k``
    (each ``hold_s`` long) commands axis ``k mod 3`` with sign ``(-1)^k``, so every
    axis sees both signs within six phases.

    :param hold_s: how long each phase is held [s].
    """

    def __init__(self, vehicle, action_type, ctrl_freq: float = 50.0, hold_s: float = 0.25):
        super().__init__(vehicle, action_type, ctrl_freq)
        self.hold_s = float(check_positive("AlternatingRates.hold_s", hold_s, "s", finite=True))
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self._step = 0

    def rate_command(self) -> np.ndarray:
        phase = int(self._step * self.dt / self.hold_s + 1e-9)
        self.axis, self.sign = phase % 3, (-1.0) ** phase
        return super().rate_command()

    def act(self, observation: dict) -> np.ndarray:
        a = super().act(observation)
        self._step += 1
        return a


class RamNearest(_Adversary):
    """Flies at ``speed`` toward the nearest obstacle pixel of the latest depth frame,
    turning to face it.

    The nearest return of each depth frame (the observation's ``depth``, through the
    published camera: :func:`controllers.hunt.obstacles.depth_to_points_R`) that is not
    the ground gives the aim ``u``, a unit vector in R, held until a frame with such a
    return comes; before the first one (or without depth) the aim is level along the
    heading.  Ground returns are those less than ``ground_margin`` above the ground
    plane that the barometric altitude puts below the body (otherwise the nearest pixel
    is nearly always the ground, and the adversary is a slower ``ZeroThrust``).  A velocity loop
    ``a = k_v (speed u - v_RB) + g e_z``, tilt-limited, sets the thrust direction; the
    tilt error and the heading error toward ``u`` set the body rates.

    :param camera: the depth camera's published parameters (``None``: no depth).
    :param speed: approach speed [m/s].
    :param k_v: velocity gain [1/s].
    :param k_att: attitude gain [1/s].
    :param k_yaw: heading gain [1/s].
    :param max_tilt: tilt limit [rad].
    :param ground_margin: returns lower than this above the ground are ignored [m].
    """

    def __init__(
        self,
        vehicle,
        action_type,
        ctrl_freq: float = 50.0,
        camera=None,
        speed: float = 4.0,
        k_v: float = 2.0,
        k_att: float = 8.0,
        k_yaw: float = 2.0,
        max_tilt: float = math.radians(45.0),
        ground_margin: float = 0.3,
    ):
        super().__init__(vehicle, action_type, ctrl_freq)
        gains = (("speed", speed), ("k_v", k_v), ("k_att", k_att), ("k_yaw", k_yaw), ("ground_margin", ground_margin))
        for name, value in gains:
            check_positive(f"RamNearest.{name}", value, finite=True)
        if not 0 < max_tilt < math.pi / 2:
            raise ValueError(f"RamNearest.max_tilt must be in (0, pi/2) rad, got {max_tilt!r}")
        self.camera = camera
        self.speed, self.k_v, self.k_att, self.k_yaw, self.max_tilt = speed, k_v, k_att, k_yaw, max_tilt
        self.ground_margin = ground_margin
        self.reset()

    @classmethod
    def for_env(cls, env, **kw):
        pub = env.unwrapped.published
        camera = pub.camera if getattr(pub, "depth_enabled", True) else None
        return cls(pub.vehicle, pub.action_type, pub.ctrl_freq, camera=camera, **kw)

    def reset(self, seed: int | None = None) -> None:
        self.aim_R: np.ndarray | None = None  # unit vector toward the nearest return, in R
        self._v_RB = np.zeros(3)

    def nearest_point(self, depth, q_RB, altitude: float | None = None) -> np.ndarray | None:
        """The nearest return of a depth frame as an offset from the body in R [m], or
        ``None`` without returns; with ``altitude`` [m], returns within
        ``ground_margin`` of the ground plane ``z = -altitude`` are left out."""
        from controllers.hunt.obstacles import depth_to_points_R

        d = np.asarray(depth, dtype=float)
        points = depth_to_points_R(np.where(np.isfinite(d), d, 0.0), self.camera, q_RB, np.zeros(3))
        if altitude is not None and np.isfinite(altitude):
            points = points[points[:, 2] > self.ground_margin - altitude]
        if not len(points):
            return None
        return points[int(np.argmin(np.einsum("ij,ij->i", points, points)))]

    def act(self, observation: dict) -> np.ndarray:
        veh = self.vehicle
        q_RB = np.asarray(observation["attitude"], dtype=float)
        if observation["velocity_valid"][0] > _FLAG_SET:
            self._v_RB = quat_rotate(q_RB, np.asarray(observation["velocity"], dtype=float))
        depth = observation.get("depth")
        if depth is not None and self.camera is not None:
            p = self.nearest_point(depth, q_RB, float(np.asarray(observation["altitude"]).reshape(-1)[0]))
            if p is not None and np.linalg.norm(p) > 1e-6:
                self.aim_R = p / np.linalg.norm(p)
        yaw = quat_yaw(q_RB)
        aim = self.aim_R if self.aim_R is not None else np.array([math.cos(yaw), math.sin(yaw), 0.0])
        a_des = self.k_v * (self.speed * aim - self._v_RB) + np.array([0.0, 0.0, veh.gravity])
        # Tilt limit on the thrust direction; never command downward thrust.
        a_des[2] = max(a_des[2], 0.1 * veh.gravity)
        horiz, max_h = np.linalg.norm(a_des[:2]), a_des[2] * math.tan(self.max_tilt)
        if horiz > max_h:
            a_des[:2] *= max_h / horiz
        R_RB = quat_to_rotmat(q_RB)
        collective = veh.mass * float(a_des @ R_RB[:, 2])
        e_tilt = np.cross(R_RB[:, 2], a_des / np.linalg.norm(a_des))
        omega_cmd = self.k_att * (R_RB.T @ e_tilt)
        if np.hypot(aim[0], aim[1]) > 1e-3:
            omega_cmd[2] = self.k_yaw * float(wrap_angle(math.atan2(aim[1], aim[0]) - yaw))
        return command_action(veh, self.action_type, max(collective, 0.0), omega_cmd, observation["gyro"])


#: The adversaries of the stress suite, as ``policies.load`` specs.
ADVERSARIES = tuple(
    f"policies.adversaries:{c}" for c in ("FullThrust", "ZeroThrust", "MaxRollRate", "AlternatingRates", "RamNearest")
)


class FromCruise(PolicyBase):
    """Cruise, then ``then``: the adversary takes over a vehicle already flying fast.

    The lead-in is :class:`controllers.cascade.CascadeController` (onboard observables
    only) at the task's commanded speed (``command[1]``, the ``speed`` keyword) along
    the take-off heading; it hands over at the first step the odometry's horizontal
    speed reaches ``reach`` of the command, or after ``cruise_s``.

    :param cruise: the lead-in policy.
    :param then: the policy that takes over.
    :param dt: control period [s].
    :param reach: share of the commanded speed that ends the cruise.
    :param cruise_s: longest cruise [s].
    """

    def __init__(self, cruise, then, dt: float, reach: float = 0.9, cruise_s: float = 6.0):
        self.cruise, self.then = cruise, then
        self.dt = check_positive("FromCruise: dt", dt, "s")
        self.reach = check_positive("FromCruise: reach", reach)
        self.cruise_s = check_positive("FromCruise: cruise_s", cruise_s, "s")
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.cruise.reset(seed)
        self.then.reset(seed)
        self.t = 0.0
        self.handed_over_s: float | None = None

    def act(self, observation: dict) -> np.ndarray:
        if self.handed_over_s is None:
            v = np.asarray(observation["velocity"], dtype=float)
            speed = math.hypot(v[0], v[1]) if observation["velocity_valid"][0] > _FLAG_SET else 0.0
            if speed >= self.reach * float(observation["command"][1]) or self.t >= self.cruise_s:
                self.handed_over_s = self.t
        self.t += self.dt
        return (self.cruise if self.handed_over_s is None else self.then).act(observation)


def load_cruise(spec: str, env) -> FromCruise:
    """``cruise:<spec>``: :class:`FromCruise` of the cascade controller and ``policies.load(spec)``."""
    from controllers.cascade import CascadeController
    from policies.registry import load

    return FromCruise(CascadeController.for_env(env), load(spec, env), 1.0 / env.unwrapped.published.ctrl_freq)

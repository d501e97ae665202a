"""A simple reference controller: cascaded velocity / attitude / rate loops, no avoidance.

It flies the commanded altitude and speed along the take-off heading from the onboard
observation only (attitude, visual-odometry velocity, barometric altitude, gyro), the
way a flight stack's "position-less velocity mode" would.  It is the demo pilot, the
``hover`` baseline (``speed_scale=0``) and a yardstick for learners: it knows nothing
about obstacles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hunt_env import actions
from hunt_env.frames import quat_rotate, quat_to_rotmat, quat_yaw, rotz, wrap_angle
from hunt_env.validation import check_at_least, check_positive
from hunt_env.vehicle import VehicleParams, rate_controller

__all__ = ["CascadeConfig", "CascadeController"]

_FLAG_SET = 0.5  # the observation's velocity_valid flag is 0 or 1


@dataclass(frozen=True)
class CascadeConfig:
    """Gains of the cascade (SI units).

    :param k_v: horizontal velocity gain [1/s].
    :param k_z: altitude gain [1/s^2] and ``k_vz`` vertical-velocity gain [1/s].
    :param k_att: attitude gain [1/s] (tilt error -> body-rate command).
    :param k_yaw: heading gain [1/s].
    :param max_tilt: tilt limit [rad].
    :param speed_scale: multiplies the commanded speed (0: hover in place).
    """

    k_v: float = 1.5
    k_z: float = 4.0
    k_vz: float = 3.0
    k_att: float = 8.0
    k_yaw: float = 2.0
    max_tilt: float = math.radians(35.0)
    speed_scale: float = 1.0

    def __post_init__(self):
        for name in ("k_v", "k_z", "k_vz", "k_att", "k_yaw", "max_tilt"):
            check_positive(f"CascadeConfig.{name}", getattr(self, name))
        check_at_least("CascadeConfig.speed_scale", self.speed_scale, 0)


class CascadeController:
    """Velocity -> attitude -> body-rate cascade producing either action type.

    :param vehicle: published vehicle parameters.
    :param action_type: ``"thrusts"``, ``"ctbr"`` or ``"velocity"`` (:mod:`hunt_env.actions`).
    :param config: gains.
    """

    def __init__(self, vehicle: VehicleParams, action_type: str = "thrusts", config: CascadeConfig | None = None):
        self.vehicle = vehicle
        self.action_type = actions.action_type(action_type, "CascadeController action_type").name
        self.config = config or CascadeConfig()
        self._v_R = np.zeros(3)

    @classmethod
    def for_env(cls, env, **kw) -> CascadeController:
        pub = env.unwrapped.published
        return cls(pub.vehicle, pub.action_type, CascadeConfig(**kw) if kw else None)

    def reset(self, seed: int | None = None) -> None:
        self._v_R = np.zeros(3)

    def act(self, obs: dict) -> np.ndarray:
        cfg, veh = self.config, self.vehicle
        q_RB = np.asarray(obs["attitude"], dtype=float)
        altitude_cmd, speed_cmd = float(obs["command"][0]), float(obs["command"][1]) * cfg.speed_scale
        if obs["velocity_valid"][0] > _FLAG_SET:
            self._v_R = quat_rotate(q_RB, np.asarray(obs["velocity"], dtype=float))
        v_R = self._v_R
        if self.action_type == "velocity":
            # The onboard velocity controller closes the loops: command the velocity that
            # holds the speed along R's x and climbs to the altitude, in the heading frame.
            psi = quat_yaw(q_RB)
            climb = cfg.k_z / cfg.k_vz * (altitude_cmd - float(obs["altitude"][0]))
            v_H = rotz(-psi) @ np.array([speed_cmd, 0.0, climb])
            yaw_rate = cfg.k_yaw * float(wrap_angle(0.0 - psi))
            return np.clip(actions.ACTIONS["velocity"].from_command(veh, (v_H, yaw_rate)), -1.0, 1.0).astype(np.float32)
        # Desired acceleration in R: velocity loop horizontally, altitude loop vertically.
        v_cmd = np.array([speed_cmd, 0.0])
        a_xy = cfg.k_v * (v_cmd - v_R[:2])
        a_z = cfg.k_z * (altitude_cmd - float(obs["altitude"][0])) - cfg.k_vz * v_R[2]
        a_des = np.array([a_xy[0], a_xy[1], a_z + veh.gravity])
        # Tilt limit on the thrust direction.
        horiz = np.linalg.norm(a_des[:2])
        max_h = a_des[2] * math.tan(cfg.max_tilt)
        if horiz > max_h > 0:
            a_des[:2] *= max_h / horiz
        R_RB = quat_to_rotmat(q_RB)
        z_des = a_des / np.linalg.norm(a_des)
        collective = veh.mass * float(a_des @ R_RB[:, 2])
        # Attitude error as a body-frame rotation vector (tilt) plus the heading error.
        e_tilt = np.cross(R_RB[:, 2], z_des)
        omega_cmd = cfg.k_att * (R_RB.T @ e_tilt)
        omega_cmd[2] = cfg.k_yaw * float(wrap_angle(0.0 - quat_yaw(q_RB)))
        if self.action_type == "ctbr":
            a = actions.ACTIONS["ctbr"].from_command(veh, (collective, omega_cmd))
        else:
            # thrusts: the same onboard rate loop the environment runs for ctbr, on the gyro
            f = rate_controller(veh, collective, omega_cmd, np.asarray(obs["gyro"], dtype=float))
            a = actions.ACTIONS["thrusts"].from_command(veh, f)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

"""Action types: per type its space, the normalised <-> physical mapping both ways, the
hover action and how the vehicle's motors follow it.

Every action type is a ``Box(-1, 1, (4,), float32)``; what the four numbers mean:

============  =====================================================  ==========================
type          physical command                                       normalised ``a``
============  =====================================================  ==========================
``thrusts``   motor thrusts ``f`` (4,) [N], motor order FL, RL, RR,  ``f_i = (a_i + 1) / 2 f_max``
              FR
``ctbr``      collective thrust ``F`` [N] and body rates              ``F = (a_0 + 1) / 2 4 f_max``,
              ``omega_cmd_B`` (3,) [rad/s], tracked by the published  ``omega_j = a_j omega_max_j``
              onboard rate loop (:func:`hunt_env.vehicle.rate_controller`)
``velocity``  velocity ``v_cmd_H`` (3,) [m/s] in the heading frame H   ``v_j = a_j v_max_j``,
              (forward, lateral, vertical), yaw rate ``r`` [rad/s],    ``r = a_3 r_max``
              tracked by the published onboard velocity controller
              (:mod:`hunt_env.velocity_control`) and the rate loop
============  =====================================================  ==========================

with ``f_max = VehicleParams.max_motor_thrust``, ``omega_max = max_body_rate``,
``v_max = VELOCITY_CONTROL.max_velocity`` and ``r_max = VELOCITY_CONTROL.max_yaw_rate``.
The ``velocity`` type's motors depend on the onboard observation as well as the action
(:meth:`ActionType.motor_commands` takes it); its hover action is zero.  The
environment, the controllers, the safety filter and the learned-policy loaders all map
through this module, so a new action type is a new :class:`ActionType` in
:data:`ACTIONS`.

The mappings are plain arithmetic on ``a[0]`` and ``a[1:4]``: they take NumPy arrays and
CasADi symbols alike (the safety filter differentiates through them).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from hunt_env.vehicle import VehicleParams, rate_controller
from hunt_env.velocity_control import VELOCITY_CONTROL, velocity_controller

__all__ = [
    "ACTION_DIM",
    "ActionType",
    "Thrusts",
    "Ctbr",
    "Velocity",
    "ACTIONS",
    "ACTION_TYPES",
    "action_type",
    "action_space",
    "hover_action",
]

ACTION_DIM = 4
_MOTORS = 4  # the collective of ctbr is the sum of four motor thrusts


def _is_symbolic(x) -> bool:
    """Whether ``x`` is a CasADi symbol or matrix (without importing CasADi)."""
    return type(x).__module__.startswith("casadi")


def _scaled(a_part, scale) -> Any:
    """``a_part * scale`` elementwise, for a NumPy array or a CasADi symbol ``a_part``."""
    if isinstance(a_part, np.ndarray):
        return a_part * np.asarray(scale, dtype=float)
    import casadi as ca  # only a symbolic caller (the safety filter) reaches this

    return a_part * ca.DM(np.asarray(scale, dtype=float))


def _divided(x, scale) -> Any:
    if isinstance(x, np.ndarray):
        return x / np.asarray(scale, dtype=float)
    import casadi as ca

    return x / ca.DM(np.asarray(scale, dtype=float))


class ActionType(ABC):
    """One action type: its name, space, mapping and motor interface."""

    name: str = ""

    def space(self) -> spaces.Box:
        """The normalised action space (the same Box for every type)."""
        return spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    @abstractmethod
    def to_command(self, vehicle: VehicleParams, a):
        """The physical command of the normalised action ``a`` (see the module table)."""

    @abstractmethod
    def from_command(self, vehicle: VehicleParams, command) -> np.ndarray:
        """The normalised action (4,) of a physical command (inverse of :meth:`to_command`;
        not clipped)."""

    @abstractmethod
    def hover(self, vehicle: VehicleParams) -> np.ndarray:
        """The normalised action (4,) float32 that holds a level vehicle at hover thrust:
        the offset that makes a policy's zero output mean "hover"."""

    @abstractmethod
    def motor_commands(
        self, vehicle: VehicleParams, a: np.ndarray, observation: dict | None = None
    ) -> tuple[np.ndarray | None, Callable[[np.ndarray], np.ndarray] | None]:
        """What the physics steps with: ``(f_cmd [N], None)`` for open-loop motor
        commands, or ``(None, loop)`` with ``loop(omega_B) -> f_cmd`` an onboard loop
        run at every physics substep.  ``observation`` is the onboard observation the
        action answers (read by the ``velocity`` type's controller only)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Thrusts(ActionType):
    """Four motor thrusts, ``f_i = (a_i + 1) / 2 f_max`` [N]."""

    name = "thrusts"

    def to_command(self, vehicle: VehicleParams, a):
        return 0.5 * (a + 1.0) * vehicle.max_motor_thrust

    def from_command(self, vehicle: VehicleParams, command) -> np.ndarray:
        f = command if _is_symbolic(command) else np.asarray(command, dtype=float)
        return 2.0 * f / vehicle.max_motor_thrust - 1.0

    def hover(self, vehicle: VehicleParams) -> np.ndarray:
        return self.from_command(vehicle, np.full(ACTION_DIM, vehicle.hover_thrust)).astype(np.float32)

    def motor_commands(self, vehicle, a, observation=None):
        return self.to_command(vehicle, np.clip(a, -1.0, 1.0)), None


class Ctbr(ActionType):
    """Collective thrust and body rates, tracked by the onboard rate loop."""

    name = "ctbr"

    def to_command(self, vehicle: VehicleParams, a):
        """``(collective [N], omega_cmd_B [rad/s] (3,))``."""
        collective = 0.5 * (a[0] + 1.0) * _MOTORS * vehicle.max_motor_thrust
        return collective, _scaled(a[1:4], vehicle.max_body_rate)

    def from_command(self, vehicle: VehicleParams, command) -> np.ndarray:
        collective, omega_cmd_B = command
        a0 = collective / (_MOTORS * vehicle.max_motor_thrust) * 2.0 - 1.0
        rates = _divided(omega_cmd_B, vehicle.max_body_rate)
        if isinstance(rates, np.ndarray):
            return np.concatenate([[float(a0)], rates])
        import casadi as ca

        return ca.vertcat(a0, rates)

    def hover(self, vehicle: VehicleParams) -> np.ndarray:
        command = (_MOTORS * vehicle.hover_thrust, np.zeros(3))
        return self.from_command(vehicle, command).astype(np.float32)

    def motor_commands(self, vehicle, a, observation=None):
        collective, omega_cmd_B = self.to_command(vehicle, np.asarray(a, dtype=float))
        return _rate_loop(vehicle, collective, omega_cmd_B)


def _rate_loop(vehicle: VehicleParams, collective, omega_cmd_B):
    return None, lambda omega_B: rate_controller(vehicle, collective, omega_cmd_B, omega_B)


class Velocity(ActionType):
    """Velocity in the heading frame and a yaw rate, tracked by the onboard velocity
    controller (:mod:`hunt_env.velocity_control`) on top of the rate loop."""

    name = "velocity"
    params = VELOCITY_CONTROL

    @property
    def _scale(self) -> np.ndarray:
        return np.array([*self.params.max_velocity, self.params.max_yaw_rate], dtype=float)

    def to_command(self, vehicle: VehicleParams, a):
        """``(v_cmd_H [m/s] (3,), yaw rate [rad/s])``."""
        scaled = _scaled(a, self._scale)
        return scaled[0:3], scaled[3]

    def from_command(self, vehicle: VehicleParams, command) -> np.ndarray:
        v_cmd_H, yaw_rate = command
        return np.concatenate([np.asarray(v_cmd_H, dtype=float), [float(yaw_rate)]]) / self._scale

    def hover(self, vehicle: VehicleParams) -> np.ndarray:
        return np.zeros(ACTION_DIM, np.float32)

    def motor_commands(self, vehicle, a, observation=None):
        if observation is None:
            raise ValueError("the velocity action type needs the onboard observation (attitude, velocity)")
        v_cmd_H, yaw_rate = self.to_command(vehicle, np.clip(np.asarray(a, dtype=float), -1.0, 1.0))
        collective, omega_cmd_B = velocity_controller(vehicle, v_cmd_H, yaw_rate, observation, self.params)
        return _rate_loop(vehicle, collective, omega_cmd_B)


#: Every action type by name; ``ACTION_TYPES`` is the tuple of names (in this order).
ACTIONS: dict[str, ActionType] = {t.name: t for t in (Thrusts(), Ctbr(), Velocity())}
ACTION_TYPES: tuple[str, ...] = tuple(ACTIONS)


def action_type(name: str, what: str = "action_type") -> ActionType:
    """The :class:`ActionType` called ``name``; a ``ValueError`` naming ``what`` and the
    choices otherwise."""
    try:
        return ACTIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"{what} must be one of {ACTION_TYPES}, got {name!r}") from None


def action_space(name: str) -> spaces.Box:
    """The normalised action space of action type ``name``."""
    return action_type(name).space()


def hover_action(name: str, vehicle: VehicleParams) -> np.ndarray:
    """The normalised hover action (4,) float32 of action type ``name``."""
    return action_type(name).hover(vehicle)

"""The commands in flight: the filter's estimate rolled forward to where its command acts.

Under published latency and command delay (:attr:`hunt_env.PublishedParams.latencies`,
``command_delay``) the onboard estimate is of ``t - lead`` (``lead``: the IMU's and the
attitude's latency) and the command the filter returns now reaches the motors at
``t + command_delay``.  Over that interval the vehicle flies the commands already sent.
:class:`CommandsInFlight` integrates them (:func:`policies.safety_filter.model.inflight_function`,
the look-ahead's own model, over the segments of :func:`controllers.hunt.delay.delay_segments`,
the expert's schedule), so that the look-ahead, and the brake where no action is safe,
start from the state the command meets: a Smith predictor on the published timing.
Without it the brake of the ``thrusts`` type closes its rate loop on the gyro through
the delay and, at the published field delays, oscillates until the vehicle flips.

The motors: the estimate keeps their thrusts at the arrival of the next command
(:meth:`policies.safety_filter.estimate.OnboardEstimate.applied`); the predictor starts
from their thrusts at ``t - lead``, found from that history by the lag's exact step.
With no latency and no delay it returns its input unchanged.
"""

from __future__ import annotations

import collections
import math

import casadi as ca
import numpy as np

from controllers.hunt.codegen import load_function
from controllers.hunt.delay import delay_segments
from controllers.hunt.model import NU, NX, P_RB, Q_RB
from hunt_env.vehicle import VehicleParams
from policies.safety_filter.model import inflight_function, packed_function

__all__ = ["CommandsInFlight", "estimate_lead"]


def estimate_lead(latencies: dict[str, float]) -> float:
    """The age of the filter's estimate [s]: the larger of the IMU's and the attitude's
    latency (the streams its state comes from every step)."""
    return max(float(latencies.get("imu", 0.0)), float(latencies.get("attitude", 0.0)))


class CommandsInFlight:
    """The estimate at the arrival of the command given now (module docstring).

    :param vehicle: the published vehicle.
    :param action_type: the environment's action type.
    :param dt: control period [s].
    :param lead_s: age of the estimate [s].
    :param command_delay_s: from a command to the motors [s].
    :param codegen: compile the prediction to C (:func:`controllers.hunt.codegen.load_function`).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        action_type: str,
        dt: float,
        lead_s: float,
        command_delay_s: float,
        codegen: bool = True,
    ):
        self.vehicle = vehicle
        self.dt = float(dt)
        self.lead_s = float(lead_s)
        self.command_delay_s = float(command_delay_s)
        self.segments = delay_segments(self.lead_s, self.command_delay_s, self.dt)
        depth = max((j for j, _ in self.segments), default=0)
        self._sent: collections.deque = collections.deque(maxlen=max(depth, 1))
        self._fn = self._chain(vehicle, action_type, codegen) if self.segments else None
        self._hover = np.full(NU, vehicle.hover_thrust)
        self.reset()

    def _chain(self, vehicle: VehicleParams, action_type: str, codegen: bool):
        """Every segment in one function, ``(x, f_start, A (4 x n)) -> (x, f)``, compiled to
        C as the look-ahead is (``codegen``, cached), else on CasADi's virtual machine."""
        segment = inflight_function(vehicle, action_type)
        n = len(self.segments)
        x = ca.SX.sym("x", NX)
        f = ca.SX.sym("f", NU)
        A = ca.SX.sym("A", NU, n)
        k = ca.SX.sym("k")
        xs, fs = x, f
        for i, (_, h) in enumerate(self.segments):
            xs, fs = segment(xs, fs, A[:, i], h, k)
        chain = ca.Function("inflight_chain", [x, f, A, k], [xs, fs], ["x", "f", "A", "k"], ["x_a", "f_a"])
        return load_function(packed_function(chain), codegen=codegen)

    @property
    def active(self) -> bool:
        """Whether there is a latency or a delay to predict over."""
        return bool(self.segments)

    @property
    def duration_s(self) -> float:
        """How far the prediction reaches [s]: ``lead + command_delay``."""
        return self.lead_s + self.command_delay_s

    def reset(self) -> None:
        """Forget the commands sent: before the first the motors hold the hover."""
        self._sent.clear()

    def sent(self, action: np.ndarray, motors_before: np.ndarray, motor_command: np.ndarray) -> None:
        """Record the normalised ``action`` given now, the motor thrusts [N] at its
        arrival and the thrusts it commands them to [N]."""
        self._sent.append(
            (np.array(action, dtype=float), np.array(motors_before, dtype=float), np.array(motor_command, dtype=float))
        )

    def _command(self, j: int):
        """``(action, motors at its arrival, motor command)`` of the command given ``j``
        steps ago (the hover before the first)."""
        if j <= len(self._sent):
            return self._sent[-j]
        return np.zeros(NU), self._hover, self._hover

    def motors_at_estimate(self) -> np.ndarray:
        """The motor thrusts [N] at ``t - lead``, the estimate's time: from their thrusts
        when the oldest command in flight arrived, by its lag's exact step."""
        j0, _ = self.segments[0]
        _, f_start, f_cmd = self._command(j0)
        into = -self.lead_s - (self.command_delay_s - j0 * self.dt)
        tau = float(self.vehicle.motor_time_constant)
        return f_cmd + (f_start - f_cmd) * math.exp(-max(into, 0.0) / tau)

    def predict(
        self, x0: np.ndarray, motors: np.ndarray, thrust_ratio: float = 1.0, start_motors: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(x, f)``: the state (13,) and the motor thrusts (4,) [N] when the command
        given now arrives, from the estimate ``x0`` (of ``t - lead``), the motors giving
        ``thrust_ratio`` of their nominal thrust per unit mass; ``(x0, motors)`` themselves
        when inactive.  ``start_motors``: :meth:`motors_at_estimate`, where the caller has
        it.  Positions are relative to the body at ``t - lead``."""
        if not self.segments:
            return x0, motors
        fn = self._fn
        fn.inp[:NX] = x0
        fn.inp[NX : NX + NU] = self.motors_at_estimate() if start_motors is None else start_motors
        fn.inp[NX + NU : -1] = np.concatenate([self._command(j)[0] for j, _ in self.segments])
        fn.inp[-1] = thrust_ratio
        out = np.array(fn(), dtype=float)
        x, f = out[:NX], out[NX:]
        x[Q_RB] /= np.linalg.norm(x[Q_RB])
        return x, f

    @staticmethod
    def recentred(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x with p_RB = 0, the displacement p_RB [m])``: the filter works about the body."""
        shift = np.array(x[P_RB], dtype=float)
        x = np.array(x, dtype=float)
        x[P_RB] = 0.0
        return x, shift

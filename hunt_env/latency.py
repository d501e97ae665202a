"""Delay lines of :mod:`hunt_env.realism`: the recent ground truth, read at a past time,
and the motor commands on their way to the motors."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hunt_env.frames import quat_to_rotmat
from hunt_env.sensors.truth import Truth

__all__ = ["TruthHistory", "CommandDelayLine"]

# The slices of a state's stacked vectors (TruthHistory).
_P, _Q, _V, _W, _A, _WIND = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13), slice(13, 16), slice(16, 19)
_CALM = np.zeros(3)


class TruthHistory:
    """The vehicle's ground truth at the last control steps, read at any time since.

    :param dt: control period [s] (the spacing of :meth:`push`).
    :param horizon: the oldest age :meth:`at` is asked for [s].
    """

    def __init__(self, dt: float, horizon: float):
        self.dt = dt
        n = int(math.ceil(horizon / dt - 1e-9)) + 2
        self._states: deque[Truth] = deque(maxlen=n)
        # Each state's vectors side by side (p, q, v, omega, a, wind): one interpolation
        # of the stack costs what one of a vector did (the same arithmetic per element).
        self._stacks: deque[np.ndarray] = deque(maxlen=n)
        # Readings of this step by age: the flight controller's sensors share one latency.
        self._read: dict[float, Truth] = {}

    def clear(self) -> None:
        """Start a new episode: its first :meth:`push` stands for every earlier time too."""
        self._states.clear()
        self._stacks.clear()
        self._read.clear()

    def push(self, truth: Truth) -> None:
        """Record the truth of the next control step."""
        self._states.append(truth)
        wind = _CALM if truth.wind_W is None else truth.wind_W
        self._stacks.append(np.concatenate((truth.p_WB, truth.q_WB, truth.v_WB, truth.omega_B, truth.a_WB, wind)))
        self._read.clear()

    def at(self, age: float) -> Truth:
        """The truth ``age`` seconds before the newest one.

        Exact at a multiple of ``dt``; between two control steps position, velocity, body
        rate, acceleration and wind are interpolated linearly and the attitude quaternion
        normalised-linearly.  Older than the episode: its first state.  Until the next
        :meth:`push`, the same age returns the same object (treat it as read-only).
        """
        cached = self._read.get(age)
        if cached is None:
            cached = self._read[age] = self._interpolate(age)
        return cached

    def _interpolate(self, age: float) -> Truth:
        states = self._states
        steps = age / self.dt
        n = int(math.floor(steps + 1e-9))
        frac = steps - n
        if n >= len(states) - 1:
            return states[0]
        newer = states[-1 - n]
        if frac < 1e-9:
            return newer
        older = states[-2 - n]
        w = frac
        x_new, x_old = self._stacks[-1 - n], self._stacks[-2 - n]
        if float(np.dot(older.q_WB, newer.q_WB)) < 0.0:
            x_old = x_old.copy()
            x_old[_Q] = -x_old[_Q]
        x = (1.0 - w) * x_new + w * x_old
        q = x[_Q] / np.linalg.norm(x[_Q])
        return Truth(
            t=states[-1].t - age,
            p_WB=x[_P],
            q_WB=q,
            v_WB=x[_V],
            omega_B=x[_W],
            a_WB=x[_A],
            psi0=newer.psi0,
            R_WB=quat_to_rotmat(q),
            wind_W=None if newer.wind_W is None else x[_WIND],
        )


class CommandDelayLine:
    """First in, first out: what the physics applies ``steps`` physics steps after it was
    commanded.

    :param steps: the delay in physics steps (>= 1).
    """

    def __init__(self, steps: int):
        if steps < 1:
            raise ValueError(f"CommandDelayLine needs steps >= 1, got {steps!r}")
        self.steps = steps
        self._line: deque = deque()

    def reset(self, hold) -> None:
        """Fill the line with ``hold``: what the motors get until the first command arrives."""
        self._line = deque([hold] * self.steps)

    def push(self, command):
        """Enter ``command``; returns the one that reaches the motors now."""
        self._line.append(command)
        return self._line.popleft()

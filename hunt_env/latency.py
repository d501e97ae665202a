"""Delay lines of :mod:`hunt_env.realism`: the recent ground truth, read at a past time,
and the motor commands on their way to the motors."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hunt_env.frames import quat_to_rotmat
from hunt_env.sensors.truth import Truth

__all__ = ["TruthHistory", "CommandDelayLine"]


class TruthHistory:
    """The vehicle's ground truth at the last control steps, read at any time since.

    :param dt: control period [s] (the spacing of :meth:`push`).
    :param horizon: the oldest age :meth:`at` is asked for [s].
    """

    def __init__(self, dt: float, horizon: float):
        self.dt = dt
        self._states: deque[Truth] = deque(maxlen=int(math.ceil(horizon / dt - 1e-9)) + 2)
        # Readings of this step by age: the flight controller's sensors share one latency.
        self._read: dict[float, Truth] = {}

    def clear(self) -> None:
        """Start a new episode: its first :meth:`push` stands for every earlier time too."""
        self._states.clear()
        self._read.clear()

    def push(self, truth: Truth) -> None:
        """Record the truth of the next control step."""
        self._states.append(truth)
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
        q_old = older.q_WB if float(np.dot(older.q_WB, newer.q_WB)) >= 0.0 else -older.q_WB
        q = (1.0 - w) * newer.q_WB + w * q_old
        q = q / np.linalg.norm(q)
        return Truth(
            t=states[-1].t - age,
            p_WB=(1.0 - w) * newer.p_WB + w * older.p_WB,
            q_WB=q,
            v_WB=(1.0 - w) * newer.v_WB + w * older.v_WB,
            omega_B=(1.0 - w) * newer.omega_B + w * older.omega_B,
            a_WB=(1.0 - w) * newer.a_WB + w * older.a_WB,
            psi0=newer.psi0,
            R_WB=quat_to_rotmat(q),
            wind_W=None if newer.wind_W is None else (1.0 - w) * newer.wind_W + w * older.wind_W,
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

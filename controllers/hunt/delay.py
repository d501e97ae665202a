"""Delay compensation: the NMPC plans from the state at which its command will act.

The filters estimate the state of the IMU's and attitude's reading, ``lead`` seconds
old (their latency), and a command given now reaches the motors ``command_delay``
later (both published: :attr:`hunt_env.PublishedParams.latencies` and
``command_delay``).  Over that interval the motors fly the commands already sent.  The
:class:`DelayPredictor` rolls the estimate forward through them with the NMPC's own
model (:func:`controllers.hunt.model.discrete_dynamics`), so that the NMPC's first input
is chosen for the state it meets: a Smith predictor on the published timing.  With no
latency and no delay it returns the estimate unchanged.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from controllers.hunt.model import Q_RB, discrete_dynamics
from hunt_env.validation import check_at_least, check_positive

__all__ = ["DelayPredictor", "delay_segments"]

#: Segments shorter than this are skipped [s].
_MIN_SEGMENT_S = 1e-9


def delay_segments(lead_s: float, command_delay_s: float, dt: float) -> list[tuple[int, float]]:
    """The commands in flight between the estimate and the next command's arrival.

    Times are relative to now ``t``: the estimate is of ``t - lead_s``, the command given
    now acts from ``t + command_delay_s``; the command given ``j`` control steps ago acts
    over ``[t - j dt + command_delay_s, t - (j - 1) dt + command_delay_s]``.

    :returns: ``[(j, duration_s), ...]`` in time order (oldest command first), covering
        ``[t - lead_s, t + command_delay_s]``; empty when both are zero.
    """
    check_at_least("lead_s", lead_s, 0.0)
    check_at_least("command_delay_s", command_delay_s, 0.0)
    check_positive("dt", dt)
    start, end = -lead_s, command_delay_s
    out = []
    for j in range(int(math.ceil((lead_s + command_delay_s) / dt)) + 1, 0, -1):
        lo, hi = max(start, command_delay_s - j * dt), min(end, command_delay_s - (j - 1) * dt)
        if hi - lo > _MIN_SEGMENT_S:
            out.append((j, hi - lo))
    return out


class DelayPredictor:
    """The estimate rolled forward through the commands in flight (module docstring).

    :param vehicle: the published vehicle (the NMPC's model).
    :param dt: control period [s].
    :param lead_s: age of the estimate (the flight controller's sensor latency) [s].
    :param command_delay_s: delay from a command to the motors [s].
    """

    def __init__(self, vehicle, dt: float, lead_s: float, command_delay_s: float):
        self.segments = delay_segments(lead_s, command_delay_s, dt)
        self.hover = np.full(4, vehicle.hover_thrust)
        depth = max((j for j, _ in self.segments), default=0)
        self._sent: collections.deque[np.ndarray] = collections.deque(maxlen=max(depth, 1))
        self._f = discrete_dynamics(vehicle, None) if self.segments else None

    @property
    def active(self) -> bool:
        """Whether there is anything to predict over (some latency or delay)."""
        return bool(self.segments)

    def reset(self) -> None:
        """Forget the commands sent (before them the motors hold the hover)."""
        self._sent.clear()

    def sent(self, u: np.ndarray) -> None:
        """Record the motor thrusts (4,) [N] commanded this step."""
        self._sent.append(np.asarray(u, dtype=float).copy())

    def predict(self, x0: np.ndarray) -> np.ndarray:
        """The NMPC state (13,) ``x0`` of the estimate, rolled forward to the arrival of
        the command given now (a copy; ``x0`` itself when inactive)."""
        if not self.segments:
            return x0
        x = np.asarray(x0, dtype=float)
        for j, h in self.segments:
            u = self._sent[-j] if j <= len(self._sent) else self.hover
            x = np.asarray(self._f(x, u, h)).reshape(-1)
        x[Q_RB] /= np.linalg.norm(x[Q_RB])
        return x

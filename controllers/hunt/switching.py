"""Loiter/track mode switching with hysteresis on the tracking UKF's uncertainty
(paper: Mode Switching):

    LOITER -> TRACK :  tr(P_t) <= tau_up
    TRACK -> LOITER :  tr(P_t) >= tau_down,      tau_up < tau_down

``tr(P_t)`` is :meth:`controllers.hunt.ukf.TrackingUKF.confidence`: the trace of the
target-relative position block [m^2], ``inf`` before a target is acquired.

Default thresholds (from the tracking filter at its defaults, detections at ~28 Hz with
the published detector noise: 1.5 px box centre, depth sigma 0.01 d^2; see
``tests/test_ukf.py``).  Steady-state ``tr(P)`` while detections arrive is about
0.02 m^2 at 5 m, 0.16 at 10 m, 0.55 at 15 m, 1.3 at 20 m, 2.7 at 25 m and 4.8 at 30 m (the
depth noise, 9 m at 30 m, dominates).  Without detections it grows roughly as
``s^2 t^3`` (s = 2 m/s/sqrt(s) relative-velocity walk): +5 to +15 m^2 within one second.

* ``tau_up = 1.5`` m^2 (about 0.7 m per axis): acquisition within ~20 m, reached after
  2-3 consistent detections at 5-10 m and ~0.4 s of them at 20 m; a lone detection
  cannot switch (acquisition adds 1 m sigma per axis, trace >= 3 m^2).
* ``tau_down = 8`` m^2: once tracking, it holds out to ~30 m (steady trace inside the
  band) and through detection gaps of ~1.1 s at 10 m, ~0.8 s at 20 m, ~0.35 s at 30 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

__all__ = ["Mode", "ModeSwitchConfig", "ModeSwitch", "TAU_UP_DEFAULT", "TAU_DOWN_DEFAULT"]

#: Default thresholds on tr(P) [m^2] (reasoning in the module docstring).
TAU_UP_DEFAULT = 1.5
TAU_DOWN_DEFAULT = 8.0


class Mode(str, Enum):
    """Operating regime of the HUNT expert."""

    LOITER = "loiter"
    TRACK = "track"


@dataclass(frozen=True)
class ModeSwitchConfig:
    """Hysteresis thresholds on ``tr(P_t)`` [m^2].

    :param tau_up: loiter -> track when ``tr(P) <= tau_up`` (> 0).
    :param tau_down: track -> loiter when ``tr(P) >= tau_down`` (> tau_up, finite).
    """

    tau_up: float = TAU_UP_DEFAULT
    tau_down: float = TAU_DOWN_DEFAULT

    def __post_init__(self):
        for name in ("tau_up", "tau_down"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"ModeSwitchConfig.{name} must be a finite number > 0, got {v!r}")
        if not self.tau_up < self.tau_down:
            raise ValueError(
                f"ModeSwitchConfig needs tau_up < tau_down for hysteresis, got "
                f"tau_up={self.tau_up!r}, tau_down={self.tau_down!r}"
            )


class ModeSwitch:
    """Hysteresis switch between :attr:`Mode.LOITER` and :attr:`Mode.TRACK`.

    Call :meth:`update` once per control cycle with the tracking filter's ``tr(P_t)``.
    A NaN trace counts as no information (``inf``).  On a switch the caller re-anchors
    R_t and re-initialises the UKF and the NMPC for the new mode (paper).

    :param tau_up: loiter -> track threshold [m^2].
    :param tau_down: track -> loiter threshold [m^2] (must exceed ``tau_up``).
    :param initial: starting mode.
    """

    def __init__(self, tau_up: float = TAU_UP_DEFAULT, tau_down: float = TAU_DOWN_DEFAULT, initial: Mode = Mode.LOITER):
        self.config = ModeSwitchConfig(tau_up, tau_down)
        self._initial = Mode(initial)
        self.mode = self._initial
        self.switched = False
        self.switch_count = 0

    @property
    def tau_up(self) -> float:
        return self.config.tau_up

    @property
    def tau_down(self) -> float:
        return self.config.tau_down

    def reset(self, mode: Mode | None = None) -> None:
        """Back to ``mode`` (default: the initial mode), no switch pending."""
        self.mode = self._initial if mode is None else Mode(mode)
        self.switched = False
        self.switch_count = 0

    def update(self, trace_P: float) -> bool:
        """Advance one cycle with ``tr(P_t)`` [m^2]; returns whether the mode switched."""
        try:
            tr = float(trace_P)
        except (TypeError, ValueError):
            tr = math.inf
        if math.isnan(tr):
            tr = math.inf
        new = self.mode
        if self.mode is Mode.LOITER and tr <= self.config.tau_up:
            new = Mode.TRACK
        elif self.mode is Mode.TRACK and tr >= self.config.tau_down:
            new = Mode.LOITER
        self.switched = new is not self.mode
        if self.switched:
            self.mode = new
            self.switch_count += 1
        return self.switched

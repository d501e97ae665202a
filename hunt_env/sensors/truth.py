"""Ground truth handed to the sensors each control step (never to a policy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Truth:
    """Vehicle ground truth at time ``t`` [s], in W unless named otherwise.

    ``a_WB`` is the mean linear acceleration over the last control interval (what an IMU
    integrates between samples); ``psi0`` the take-off heading that anchors R's yaw;
    ``wind_W`` the wind at the vehicle [m/s], ``None`` in calm air (``realism`` without
    wind), so the airspeed is ``v_WB - wind_W``.
    """

    t: float
    p_WB: np.ndarray
    q_WB: np.ndarray
    v_WB: np.ndarray
    omega_B: np.ndarray
    a_WB: np.ndarray
    psi0: float
    R_WB: np.ndarray  # rotation matrix of q_WB
    wind_W: np.ndarray | None = None

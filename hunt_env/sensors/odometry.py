"""Visual-odometry body velocity (optical flow + stereo scale in the paper)."""

from __future__ import annotations

import numpy as np

from hunt_env.sensors.bursts import BurstChain
from hunt_env.sensors.params import OdometryParams
from hunt_env.sensors.truth import Truth


class VisualOdometry:
    """``v_B`` with noise growing with speed and scene depth; drops out on bare views.

    ``structure`` is the fraction of depth pixels with a return (or, with the depth camera
    off, a ground-plane proxy computed by the environment); ``median_depth`` sets how far
    the tracked features are [m].

    The perception statistics of ``realism="field"`` (:mod:`hunt_env.realism`; every
    default is the ideal sensor): a per-episode scale factor in ``[1 - scale_bias,
    1 + scale_bias]``; a dropout probability per frame ``p0 (1 + dropout_rate_gain
    |omega_B|^2)`` (capped at 1; ``p0`` = ``params.dropout``), in bursts of mean length
    ``dropout_burst_frames`` (0: i.i.d.); and, when :meth:`read` is given the frame before,
    the mean velocity over the frame interval.

    :param params: data sheet.
    :param noise_scale: multiplies the noise (not the statistics above).
    :param scale_bias: relative half-width of the per-episode scale factor.
    :param dropout_rate_gain: ``g`` [s^2/rad^2].
    :param dropout_burst_frames: mean dropout burst length [frames]; 0: i.i.d.
    """

    def __init__(
        self,
        params: OdometryParams,
        noise_scale: float,
        scale_bias: float = 0.0,
        dropout_rate_gain: float = 0.0,
        dropout_burst_frames: float = 0.0,
    ):
        self.params, self.scale = params, noise_scale
        self.scale_bias, self.dropout_rate_gain = float(scale_bias), float(dropout_rate_gain)
        self._dropout = (
            BurstChain("odometry_dropout_burst_frames", params.dropout, dropout_burst_frames)
            if dropout_burst_frames > 0
            else None
        )
        self._dropout_rng: np.random.Generator | None = None
        #: The episode's scale factor (1: unbiased).
        self.scale_factor = 1.0

    def reset(self, rng: np.random.Generator) -> None:
        pass  # memoryless: each frame is an independent two-view estimate

    def reset_statistics(self, scale_rng: np.random.Generator | None, dropout_rng: np.random.Generator | None) -> None:
        """Start an episode's perception statistics: draw the scale factor from
        ``scale_rng`` and the dropout chain's state from ``dropout_rng`` (each only where
        its knob is on; the streams are the environment's, one per effect)."""
        self.scale_factor = 1.0
        if self.scale_bias > 0:
            self.scale_factor = float(scale_rng.uniform(1.0 - self.scale_bias, 1.0 + self.scale_bias))
        if self._dropout is not None:
            self._dropout_rng = dropout_rng
            self._dropout.reset(dropout_rng)

    def dropout_probability(self, omega_B: np.ndarray) -> float:
        """Per-frame dropout probability at the body rate ``omega_B`` [rad/s]."""
        p0 = self.params.dropout
        if self.dropout_rate_gain == 0.0:
            return p0
        return min(1.0, p0 * (1.0 + self.dropout_rate_gain * float(omega_B @ omega_B)))

    def read(
        self,
        truth: Truth,
        structure: float,
        median_depth: float,
        rng: np.random.Generator,
        earlier: Truth | None = None,
        interval: float = 0.0,
    ) -> tuple[np.ndarray, bool]:
        """The estimate of the frame at ``truth`` and whether it is valid.

        :param earlier: the truth ``interval`` [s] before (the previous frame): the
            velocity is then the mean over the interval, ``R_WB^T (p_WB - p_WB') /
            interval`` in the newer body frame; ``None``: the velocity at the instant.
        """
        p, s = self.params, self.scale
        dropped = None
        if self._dropout is not None:  # the chain advances every frame, bare views included
            dropped = self._dropout.step(self._dropout_rng, self.dropout_probability(truth.omega_B))
        if structure < p.min_structure:
            return np.zeros(3), False
        if dropped is None:
            dropped = rng.random() < self.dropout_probability(truth.omega_B)
        if dropped:
            return np.zeros(3), False
        if earlier is None:
            v_B = truth.R_WB.T @ truth.v_WB
        else:
            v_B = truth.R_WB.T @ ((truth.p_WB - earlier.p_WB) / interval)
        if self.scale_factor != 1.0:
            v_B = self.scale_factor * v_B
        sigma = (p.base + p.per_speed * float(np.linalg.norm(v_B)) + p.per_depth * median_depth) * s
        return v_B + rng.normal(0.0, sigma, 3), True

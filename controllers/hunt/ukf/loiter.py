"""The loitering UKF of the HUNT expert (:mod:`controllers.hunt.ukf`)."""

from __future__ import annotations

import math

import numpy as np

from controllers.hunt.ukf.config import DBA, DBP, DTH, DV, ERROR_STATE_DIM, UKFConfig
from controllers.hunt.ukf.core import (
    E_Z,
    ManifoldUKF,
    all_finite,
    batch_quat_exp,
    batch_quat_rotate,
)
from hunt_env.frames import quat_normalize, quat_to_rotmat

__all__ = ["LoiterUKF"]

# The barometer measures p_z + b_p; stacked below the attitude (which measures dtheta).
_H_ALTITUDE = np.zeros((1, ERROR_STATE_DIM))
_H_ALTITUDE[0, 2] = 1.0
_H_ALTITUDE[0, DBP] = 1.0
_H_ATTITUDE_ALTITUDE = np.vstack([np.eye(ERROR_STATE_DIM)[DTH], _H_ALTITUDE])
_H_ALTITUDE.flags.writeable = False
_H_ATTITUDE_ALTITUDE.flags.writeable = False


class LoiterUKF(ManifoldUKF):
    """UKF of the loitering mode (paper: Loitering Mode, State Estimation).

    R_t is anchored to gravity and the take-off heading (the yaw of the flight
    controller's attitude) and held fixed; its origin is the ground point under the
    vehicle at :meth:`reset`, so ``p_RB`` starts at ``(0, 0, altitude)``.  The horizontal
    position then drifts (it is unobservable, as the paper notes); references are built
    relative to the current estimate, so that drift never reaches the commanded goal.

    Process model (IMU ``z_process = [a_B, omega_B]``, step dt [s]):

        q <- q * exp((omega_B - b_g) dt)
        v <- v + (R(q) (a_B - b_a) - g e_z) dt      (q already propagated: see below)
        p <- p + v dt                               (v before the step)
        b_p, b_a, b_g: random walks

    Observation timing follows ``hunt_env``: the readings of step k describe the interval
    that ended at k (the accelerometer is the mean specific force over it, in the body at
    k), so :meth:`step` predicts with the new observation and then fuses its other fields,
    and the specific force is rotated with the propagated attitude.

    Measurements (``z_update = [p_z, v]`` plus attitude):

        barometer   z = p_z + b_p                           (update_altitude)
        odometry    z = R(q)^T v  (velocity in B)            (update_velocity)
        attitude    z = q_RB                                 (update_attitude)

    Usage: ``ukf.reset(q_RB, altitude)`` then every control step ``ukf.step(obs, dt)``
    (or ``predict`` followed by the ``update_*`` of the fresh readings).
    """

    def __init__(self, config: UKFConfig | None = None):
        super().__init__(config)
        self.reset(np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
        self._attitude_initialised = False

    def reset(self, q_RB, altitude: float, v_B=None, carry_from: ManifoldUKF | None = None) -> None:
        """Anchor R_t here: ``p_RB = (0, 0, altitude)``, ``v_RB = R(q) v_B``.

        :param q_RB: attitude observation (4,), scalar first.
        :param altitude: barometric altitude [m].
        :param v_B: visual-odometry velocity in B [m/s], or None (then v = 0, wide prior).
        :param carry_from: another filter whose attitude, biases and their covariance are
            kept (the switch back from tracking); otherwise biases start at zero.
        """
        c = self.config
        q = np.asarray(q_RB, dtype=float).reshape(-1)
        q_ok = q.shape == (4,) and all_finite(q) and np.linalg.norm(q) > 0.5
        q = quat_normalize(q) if q_ok else np.array([1.0, 0.0, 0.0, 0.0])
        alt = float(altitude) if all_finite(altitude) else 0.0
        v_B_arr = None if v_B is None else np.asarray(v_B, dtype=float).reshape(-1)
        v_ok = v_B_arr is not None and v_B_arr.shape == (3,) and all_finite(v_B_arr)
        v_RB = quat_to_rotmat(q) @ v_B_arr if v_ok else np.zeros(3)
        self._set_state([0.0, 0.0, alt], v_RB, q, 0.0, np.zeros(3), np.zeros(3))
        sv = c.sigma_v0_measured if v_ok else c.sigma_v0
        P = np.diag(
            [c.sigma_p0_xy**2] * 2
            + [c.sigma_p0_z**2]
            + [sv**2] * 3
            + [c.sigma_theta0**2] * 3
            + [c.sigma_bp0**2]
            + [c.sigma_ba0**2] * 3
            + [c.sigma_bg0**2] * 3
        )
        self._set_covariance(P)
        self._attitude_initialised = q_ok
        self._gyro = None
        self._last_imu = None
        if carry_from is not None:
            self._carry_attitude_and_biases(carry_from)
            self._set_state([0.0, 0.0, alt], v_RB, self.q_RB, self.b_p, self.b_a, self.b_g)

    def _propagate_velocity(self, dX, r, dt, a_B):
        # The reading of step k is the mean specific force over [k-1, k] expressed in the
        # body at k (hunt_env's IMU), so it is rotated with the propagated attitude
        # q r_i: R(q r_i) f = R(q) R(r_i) f.
        f_B = a_B - (self.b_a + dX[:, DBA])
        a_R = batch_quat_rotate(r, f_B) @ quat_to_rotmat(self.q_RB.tolist()).T - self.config.gravity * E_Z
        V = (self.v_RB + dX[:, DV]) + a_R * dt
        v_mean = self._Wm @ V
        return v_mean, V - v_mean

    def _process_noise_diag(self, dt):
        c = self.config
        k = c.process_noise_inflation**2
        sa, sg = c.accel_noise, c.gyro_noise
        return (
            [k * (0.5 * sa * dt * dt) ** 2 + 1e-12] * 3
            + [k * (sa * dt) ** 2] * 3
            + [k * (sg * dt) ** 2] * 3
            + [c.baro_bias_walk**2 * dt + 1e-14]
            + [c.accel_bias_walk**2 * dt + 1e-14] * 3
            + [c.gyro_bias_walk**2 * dt + 1e-16] * 3
        )

    def predict(self, accel, gyro, dt: float) -> bool:
        """Propagate with the IMU over dt [s].

        :param accel: specific force ``a_B`` [m/s^2] (+g on z at rest).
        :param gyro: body rate ``omega_B`` [rad/s].
        :param dt: step [s], in (0, 1]; other values are ignored.
        :returns: True when propagated with fresh IMU readings; False on a dropout (time
            still advances: the last finite readings are held for ``imu_hold_steps``
            steps, then neutral ones, zero acceleration and rate, are used) or a rejected
            dt.
        """
        if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and 0.0 < dt <= 1.0):
            return False
        imu, fresh = self._hold_imu(accel, gyro)
        if imu is None:  # no usable reading: hold attitude and velocity (a = R^T g e_z + b_a)
            a_hold = quat_to_rotmat(self.q_RB.tolist()).T @ (self.config.gravity * E_Z) + self.b_a
            imu = (a_hold, self.b_g.copy())
        ok = self._unscented_predict(float(dt), imu[1], imu[0])
        if ok:
            self._gyro = np.array(imu[1], dtype=float)
        return ok and fresh

    def _altitude_residual(self, altitude):
        """``(H, y, R)`` of a barometric altitude [m] for :meth:`_linear_update`, or None."""
        z = np.asarray(altitude, dtype=float).reshape(-1)
        if z.shape != (1,) or not math.isfinite(z[0]):
            return None
        return _H_ALTITUDE, z - (self.p_RB[2] + self.b_p), np.array([[self.config.baro_noise**2]])

    def update_altitude(self, altitude) -> bool:
        """Fuse the barometric altitude [m]: ``z = p_z + b_p``."""
        m = self._altitude_residual(altitude)
        if m is None:
            return False
        ok, _ = self._linear_update(*m)
        return ok

    def update_attitude_and_altitude(self, q_RB, altitude) -> tuple[bool, bool]:
        """Fuse an attitude and a barometer reading as one stacked linear update.

        The two sensors' noises are independent (block-diagonal R), so this is the
        sequential :meth:`update_attitude` then :meth:`update_altitude` up to the attitude
        error's re-centring between the two, a second-order term (see the tests).  When
        either reading is unusable (or the attitude is not initialised yet) it falls back
        to the two single updates, which is also what happens if the stacked one fails.

        :returns: ``(attitude fused, altitude fused)``.
        """
        q = self._attitude_reading(q_RB)
        alt = self._altitude_residual(altitude)
        if q is not None and alt is not None and self._attitude_initialised:
            _, y_att, R_att = self._attitude_residual(q)
            R = np.zeros((4, 4))
            R[:3, :3] = R_att
            R[3, 3] = alt[2][0, 0]
            ok, _ = self._linear_update(_H_ATTITUDE_ALTITUDE, np.concatenate([y_att, alt[1]]), R)
            if ok:
                return True, True
        return self.update_attitude(q_RB), self.update_altitude(altitude)

    def velocity_noise(self, v_B, median_depth: float | None = None) -> float:
        """Per-axis visual-odometry sigma [m/s]: ``base + per_speed |v| + per_depth d``."""
        c = self.config
        if isinstance(median_depth, float):
            d = median_depth if math.isfinite(median_depth) else c.vo_default_depth
        else:
            d = c.vo_default_depth if median_depth is None or not all_finite(median_depth) else float(median_depth)
        v = np.asarray(v_B, dtype=float).reshape(-1)
        return c.vo_base + c.vo_per_speed * math.sqrt(float(v @ v)) + c.vo_per_depth * max(d, 0.0)

    @staticmethod
    def _velocity_reading(v_B, valid) -> np.ndarray | None:
        """The odometry velocity (3,) when it is valid and finite, else None."""
        z = np.asarray(v_B, dtype=float).reshape(-1)
        val = np.asarray(valid, dtype=float).reshape(-1)
        if z.shape != (3,) or not all_finite(z, val) or val.size < 1 or val[0] < 0.5:
            return None
        return z

    def update_velocity(self, v_B, valid=1.0, median_depth: float | None = None) -> bool:
        """Fuse the visual-odometry velocity in B [m/s]: ``z = R(q)^T v``.

        :param v_B: observation ``velocity`` (3,).
        :param valid: observation ``velocity_valid``; skipped when 0 (or non-finite).
        :param median_depth: median scene depth [m] for the noise model, if known.
        """
        z = self._velocity_reading(v_B, valid)
        return z is not None and self._fuse_velocity(z, median_depth)

    def _fuse_velocity(self, z: np.ndarray, median_depth: float | None) -> bool:
        # Noise at the *estimated* speed: at the measured one, slow readings would weigh
        # more and bias the estimate low (the same effect as for the detection depth).
        sigma = self.velocity_noise(self.v_RB, median_depth)
        R = sigma**2 * self._I[DV, DV]
        R_RB = quat_to_rotmat(self.q_RB.tolist())

        def h(dX):
            # R(q exp(dtheta))^T (v + dv) = R(exp(-dtheta)) R(q)^T (v + dv); rows of (v + dv)^T R(q).
            return batch_quat_rotate(batch_quat_exp(-dX[:, DTH]), (self.v_RB + dX[:, DV]) @ R_RB)

        return self._sigma_update(h, z, R)

    @staticmethod
    def median_depth(depth) -> float | None:
        """Median of the valid (finite, > 0) returns of a depth image [m], or None."""
        if depth is None:
            return None
        d = np.asarray(depth, dtype=float).ravel()
        d = d[np.isfinite(d) & (d > 0)]
        n = d.size
        if n == 0:
            return None
        # np.median's own result (the middle value, or the mean of the two middle ones)
        # from one partition, without its generic-axis overhead.
        k = n // 2
        if n % 2:
            return float(np.partition(d, k)[k])
        part = np.partition(d, (k - 1, k))
        return float((part[k - 1] + part[k]) / 2.0)

    def step(self, observation: dict, dt: float) -> dict[str, bool]:
        """One control cycle from an observation Dict: predict, then every fresh update
        (attitude and altitude stacked, :meth:`update_attitude_and_altitude`).

        :returns: which parts were applied (``predict``, ``attitude``, ``altitude``,
            ``velocity``).
        """
        applied = {"predict": self.predict(observation.get("accel"), observation.get("gyro"), dt)}
        applied["attitude"], applied["altitude"] = self.update_attitude_and_altitude(
            observation.get("attitude"), observation.get("altitude")
        )
        z = self._velocity_reading(observation.get("velocity"), observation.get("velocity_valid", 0.0))
        # The depth median only sets the odometry noise: computed when a reading is fused.
        applied["velocity"] = z is not None and self._fuse_velocity(z, self.median_depth(observation.get("depth")))
        return applied

    def confidence(self) -> float:
        """``tr(P_pp)`` [m^2] of the loiter filter (grows with horizontal drift; the mode
        switch reads the tracking filter's, not this one)."""
        return super().confidence()

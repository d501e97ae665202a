"""Unscented Kalman filters of the HUNT expert on the instantaneous relative frame R_t.

Both filters keep the paper's state (Methodology, Loitering/Tracking State Estimation)

    x = [p_RB (3), v_RB (3), q_RB (4), b_p (1), b_a (3), b_g (3)]          (17 numbers)

with a 16-dimensional error state ``dx = [dp, dv, dtheta, db_p, db_a, db_g]``.  The attitude
error is a rotation vector in the *body* frame (right perturbation):
``q_true = q_hat * exp(dtheta)``.  Sigma points are generated on the manifold
(``x [+] dx``), propagated through the nonlinear model, and averaged on the manifold
(iterated weighted mean of rotation-vector deviations).  The unscented transform is the
standard scaled one (Merwe: alpha, beta, kappa), written here on numpy because filterpy is
unmaintained and has no manifold (quaternion) support.

Units: p [m], v [m/s], q unit quaternion scalar first (``hunt_env.frames`` convention:
q_RB rotates B-vectors into R), b_p [m], b_a [m/s^2], b_g [rad/s].

Frames (DESIGN.md): B body (x forward, y left, z up); R gravity aligned, z up.

* :class:`LoiterUKF`: R_t anchored to gravity and the take-off heading, origin under the
  take-off point on the ground, so the state starts at ``p_RB = (0, 0, altitude)``.
  Propagated with accelerometer and gyroscope, updated with barometric altitude,
  visual-odometry velocity and the flight controller's attitude.
* :class:`TrackingUKF`: R_t re-anchored on the target every cycle (origin at the target,
  gravity aligned, axes shared with the loiter frame, so yaw is the flight controller's).
  Propagated with the gyroscope only, updated with the detection's target-relative position
  and the flight controller's attitude.  ``confidence()`` is the paper's ``tr(P_t)``.

Attitude as a measurement: the paper treats attitude as an instantaneous relative
observable (roll and pitch from gravity, yaw relative to the take-off heading), so the
flight controller's ``q_RB`` (observation ``attitude``) is fused as a direct measurement of
the attitude state in both filters.  Its yaw *defines* the yaw of R_t: its slow drift is a
drift of the frame, not an error the filter could or should remove.

Robustness: NaN/inf in any input is a dropout (that update is skipped and the call returns
``False``); ``predict``/``update_*`` never raise on bad sensor data; the covariance is kept
symmetric positive definite (symmetrised after every step, eigenvalue floor on failure of
the Cholesky factorisation, Joseph form for the linear updates).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields

import numpy as np

from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.frames import (
    quat_conjugate,
    quat_from_rotvec,
    quat_from_yaw,
    quat_multiply,
    quat_normalize,
    quat_to_rotmat,
    rotz,
    skew,
)
from hunt_env.sensors.params import SensorParams
from hunt_env.vehicle import VehicleParams

__all__ = ["UKFConfig", "LoiterUKF", "TrackingUKF", "ERROR_STATE_DIM", "STATE_DIM"]

#: Nominal state size (quaternion attitude) and error-state size (rotation-vector attitude).
STATE_DIM = 17
ERROR_STATE_DIM = 16

# Error-state index blocks.
_P = slice(0, 3)
_V = slice(3, 6)
_TH = slice(6, 9)
_BP = 9
_BA = slice(10, 13)
_BG = slice(13, 16)

_E_Z = np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------
# Batched quaternion maps.  Same convention as hunt_env.frames (scalar first, Hamilton
# product); frames.quat_multiply / quat_to_rotmat are called on transposed (4, M) arrays,
# and the exp/log below are batched forms of frames.quat_from_rotvec and its inverse.
# ---------------------------------------------------------------------------------------


def _quat_mul(q_AB: np.ndarray, q_BC: np.ndarray) -> np.ndarray:
    """Hamilton product of (M, 4) or (4,) arrays (broadcast), returns (M, 4)."""
    return quat_multiply(np.asarray(q_AB).T, np.asarray(q_BC).T).T


def _quat_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vectors (M, 3) [rad] -> unit quaternions (M, 4)."""
    angle = np.linalg.norm(phi, axis=-1)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    s = np.where(small, 0.5 - angle * angle / 48.0, np.sin(0.5 * angle) / safe)
    return np.concatenate([np.cos(0.5 * angle)[..., None], s[..., None] * phi], axis=-1)


def _quat_log(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (M, 4) -> rotation vectors (M, 3) [rad], shortest rotation."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., 0]
    u = q[..., 1:]
    n = np.linalg.norm(u, axis=-1)
    small = n < 1e-8
    scale = np.where(small, 2.0 / np.maximum(w, 1e-12), 2.0 * np.arctan2(n, w) / np.where(small, 1.0, n))
    return scale[..., None] * u


def _quaternion_mean(Q: np.ndarray, W: np.ndarray, iterations: int = 5, tol: float = 1e-4):
    """Weighted mean of unit quaternions (M, 4) on the manifold (iterated mean of
    body-frame rotation-vector deviations, started at ``Q[0]``).

    Once the mean step is below ``tol`` [rad] the last step is applied to the deviations
    to first order (``e_i - e_mean``, error O(tol |e|)) instead of another iteration.

    :returns: ``(q_mean (4,), deviations log(q_mean^-1 Q_i) (M, 3))``.
    """
    q_mean = Q[0]
    for _ in range(iterations):
        e = _quat_log(_quat_mul(quat_conjugate(q_mean), Q))
        e_mean = W @ e
        q_mean = quat_multiply(q_mean, quat_from_rotvec(e_mean))
        q_mean = q_mean / math.sqrt(float(q_mean @ q_mean))
        if float(e_mean @ e_mean) < tol * tol:
            return q_mean, e - e_mean
    return q_mean, _quat_log(_quat_mul(quat_conjugate(q_mean), Q))


def _quat_rotate(q_AB: np.ndarray, v_B: np.ndarray) -> np.ndarray:
    """``v_A = R(q_AB) v_B`` for (M, 4) quaternions and (M, 3) vectors (batched form of
    frames.quat_rotate: ``v + w t + u x t`` with ``t = 2 u x v``)."""
    u = q_AB[:, 1:]
    t = 2.0 * np.cross(u, v_B)
    return v_B + q_AB[:, :1] * t + np.cross(u, t)


def _finite(*arrays) -> bool:
    return all(bool(np.isfinite(np.asarray(a, dtype=float)).all()) for a in arrays)


# ---------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UKFConfig:
    """Unscented transform, noise and tuning of both HUNT filters (SI units).

    Sensor noise fields are 1-sigma values from ``hunt_env.sensors.params`` (use
    :meth:`from_sensor_params` to follow an environment's ``noise_scale``).

    :param alpha: sigma-point spread (scaled UT); 0.5 puts the points at 2 sigma.
    :param beta: prior-distribution term (2 is optimal for Gaussians).
    :param kappa: secondary scaling (0).
    :param gravity: gravitational acceleration g [m/s^2].
    :param accel_noise: accelerometer white noise per sample [m/s^2].
    :param gyro_noise: gyroscope white noise per sample [rad/s].
    :param accel_bias_walk: accelerometer bias random walk [m/s^2/sqrt(s)].
    :param gyro_bias_walk: gyroscope bias random walk [rad/s/sqrt(s)].
    :param process_noise_inflation: factor on the IMU-driven process noise for what the
        per-sample model leaves out (sampling vs integration over the step, vibration).
    :param baro_noise: barometer white noise [m].
    :param baro_bias_walk: barometer bias random walk [m/sqrt(s)].
    :param attitude_tilt_noise: roll/pitch noise of the attitude observation [rad].
    :param attitude_yaw_noise: yaw noise of the attitude observation [rad].
    :param attitude_yaw_drift_walk: random walk of the attitude observation's yaw
        [rad/sqrt(s)]; R_t's yaw follows it, so it enters the attitude process noise
        (about R's z axis) instead of being blamed on the gyro bias.
    :param vo_base: visual-odometry per-axis noise floor [m/s].
    :param vo_per_speed: visual-odometry noise per unit speed [(m/s)/(m/s)].
    :param vo_per_depth: visual-odometry noise per metre of median scene depth [(m/s)/m].
    :param vo_default_depth: median scene depth assumed when none is given [m].
    :param box_noise: detection box-centre noise [px] on the 320x240 detector image.
    :param detection_depth_noise: detection depth noise coefficient k, sigma = k d^2 [1/m].
    :param track_accel_walk_xy: horizontal relative-velocity random walk of the tracking
        filter [m/s/sqrt(s)]: covers target *and* vehicle accelerations (no accelerometer).
    :param track_accel_walk_z: vertical relative-velocity random walk [m/s/sqrt(s)].
    :param sigma_p0_z: initial altitude sigma of the loiter filter [m].
    :param sigma_p0_xy: initial horizontal sigma of the loiter filter [m] (R_t origin).
    :param sigma_v0: initial velocity sigma without a velocity reading [m/s].
    :param sigma_v0_measured: initial velocity sigma when a velocity reading is given [m/s].
    :param sigma_theta0: initial attitude sigma [rad].
    :param sigma_bp0: initial barometer-bias sigma [m].
    :param sigma_ba0: initial accelerometer-bias sigma [m/s^2].
    :param sigma_bg0: initial gyroscope-bias sigma [rad/s].
    :param track_sigma_p0: extra position sigma at (re)acquisition of a target [m], so one
        detection alone cannot bring ``tr(P)`` under the switching threshold.
    :param track_sigma_v0: relative-velocity sigma at (re)acquisition [m/s].
    :param gate_chi2: chi-square gate on the 3-dof detection innovation (99.9 %: 16.27);
        ``inf`` disables gating.
    :param max_gate_rejections: consecutive gated detections after which the next one
        re-initialises the target (the old estimate is taken as lost).
    :param max_position_var: cap on each position variance [m^2] (the loiter filter's
        horizontal position is unobservable and would grow without bound).
    :param jitter: eigenvalue floor keeping the covariance positive definite.
    :param imu_hold_steps: steps an IMU dropout is bridged with the last reading before
        neutral readings (zero acceleration and rate) take over.
    :param min_detection_confidence: detections below this confidence are not fused.
    """

    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0
    gravity: float = 9.81
    accel_noise: float = 0.08
    gyro_noise: float = 0.004
    accel_bias_walk: float = 0.002
    gyro_bias_walk: float = 0.0002
    process_noise_inflation: float = 2.0
    baro_noise: float = 0.08
    baro_bias_walk: float = 0.01
    attitude_tilt_noise: float = 0.004
    attitude_yaw_noise: float = 0.002
    attitude_yaw_drift_walk: float = 0.002
    vo_base: float = 0.03
    vo_per_speed: float = 0.02
    vo_per_depth: float = 0.004
    vo_default_depth: float = 8.0
    box_noise: float = 1.5
    detection_depth_noise: float = 0.01
    track_accel_walk_xy: float = 2.0
    track_accel_walk_z: float = 1.0
    sigma_p0_z: float = 0.3
    sigma_p0_xy: float = 1e-3
    sigma_v0: float = 1.0
    sigma_v0_measured: float = 0.3
    sigma_theta0: float = 0.02
    sigma_bp0: float = 0.2
    sigma_ba0: float = 0.05
    sigma_bg0: float = 0.003
    track_sigma_p0: float = 1.0
    track_sigma_v0: float = 2.0
    gate_chi2: float = 16.27
    max_gate_rejections: int = 5
    max_position_var: float = 1e4
    jitter: float = 1e-10
    imu_hold_steps: int = 5
    min_detection_confidence: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
                raise ValueError(f"UKFConfig.{f.name} must be a number, got {v!r}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"UKFConfig.alpha must be in (0, 1], got {self.alpha!r}")
        if not self.beta >= 0.0:
            raise ValueError(f"UKFConfig.beta must be >= 0, got {self.beta!r}")
        if not self.alpha**2 * (ERROR_STATE_DIM + self.kappa) > 0.0:
            raise ValueError(f"UKFConfig.kappa must keep alpha^2 (n + kappa) > 0, got {self.kappa!r}")
        positive = (
            "gravity",
            "accel_noise",
            "gyro_noise",
            "baro_noise",
            "attitude_tilt_noise",
            "attitude_yaw_noise",
            "vo_base",
            "box_noise",
            "sigma_p0_z",
            "sigma_p0_xy",
            "sigma_v0",
            "sigma_v0_measured",
            "sigma_theta0",
            "sigma_bp0",
            "sigma_ba0",
            "sigma_bg0",
            "track_sigma_v0",
            "gate_chi2",
            "max_position_var",
            "jitter",
            "process_noise_inflation",
            "vo_default_depth",
        )
        for name in positive:
            v = getattr(self, name)
            if not v > 0.0:
                raise ValueError(f"UKFConfig.{name} must be > 0, got {v!r}")
        non_negative = (
            "accel_bias_walk",
            "gyro_bias_walk",
            "baro_bias_walk",
            "vo_per_speed",
            "vo_per_depth",
            "attitude_yaw_drift_walk",
            "detection_depth_noise",
            "track_accel_walk_xy",
            "track_accel_walk_z",
            "track_sigma_p0",
            "min_detection_confidence",
        )
        for name in non_negative:
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"UKFConfig.{name} must be finite and >= 0, got {v!r}")
        for name in ("max_gate_rejections", "imu_hold_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= (1 if name == "max_gate_rejections" else 0)):
                raise ValueError(
                    f"UKFConfig.{name} must be a non-negative integer (>= 1 for max_gate_rejections), got {v!r}"
                )

    @classmethod
    def from_sensor_params(
        cls,
        sensors: SensorParams = SensorParams(),
        vehicle: VehicleParams = VehicleParams(),
        noise_scale: float = 1.0,
        min_noise_scale: float = 0.1,
        **overrides,
    ) -> UKFConfig:
        """Noise covariances from the published sensor data sheets.

        :param sensors: the environment's sensor parameters.
        :param vehicle: the vehicle parameters (for g).
        :param noise_scale: the environment's noise scale (multiplies every sigma).
        :param min_noise_scale: floor on the scale used here, so a noiseless environment
            still gives a well-conditioned filter.
        :param overrides: any other :class:`UKFConfig` field.
        """
        if not (math.isfinite(noise_scale) and noise_scale >= 0):
            raise ValueError(f"noise_scale must be finite and >= 0, got {noise_scale!r}")
        s = max(noise_scale, min_noise_scale)
        imu, att, baro = sensors.imu, sensors.attitude, sensors.barometer
        vo, det = sensors.odometry, sensors.detector
        values = dict(
            gravity=vehicle.gravity,
            accel_noise=s * imu.accel_noise,
            gyro_noise=s * imu.gyro_noise,
            accel_bias_walk=s * imu.accel_bias_walk,
            gyro_bias_walk=s * imu.gyro_bias_walk,
            baro_noise=s * baro.noise,
            baro_bias_walk=s * baro.bias_walk,
            attitude_tilt_noise=s * att.tilt_noise,
            attitude_yaw_noise=s * att.yaw_noise,
            attitude_yaw_drift_walk=s * att.yaw_drift_walk,
            vo_base=s * vo.base,
            vo_per_speed=s * vo.per_speed,
            vo_per_depth=s * vo.per_depth,
            box_noise=s * det.box_noise,
            detection_depth_noise=s * det.depth_noise,
            sigma_bp0=max(s * baro.bias_init, 0.02),
            sigma_ba0=max(s * imu.accel_bias_init, 0.005),
            sigma_bg0=max(s * imu.gyro_bias_init, 3e-4),
        )
        values.update(overrides)
        return cls(**values)


# ---------------------------------------------------------------------------------------
# Shared core
# ---------------------------------------------------------------------------------------


class _ManifoldUKF(ABC):
    """Sigma points, manifold mean, predict/update machinery shared by both filters."""

    def __init__(self, config: UKFConfig | None = None):
        self.config = config if config is not None else UKFConfig()
        c = self.config
        n = ERROR_STATE_DIM
        lam = c.alpha**2 * (n + c.kappa) - n
        self._gamma = math.sqrt(n + lam)
        self._Wm = np.full(2 * n + 1, 0.5 / (n + lam))
        self._Wm[0] = lam / (n + lam)
        self._Wc = self._Wm.copy()
        self._Wc[0] += 1.0 - c.alpha**2 + c.beta
        self.p_RB = np.zeros(3)
        self.v_RB = np.zeros(3)
        self.q_RB = np.array([1.0, 0.0, 0.0, 0.0])
        self.b_p = 0.0
        self.b_a = np.zeros(3)
        self.b_g = np.zeros(3)
        self._P = np.eye(n)
        self._L = None  # Cholesky factor of _P, cached by _set_covariance
        self._gyro = None  # last gyroscope reading used in predict [rad/s]
        self._last_imu = None  # last finite IMU input, held through a dropout
        self._attitude_initialised = False

    # ---- state access --------------------------------------------------------------

    @property
    def P(self) -> np.ndarray:
        """Error-state covariance (16, 16): [dp, dv, dtheta (body), db_p, db_a, db_g].
        Read it, do not edit it in place (a Cholesky factor of it is cached)."""
        return self._P

    @P.setter
    def P(self, value: np.ndarray) -> None:
        self._set_covariance(np.array(value, dtype=float))

    @property
    def x(self) -> np.ndarray:
        """Nominal state ``[p_RB, v_RB, q_RB, b_p, b_a, b_g]`` (17,)."""
        return np.concatenate([self.p_RB, self.v_RB, self.q_RB, [self.b_p], self.b_a, self.b_g])

    @property
    def omega_B(self) -> np.ndarray:
        """Body rate [rad/s]: the last gyroscope reading minus the current bias estimate
        (zero before any reading)."""
        return np.zeros(3) if self._gyro is None else self._gyro - self.b_g

    def nmpc_state(self) -> np.ndarray:
        """The NMPC's initial state (paper: UKF state without biases, with angular
        velocity): ``[p_RB, v_RB, q_RB, omega_B]`` (13,), same layout as the references."""
        return np.concatenate([self.p_RB, self.v_RB, self.q_RB, self.omega_B])

    def _set_state(self, p, v, q, b_p, b_a, b_g):
        self.p_RB = np.array(p, dtype=float).reshape(3)
        self.v_RB = np.array(v, dtype=float).reshape(3)
        self.q_RB = quat_normalize(np.array(q, dtype=float).reshape(4))
        self.b_p = float(b_p)
        self.b_a = np.array(b_a, dtype=float).reshape(3)
        self.b_g = np.array(b_g, dtype=float).reshape(3)

    def _snapshot(self):
        return (self.p_RB, self.v_RB, self.q_RB, self.b_p, self.b_a, self.b_g, self._P, self._L)

    def _restore(self, snap):
        self.p_RB, self.v_RB, self.q_RB, self.b_p, self.b_a, self.b_g, self._P, self._L = snap

    def _carry_attitude_and_biases(self, other: _ManifoldUKF):
        """Copy attitude, biases and their joint covariance block from another filter."""
        idx = np.r_[6:16]
        self.q_RB = other.q_RB.copy()
        self.b_p, self.b_a, self.b_g = other.b_p, other.b_a.copy(), other.b_g.copy()
        P = self._P.copy()
        P[np.ix_(idx, idx)] = other.P[np.ix_(idx, idx)]
        self._set_covariance(P)
        self._gyro = None if other._gyro is None else other._gyro.copy()
        self._attitude_initialised = other._attitude_initialised

    # ---- covariance hygiene -------------------------------------------------------

    def _set_covariance(self, P: np.ndarray) -> None:
        """Store P symmetric with capped position variances; its Cholesky factor is
        computed when sigma points next need it (:meth:`_sqrt_P`), where an eigenvalue
        floor at ``jitter`` repairs a factorisation that fails.  Linear updates are in
        Joseph form and keep P positive definite between sigma-point steps."""
        P = 0.5 * (P + P.T)
        cap = self.config.max_position_var
        d = np.diag(P)[:3]
        if np.any(d > cap):
            s = np.ones(ERROR_STATE_DIM)
            s[:3] = np.sqrt(np.minimum(1.0, cap / np.maximum(d, 1e-300)))
            P = P * s[:, None] * s[None, :]  # congruence with a diagonal keeps P > 0
        if not np.isfinite(P).all():
            raise FloatingPointError("non-finite covariance")
        self._P, self._L = P, None

    def _sqrt_P(self) -> np.ndarray:
        if self._L is None:
            try:
                L = np.linalg.cholesky(self._P)
            except np.linalg.LinAlgError:
                w, U = np.linalg.eigh(self._P)
                P = (U * np.maximum(w, self.config.jitter)) @ U.T
                self._P = 0.5 * (P + P.T) + self.config.jitter * np.eye(ERROR_STATE_DIM)
                L = np.linalg.cholesky(self._P)
            self._L = L
        return self._L

    # ---- sigma points on the manifold ------------------------------------------------

    def _sigma_offsets(self) -> np.ndarray:
        """Error-state offsets of the 2n+1 sigma points (2n+1, 16)."""
        S = self._gamma * self._sqrt_P()
        return np.vstack([np.zeros(ERROR_STATE_DIM), S.T, -S.T])

    def _boxplus(self, dX: np.ndarray):
        """Sigma points ``x [+] dX`` as a tuple of batched components."""
        return (
            self.p_RB + dX[:, _P],
            self.v_RB + dX[:, _V],
            _quat_mul(self.q_RB, _quat_exp(dX[:, _TH])),
            self.b_p + dX[:, _BP],
            self.b_a + dX[:, _BA],
            self.b_g + dX[:, _BG],
        )

    def _manifold_mean(self, X):
        """Weighted mean of batched sigma points and their error-state deviations."""
        Wm = self._Wm
        Pp, Vv, Qq, Bp, Ba, Bg = X
        q_mean, e = _quaternion_mean(Qq, Wm)
        mean = (Wm @ Pp, Wm @ Vv, q_mean, float(Wm @ Bp), Wm @ Ba, Wm @ Bg)
        dev = np.empty((Pp.shape[0], ERROR_STATE_DIM))
        dev[:, _P] = Pp - mean[0]
        dev[:, _V] = Vv - mean[1]
        dev[:, _TH] = e
        dev[:, _BP] = Bp - mean[3]
        dev[:, _BA] = Ba - mean[4]
        dev[:, _BG] = Bg - mean[5]
        return mean, dev

    # ---- predict -----------------------------------------------------------------------

    @abstractmethod
    def _propagate(self, X, dt: float, imu):
        """Sigma points ``X`` propagated over ``dt`` [s] by the filter's process model."""

    @abstractmethod
    def _process_noise_diag(self, dt: float) -> list:
        """Diagonal of the error-state process noise over ``dt`` [s]."""

    def _process_noise(self, dt: float) -> np.ndarray:
        """Additive error-state process noise over dt [s] (diagonal, cached per dt)."""
        cached = getattr(self, "_Q_cache", None)
        if cached is not None and cached[0] == dt:
            return cached[1]
        Q = np.diag(self._process_noise_diag(dt))
        self._Q_cache = (dt, Q)
        return Q

    def _unscented_predict(self, dt: float, imu) -> bool:
        snap = self._snapshot()
        try:
            X = self._boxplus(self._sigma_offsets())
            mean, dev = self._manifold_mean(self._propagate(X, dt, imu))
            P = dev.T @ (self._Wc[:, None] * dev) + self._process_noise(dt)
            # Yaw drift of the frame: white rate about R's z axis, i.e. about R(q)^T e_z in B.
            r = quat_to_rotmat(mean[2])[2]
            P[_TH, _TH] += (self.config.attitude_yaw_drift_walk**2 * dt) * np.outer(r, r)
            self._set_state(*mean)
            self._set_covariance(P)
            if not _finite(self.x, self.P):
                raise FloatingPointError("non-finite prediction")
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False
        return True

    # ---- updates ------------------------------------------------------------------------

    def _inject(self, dx: np.ndarray, P: np.ndarray):
        """``x <- x [+] dx`` and the covariance reset of the attitude error."""
        self.p_RB = self.p_RB + dx[_P]
        self.v_RB = self.v_RB + dx[_V]
        self.q_RB = quat_normalize(quat_multiply(self.q_RB, quat_from_rotvec(dx[_TH])))
        self.b_p = float(self.b_p + dx[_BP])
        self.b_a = self.b_a + dx[_BA]
        self.b_g = self.b_g + dx[_BG]
        # Re-centring the attitude error on the corrected mean: dtheta+ = (I - [dtheta/2]x) dtheta.
        G = np.eye(ERROR_STATE_DIM)
        G[_TH, _TH] -= 0.5 * skew(dx[_TH])
        self._set_covariance(G @ P @ G.T)

    def _linear_update(self, H: np.ndarray, y: np.ndarray, R: np.ndarray, gate: float = math.inf):
        """Kalman update for a measurement linear in the error state (the unscented
        transform is exact there, so no sigma points are needed).  Joseph form.
        Returns ``(applied, nis)``."""
        snap = self._snapshot()
        try:
            P = self._P
            PHt = P @ H.T
            S = H @ PHt + R
            S = 0.5 * (S + S.T)
            S_inv = np.linalg.inv(S)
            nis = float(y @ S_inv @ y)
            if not nis <= gate:
                return False, nis
            K = PHt @ S_inv
            IKH = np.eye(ERROR_STATE_DIM) - K @ H
            P_new = IKH @ P @ IKH.T + K @ R @ K.T
            self._inject(K @ y, P_new)
            if not _finite(self.x, self.P):
                raise FloatingPointError("non-finite update")
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False, math.nan
        return True, nis

    def _unscented_update(self, h, z, R: np.ndarray, quaternion: bool = False) -> bool:
        """Unscented update for a nonlinear measurement ``z = h(x) + noise``.

        ``h`` maps the batched sigma points to (M, m) predicted measurements.  With
        ``quaternion=True`` the measurement is a unit quaternion: its mean is taken on the
        manifold and residuals are body-frame rotation vectors (R is then 3x3).
        """
        snap = self._snapshot()
        try:
            dX = self._sigma_offsets()
            Z = h(self._boxplus(dX))
            if quaternion:
                z_mean, dZ = _quaternion_mean(Z, self._Wm)
                y = _quat_log(_quat_mul(quat_conjugate(z_mean), np.asarray(z))[None, :])[0]
            else:
                z_mean = self._Wm @ Z
                dZ = Z - z_mean
                y = np.asarray(z, dtype=float) - z_mean
            WdZ = self._Wc[:, None] * dZ
            S = dZ.T @ WdZ + R
            S = 0.5 * (S + S.T)
            Pxz = dX.T @ WdZ
            K = np.linalg.solve(S, Pxz.T).T
            P_new = self.P - K @ S @ K.T
            self._inject(K @ y, P_new)
            if not _finite(self.x, self.P):
                raise FloatingPointError("non-finite update")
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False
        return True

    def _attitude_noise(self, q_RB: np.ndarray) -> np.ndarray:
        """Attitude measurement covariance in the body-frame error coordinates [rad^2]."""
        c = self.config
        R_RB = quat_to_rotmat(q_RB)
        S_R = np.diag([c.attitude_tilt_noise**2, c.attitude_tilt_noise**2, c.attitude_yaw_noise**2])
        return R_RB.T @ S_R @ R_RB

    def update_attitude(self, q_RB) -> bool:
        """Fuse the flight controller's attitude ``q_RB`` (observation ``attitude``).

        Measurement model ``z = q_RB`` (direct observable, paper Methodology); residual
        ``log(q_hat^-1 z)`` in body coordinates; noise from the attitude data sheet.
        The first finite reading initialises the attitude.  Returns whether it was fused.
        """
        q = np.asarray(q_RB, dtype=float).reshape(-1)
        if q.shape != (4,) or not _finite(q) or np.linalg.norm(q) < 0.5:
            return False
        q = quat_normalize(q)
        R = self._attitude_noise(q)
        if not self._attitude_initialised:
            self.q_RB = q
            P = self._P.copy()
            P[_TH, :] = 0.0
            P[:, _TH] = 0.0
            P[_TH, _TH] = R
            self._set_covariance(P)
            self._attitude_initialised = True
            return True
        # With the right-perturbation error, log(q_hat^-1 (q_hat exp(dtheta))) = dtheta: the
        # measurement is exactly linear in the error state (H selects dtheta), so the
        # unscented transform reduces to this Kalman update (see the tests).
        H = np.zeros((3, ERROR_STATE_DIM))
        H[:, _TH] = np.eye(3)
        y = _quat_log(_quat_mul(quat_conjugate(self.q_RB), q)[None, :])[0]
        ok, _ = self._linear_update(H, y, R)
        return ok

    def _hold_imu(self, *readings) -> tuple[tuple | None, bool]:
        """Finite readings pass; a dropout holds the last finite ones for up to
        ``imu_hold_steps`` steps, then (or when there are none) returns None and the
        caller propagates with neutral readings.  Returns ``(readings, fresh)``."""
        arrs = tuple(np.asarray(r, dtype=float).reshape(-1) for r in readings)
        if all(a.shape == (3,) for a in arrs) and _finite(*arrs):
            self._last_imu = arrs
            self._imu_held = 0
            return arrs, True
        self._imu_held = getattr(self, "_imu_held", 0) + 1
        if self._last_imu is not None and self._imu_held <= self.config.imu_hold_steps:
            return self._last_imu, False
        return None, False

    def confidence(self) -> float:
        """``tr(P_pp)``: trace of the 3x3 position block of P [m^2] (see the subclasses)."""
        return float(np.trace(self.P[_P, _P]))


# ---------------------------------------------------------------------------------------
# Loitering
# ---------------------------------------------------------------------------------------


class LoiterUKF(_ManifoldUKF):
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

    def reset(self, q_RB, altitude: float, v_B=None, carry_from: _ManifoldUKF | None = None) -> None:
        """Anchor R_t here: ``p_RB = (0, 0, altitude)``, ``v_RB = R(q) v_B``.

        :param q_RB: attitude observation (4,), scalar first.
        :param altitude: barometric altitude [m].
        :param v_B: visual-odometry velocity in B [m/s], or None (then v = 0, wide prior).
        :param carry_from: another filter whose attitude, biases and their covariance are
            kept (the switch back from tracking); otherwise biases start at zero.
        """
        c = self.config
        q = np.asarray(q_RB, dtype=float).reshape(-1)
        q_ok = q.shape == (4,) and _finite(q) and np.linalg.norm(q) > 0.5
        q = quat_normalize(q) if q_ok else np.array([1.0, 0.0, 0.0, 0.0])
        alt = float(altitude) if _finite(altitude) else 0.0
        v_B_arr = None if v_B is None else np.asarray(v_B, dtype=float).reshape(-1)
        v_ok = v_B_arr is not None and v_B_arr.shape == (3,) and _finite(v_B_arr)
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

    def _propagate(self, X, dt, imu):
        a_B, omega_B = imu
        Pp, Vv, Qq, Bp, Ba, Bg = X
        Q_next = _quat_mul(Qq, _quat_exp((omega_B - Bg) * dt))
        # The reading of step k is the mean specific force over [k-1, k] expressed in the
        # body at k (hunt_env's IMU), so it is rotated with the propagated attitude.
        a_R = _quat_rotate(Q_next, a_B - Ba) - self.config.gravity * _E_Z
        return (Pp + Vv * dt, Vv + a_R * dt, Q_next, Bp, Ba, Bg)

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
            a_hold = quat_to_rotmat(self.q_RB).T @ (self.config.gravity * _E_Z) + self.b_a
            imu = (a_hold, self.b_g.copy())
        ok = self._unscented_predict(float(dt), imu)
        if ok:
            self._gyro = np.array(imu[1], dtype=float)
        return ok and fresh

    def update_altitude(self, altitude) -> bool:
        """Fuse the barometric altitude [m]: ``z = p_z + b_p``."""
        z = np.asarray(altitude, dtype=float).reshape(-1)
        if z.shape != (1,) or not _finite(z):
            return False
        H = np.zeros((1, ERROR_STATE_DIM))
        H[0, 2] = 1.0
        H[0, _BP] = 1.0
        y = z - (self.p_RB[2] + self.b_p)
        ok, _ = self._linear_update(H, y, np.array([[self.config.baro_noise**2]]))
        return ok

    def velocity_noise(self, v_B, median_depth: float | None = None) -> float:
        """Per-axis visual-odometry sigma [m/s]: ``base + per_speed |v| + per_depth d``."""
        c = self.config
        d = c.vo_default_depth if median_depth is None or not _finite(median_depth) else float(median_depth)
        return c.vo_base + c.vo_per_speed * float(np.linalg.norm(v_B)) + c.vo_per_depth * max(d, 0.0)

    def update_velocity(self, v_B, valid=1.0, median_depth: float | None = None) -> bool:
        """Fuse the visual-odometry velocity in B [m/s]: ``z = R(q)^T v``.

        :param v_B: observation ``velocity`` (3,).
        :param valid: observation ``velocity_valid``; skipped when 0 (or non-finite).
        :param median_depth: median scene depth [m] for the noise model, if known.
        """
        z = np.asarray(v_B, dtype=float).reshape(-1)
        val = np.asarray(valid, dtype=float).reshape(-1)
        if z.shape != (3,) or not _finite(z) or val.size < 1 or not _finite(val) or val[0] < 0.5:
            return False
        # Noise at the *estimated* speed: at the measured one, slow readings would weigh
        # more and bias the estimate low (the same effect as for the detection depth).
        sigma = self.velocity_noise(self.v_RB, median_depth)
        R = sigma**2 * np.eye(3)

        def h(X):
            q = X[2]
            return _quat_rotate(np.concatenate([q[:, :1], -q[:, 1:]], axis=1), X[1])  # R(q)^T v

        return self._unscented_update(h, z, R)

    def step(self, observation: dict, dt: float) -> dict[str, bool]:
        """One control cycle from an observation Dict: predict, then every fresh update.

        :returns: which parts were applied (``predict``, ``attitude``, ``altitude``,
            ``velocity``).
        """
        depth = observation.get("depth")
        median_depth = None
        if depth is not None:
            d = np.asarray(depth, dtype=float)
            d = d[np.isfinite(d) & (d > 0)]
            median_depth = float(np.median(d)) if d.size else None
        return {
            "predict": self.predict(observation.get("accel"), observation.get("gyro"), dt),
            "attitude": self.update_attitude(observation.get("attitude")),
            "altitude": self.update_altitude(observation.get("altitude")),
            "velocity": self.update_velocity(
                observation.get("velocity"), observation.get("velocity_valid", 0.0), median_depth
            ),
        }

    def confidence(self) -> float:
        """``tr(P_pp)`` [m^2] of the loiter filter (grows with horizontal drift; the mode
        switch reads the tracking filter's, not this one)."""
        return super().confidence()


# ---------------------------------------------------------------------------------------
# Tracking
# ---------------------------------------------------------------------------------------


class TrackingUKF(_ManifoldUKF):
    """UKF of the tracking mode (paper: Tracking Mode, State Estimation).

    Same state as :class:`LoiterUKF`, but ``p_RB``/``v_RB`` are the position and velocity
    of the body *relative to the target*: R_t has its origin at the target, is gravity
    aligned, and shares its axes (hence yaw) with the loiter frame.

    Process model (gyroscope only, ``z_process = [omega_B]``; no assumption on the target's
    motion, so the accelerometer is not used):

        p <- p + v dt
        v <- v + w,  w ~ N(0, diag(s_xy^2, s_xy^2, s_z^2) dt)   (target and vehicle accel.)
        q <- q * exp((omega_B - b_g) dt)
        b_p, b_a, b_g: random walks (b_a and b_p are carried, not observed, in tracking)

    Measurements:

        detection   z = p_RB = -R(q_RB) (R_BC p_C + p_BC),
                    p_C = d [(u - cx)/fx, (v - cy)/fy, 1]     (update_detection)
        attitude    z = q_RB                                   (update_attitude)

    Transport of the re-anchored frame: R_t is rebuilt on the target every cycle.  Its axes
    are the flight controller's (gravity and take-off yaw), so the change of frame between
    cycles is a pure translation by the target's displacement ``dp_target``: ``p' = p -
    dp_target``, ``v' = v`` up to the target's velocity change, with Jacobian identity, so
    the covariance carries over unchanged.  The unknown ``dp_target = v_target dt`` is
    exactly what the relative-velocity state absorbs (``p += v dt`` with v relative to the
    target) and its unknown change is the random walk on v.  A known shift or yaw of the
    frame is applied consistently with :meth:`reanchor`.

    ``confidence()`` is the paper's switching signal ``tr(P_t)`` over the target-relative
    state; it is ``inf`` until a target has been acquired.
    """

    def __init__(self, camera: CameraParams | None = None, config: UKFConfig | None = None):
        """
        :param camera: the depth (or detector) camera; detections are interpreted on the
            same camera at the detector resolution ``DETECTOR_IMAGE_SIZE`` (320x240).
        :param config: filter configuration.
        """
        super().__init__(config)
        cam = camera if camera is not None else CameraParams()
        self.camera = cam.scaled(*DETECTOR_IMAGE_SIZE)
        self._R_BC = self.camera.R_BC
        self._p_BC = np.asarray(self.camera.p_BC, dtype=float)
        c = self.config
        self.P = np.diag(
            [c.max_position_var] * 3
            + [c.track_sigma_v0**2] * 3
            + [c.sigma_theta0**2] * 3
            + [c.sigma_bp0**2]
            + [c.sigma_ba0**2] * 3
            + [c.sigma_bg0**2] * 3
        )
        self.has_target = False
        self._last_detection = None
        self._gate_rejections = 0

    def reset(self, q_RB, p_RB, v_RB=None, carry_from: _ManifoldUKF | None = None, p_cov=None) -> None:
        """Acquire a target: body position ``p_RB`` [m] relative to it, in R.

        :param q_RB: attitude observation (4,), or None to keep the current attitude.
        :param p_RB: body position relative to the target in R [m] (e.g. from
            :meth:`detection_to_p_RB`).
        :param v_RB: prior relative velocity [m/s] (e.g. the loiter estimate for a static
            target), or None (zero); its sigma is ``track_sigma_v0``.
        :param carry_from: another filter whose attitude, biases and their covariance are
            kept (the switch from loitering).
        :param p_cov: covariance of ``p_RB`` [m^2] (3, 3); ``track_sigma_p0^2 I`` is added.
        """
        if carry_from is not None:
            self._carry_attitude_and_biases(carry_from)
        if q_RB is not None:
            q = np.asarray(q_RB, dtype=float).reshape(-1)
            if q.shape == (4,) and _finite(q) and np.linalg.norm(q) > 0.5:
                self.q_RB = quat_normalize(q)
                self._attitude_initialised = True
        p = np.asarray(p_RB, dtype=float).reshape(3)
        cov = np.zeros((3, 3)) if p_cov is None else np.asarray(p_cov, dtype=float).reshape(3, 3)
        if not (_finite(p, cov)):
            raise ValueError(f"TrackingUKF.reset needs a finite p_RB and p_cov, got {p_RB!r}, {p_cov!r}")
        self._acquire(p, cov, v_RB)
        self._last_detection = None

    def _acquire(self, p_RB, R_meas, v_RB=None):
        c = self.config
        v = np.zeros(3) if v_RB is None else np.asarray(v_RB, dtype=float).reshape(3)
        if not _finite(v):
            v = np.zeros(3)
        self.p_RB = p_RB.copy()
        self.v_RB = v
        P = self._P.copy()
        P[0:6, :] = 0.0
        P[:, 0:6] = 0.0
        P[_P, _P] = R_meas + c.track_sigma_p0**2 * np.eye(3)
        P[_V, _V] = c.track_sigma_v0**2 * np.eye(3)
        self._set_covariance(P)
        self.has_target = True
        self._gate_rejections = 0

    def drop_target(self) -> None:
        """Forget the target (``confidence()`` becomes inf until the next detection)."""
        self.has_target = False
        self._gate_rejections = 0
        self._last_detection = None

    def reanchor(self, p_RoldRnew=(0.0, 0.0, 0.0), dpsi: float = 0.0) -> None:
        """Move R_t by a known offset and yaw, transporting state and covariance.

        The new frame's origin is ``p_RoldRnew`` [m] (expressed in the old frame) and its
        axes are the old ones yawed by ``dpsi`` [rad] about z.  With ``R_z = rotz(dpsi)``:
        ``p' = R_z^T (p - o)``, ``v' = R_z^T v``, ``q' = q_z(-dpsi) * q``; the body-frame
        attitude error and the biases are unchanged, so ``P' = J P J^T`` with J =
        blockdiag(R_z^T, R_z^T, I, I).
        """
        o = np.asarray(p_RoldRnew, dtype=float).reshape(3)
        if not (_finite(o) and math.isfinite(dpsi)):
            return
        Rz = rotz(dpsi)
        self.p_RB = Rz.T @ (self.p_RB - o)
        self.v_RB = Rz.T @ self.v_RB
        self.q_RB = quat_normalize(quat_multiply(quat_from_yaw(-dpsi), self.q_RB))
        J = np.eye(ERROR_STATE_DIM)
        J[_P, _P] = Rz.T
        J[_V, _V] = Rz.T
        self._set_covariance(J @ self._P @ J.T)

    def _propagate(self, X, dt, imu):
        (omega_B,) = imu
        Pp, Vv, Qq, Bp, Ba, Bg = X
        return (Pp + Vv * dt, Vv, _quat_mul(Qq, _quat_exp((omega_B - Bg) * dt)), Bp, Ba, Bg)

    def _process_noise_diag(self, dt):
        c = self.config
        k = c.process_noise_inflation**2
        w = np.array([c.track_accel_walk_xy, c.track_accel_walk_xy, c.track_accel_walk_z]) ** 2
        return (
            list(w * dt**3 / 3.0 + 1e-12)
            + list(w * dt + 1e-12)
            + [k * (c.gyro_noise * dt) ** 2] * 3
            + [c.baro_bias_walk**2 * dt + 1e-14]
            + [c.accel_bias_walk**2 * dt + 1e-14] * 3
            + [c.gyro_bias_walk**2 * dt + 1e-16] * 3
        )

    def predict(self, gyro, dt: float) -> bool:
        """Propagate with the gyroscope ``omega_B`` [rad/s] over dt [s] (in (0, 1]).

        :returns: True with a fresh reading; False on a dropout (the last reading held
            for ``imu_hold_steps`` steps, then ``omega = b_g``) or a rejected dt.
        """
        if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and 0.0 < dt <= 1.0):
            return False
        imu, fresh = self._hold_imu(gyro)
        if imu is None:
            imu = (self.b_g.copy(),)
        ok = self._unscented_predict(float(dt), imu)
        if ok:
            self._gyro = np.array(imu[0], dtype=float)
        return ok and fresh

    def detection_to_p_RB(self, detection, q_RB=None, noise_at_prediction: bool = False):
        """Target-relative body position from a detection, and its covariance.

        ``p_C = d [(u - cx)/fx, (v - cy)/fy, 1]`` on the 320x240 detector camera,
        ``p_B = R_BC p_C + p_BC`` (lever arm), ``p_RB = -R(q_RB) p_B``.

        The covariance pushes the box-centre noise (``box_noise`` px) and the depth noise
        (``k d^2``) through the deprojection, rotates it into R and adds the attitude noise
        (``|p| sigma_tilt``).  It is strongly elongated along the line of sight (9 m vs
        0.3 m at 30 m), so its shape must not depend on this measurement's own noise:
        with ``noise_at_prediction`` (used for fusion) it is evaluated at the *predicted*
        target position and attitude of the filter.  Evaluating it at the measured ray and
        depth correlates the weights with the errors and biases the fused range short (by
        about 15 % at 30 m in the tests' simulation).

        :param detection: observation ``detection`` [valid, confidence, u, v, w, h, depth].
        :param q_RB: attitude used for the rotation into R (the observation's, or None for
            the filter's estimate).
        :param noise_at_prediction: evaluate the covariance at the filter's prediction
            (needs a target); otherwise at the measurement.
        :returns: ``(p_RB (3,), cov (3, 3))`` in [m], [m^2], or None when unusable.
        """
        det = np.asarray(detection, dtype=float).reshape(-1)
        if det.shape != (7,) or not _finite(det) or det[0] < 0.5:
            return None
        conf, u, v, depth = det[1], det[2], det[3], det[6]
        if not depth > 0.0 or conf < self.config.min_detection_confidence:
            return None
        q = None
        if q_RB is not None:
            qa = np.asarray(q_RB, dtype=float).reshape(-1)
            if qa.shape == (4,) and _finite(qa) and np.linalg.norm(qa) > 0.5:
                q = quat_normalize(qa)
        if q is None:
            q = self.q_RB
        cam, c = self.camera, self.config
        xn, yn = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
        p_C = depth * np.array([xn, yn, 1.0])
        R_RB = quat_to_rotmat(q)
        p_B = self._R_BC @ p_C + self._p_BC
        p_RB = -R_RB @ p_B
        # Where the noise model is evaluated: the prediction (fusion) or the measurement.
        p_CT = self.predicted_target_in_camera() if noise_at_prediction else None
        if p_CT is not None:
            R_RB_n = quat_to_rotmat(self.q_RB)
            d_n, xn_n, yn_n = p_CT[2], p_CT[0] / p_CT[2], p_CT[1] / p_CT[2]
            r2 = float(self.p_RB @ self.p_RB)
        else:
            R_RB_n, d_n, xn_n, yn_n = R_RB, depth, xn, yn
            r2 = float(p_B @ p_B)
        J = np.array([[d_n / cam.fx, 0.0, xn_n], [0.0, d_n / cam.fy, yn_n], [0.0, 0.0, 1.0]])
        S_in = np.diag([c.box_noise**2, c.box_noise**2, (c.detection_depth_noise * d_n**2) ** 2 + 1e-6])
        R_RC = R_RB_n @ self._R_BC
        cov = R_RC @ (J @ S_in @ J.T) @ R_RC.T + (c.attitude_tilt_noise**2 * r2 + 1e-6) * np.eye(3)
        return p_RB, 0.5 * (cov + cov.T)

    def update_relative_velocity(self, v_RB, sigma: float) -> bool:
        """Fuse a pseudo-measurement of the relative velocity ``v_RB`` [m/s] (sigma [m/s]).

        The HUNT expert supplies ``v_body - v_target`` from the loiter filter's velocity
        (accelerometer and visual odometry) and a slow estimate of the target's velocity;
        without it, velocity is learnt only from successive detections and lags the
        vehicle's own accelerations, and dead reckoning through a detection gap drifts.
        """
        z = np.asarray(v_RB, dtype=float).reshape(-1)
        if z.shape != (3,) or not _finite(z) or not self.has_target or not sigma > 0:
            return False
        H = np.zeros((3, ERROR_STATE_DIM))
        H[:, _V] = np.eye(3)
        ok, _ = self._linear_update(H, z - self.v_RB, np.eye(3) * sigma**2)
        return ok

    def predicted_target_in_camera(self) -> np.ndarray | None:
        """Target position in the detector camera predicted by the state [m]:
        ``p_CT = R_BC^T (R(q)^T (-p_RB) - p_BC)``; None without a target or when the
        predicted target is not in front of the camera."""
        if not self.has_target:
            return None
        p_BT = quat_to_rotmat(self.q_RB).T @ (-self.p_RB)
        p_CT = self._R_BC.T @ (p_BT - self._p_BC)
        return p_CT if p_CT[2] > 0.1 else None

    def update_detection(self, detection, q_RB=None, v_RB_prior=None) -> bool:
        """Fuse a detection as the target-relative position ``z = p_RB`` (linear, H = [I 0]).

        The first usable detection (or one after ``max_gate_rejections`` gated detections
        in a row: the target was lost or jumped) acquires the target instead.  A long
        blind spell needs no special case: P grows, the gate widens and the gain tends to
        one, so the next detection pulls the estimate onto itself.  A detection identical
        to the last fused one is a held frame (hunt_env repeats the last detector output
        between frames), not a new measurement, and is skipped.  Innovations beyond the
        chi-square gate are rejected.

        :param detection: observation ``detection`` (7,).
        :param q_RB: observation ``attitude`` for the rotation into R (None: estimate).
        :param v_RB_prior: relative velocity prior used at acquisition [m/s].
        :returns: whether the detection changed the estimate.
        """
        lost = not self.has_target or self._gate_rejections >= self.config.max_gate_rejections
        meas = self.detection_to_p_RB(detection, q_RB, noise_at_prediction=not lost)
        if meas is None:
            return False
        det = np.asarray(detection, dtype=float).reshape(-1)
        if self._last_detection is not None and np.array_equal(det, self._last_detection):
            return False
        z, R = meas
        if lost:
            self._acquire(z, R, v_RB_prior)
            self._last_detection = det.copy()
            return True
        H = np.zeros((3, ERROR_STATE_DIM))
        H[:, _P] = np.eye(3)
        ok, nis = self._linear_update(H, z - self.p_RB, R, gate=self.config.gate_chi2)
        if ok:
            self._gate_rejections = 0
            self._last_detection = det.copy()
        elif math.isfinite(nis):
            self._gate_rejections += 1
        return ok

    def step(self, observation: dict, dt: float, v_RB_prior=None) -> dict[str, bool]:
        """One control cycle: gyro predict, attitude update, detection update.

        :param v_RB_prior: relative-velocity prior for an acquisition this cycle [m/s]
            (e.g. the loiter filter's ``v_RB``, exact for a static target).
        :returns: which parts were applied (``predict``, ``attitude``, ``detection``).
        """
        q_obs = observation.get("attitude")
        return {
            "predict": self.predict(observation.get("gyro"), dt),
            "attitude": self.update_attitude(q_obs),
            "detection": self.update_detection(observation.get("detection"), q_obs, v_RB_prior),
        }

    def confidence(self) -> float:
        """The paper's ``tr(P_t)`` [m^2]: trace of the 3x3 target-relative *position* block.

        Position only, because (a) it is the quantity the detections inform and the
        tracking references and CBFs are built from, (b) the other blocks mix units
        (m^2/s^2, rad^2) and (c) the bias blocks are not informed by detections, so they
        would add a near-constant offset.  It falls while detections arrive (about 0.16 m^2
        steady state at 10 m, see the module tests) and grows roughly as ``s^2 t^3`` once they
        stop (values per range in ``controllers.hunt.switching``).  ``inf`` before a target is acquired.
        """
        if not self.has_target:
            return math.inf
        return super().confidence()

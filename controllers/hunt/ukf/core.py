"""The manifold UKF shared by both HUNT filters: sigma points on ``x [+] dx``, the
weighted mean on the manifold, predict and update machinery, covariance hygiene.

Conventions, frames and the state: :mod:`controllers.hunt.ukf`.  The batched quaternion
maps here follow :mod:`hunt_env.frames` (scalar first, Hamilton product) on (M, 4) arrays.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from controllers.hunt.ukf.config import DBA, DBG, DBP, DP, DTH, DV, ERROR_STATE_DIM, UKFConfig
from hunt_env.frames import (
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_rotmat,
    skew,
)

__all__ = [
    "ManifoldUKF",
    "E_Z",
    "all_finite",
    "batch_quat_multiply",
    "batch_quat_exp",
    "batch_quat_log",
    "batch_quat_rotate",
    "quaternion_mean",
]

E_Z = np.array([0.0, 0.0, 1.0])


def batch_quat_multiply(q_AB: np.ndarray, q_BC: np.ndarray) -> np.ndarray:
    """Hamilton product of (M, 4) or (4,) arrays (broadcast), returns (M, 4)
    (:func:`hunt_env.frames.quat_multiply` on the transposes)."""
    return quat_multiply(np.asarray(q_AB).T, np.asarray(q_BC).T).T


def batch_quat_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vectors (M, 3) [rad] -> unit quaternions (M, 4): the batched form of
    :func:`hunt_env.frames.quat_from_rotvec` (its own small-angle series; the two agree
    to 1e-15, not bit for bit)."""
    angle = np.linalg.norm(phi, axis=-1)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    s = np.where(small, 0.5 - angle * angle / 48.0, np.sin(0.5 * angle) / safe)
    return np.concatenate([np.cos(0.5 * angle)[..., None], s[..., None] * phi], axis=-1)


def batch_quat_log(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (M, 4) -> rotation vectors (M, 3) [rad], shortest rotation."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., 0]
    u = q[..., 1:]
    n = np.linalg.norm(u, axis=-1)
    small = n < 1e-8
    scale = np.where(small, 2.0 / np.maximum(w, 1e-12), 2.0 * np.arctan2(n, w) / np.where(small, 1.0, n))
    return scale[..., None] * u


def quaternion_mean(Q: np.ndarray, W: np.ndarray, iterations: int = 5, tol: float = 1e-4):
    """Weighted mean of unit quaternions (M, 4) on the manifold (iterated mean of
    body-frame rotation-vector deviations, started at ``Q[0]``).

    Once the mean step is below ``tol`` [rad] the last step is applied to the deviations
    to first order (``e_i - e_mean``, error O(tol |e|)) instead of another iteration.

    :returns: ``(q_mean (4,), deviations log(q_mean^-1 Q_i) (M, 3))``.
    """
    q_mean = Q[0]
    for _ in range(iterations):
        e = batch_quat_log(batch_quat_multiply(quat_conjugate(q_mean), Q))
        e_mean = W @ e
        q_mean = quat_multiply(q_mean, quat_from_rotvec(e_mean))
        q_mean = q_mean / math.sqrt(float(q_mean @ q_mean))
        if float(e_mean @ e_mean) < tol * tol:
            return q_mean, e - e_mean
    return q_mean, batch_quat_log(batch_quat_multiply(quat_conjugate(q_mean), Q))


def batch_quat_rotate(q_AB: np.ndarray, v_B: np.ndarray) -> np.ndarray:
    """``v_A = R(q_AB) v_B`` for (M, 4) quaternions and (M, 3) vectors: returns (M, 3),
    C-ordered (:func:`hunt_env.frames.quat_rotate` on the transposes; the layout matters,
    the weighted means of the sigma points are BLAS products whose summation order
    follows it)."""
    return np.ascontiguousarray(quat_rotate(q_AB.T, v_B.T).T)


def all_finite(*arrays) -> bool:
    """Whether every entry of every array is finite."""
    return all(bool(np.isfinite(np.asarray(a, dtype=float)).all()) for a in arrays)


class ManifoldUKF(ABC):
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
        self._L = None  # Cholesky factor of DP, cached by _set_covariance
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

    def _carry_attitude_and_biases(self, other: ManifoldUKF):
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
            self.p_RB + dX[:, DP],
            self.v_RB + dX[:, DV],
            batch_quat_multiply(self.q_RB, batch_quat_exp(dX[:, DTH])),
            self.b_p + dX[:, DBP],
            self.b_a + dX[:, DBA],
            self.b_g + dX[:, DBG],
        )

    def _manifold_mean(self, X):
        """Weighted mean of batched sigma points and their error-state deviations."""
        Wm = self._Wm
        Pp, Vv, Qq, Bp, Ba, Bg = X
        q_mean, e = quaternion_mean(Qq, Wm)
        mean = (Wm @ Pp, Wm @ Vv, q_mean, float(Wm @ Bp), Wm @ Ba, Wm @ Bg)
        dev = np.empty((Pp.shape[0], ERROR_STATE_DIM))
        dev[:, DP] = Pp - mean[0]
        dev[:, DV] = Vv - mean[1]
        dev[:, DTH] = e
        dev[:, DBP] = Bp - mean[3]
        dev[:, DBA] = Ba - mean[4]
        dev[:, DBG] = Bg - mean[5]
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
            P[DTH, DTH] += (self.config.attitude_yaw_drift_walk**2 * dt) * np.outer(r, r)
            self._set_state(*mean)
            self._set_covariance(P)
            if not all_finite(self.x, self.P):
                raise FloatingPointError("non-finite prediction")
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False
        return True

    # ---- updates ------------------------------------------------------------------------

    def _inject(self, dx: np.ndarray, P: np.ndarray):
        """``x <- x [+] dx`` and the covariance reset of the attitude error."""
        self.p_RB = self.p_RB + dx[DP]
        self.v_RB = self.v_RB + dx[DV]
        self.q_RB = quat_normalize(quat_multiply(self.q_RB, quat_from_rotvec(dx[DTH])))
        self.b_p = float(self.b_p + dx[DBP])
        self.b_a = self.b_a + dx[DBA]
        self.b_g = self.b_g + dx[DBG]
        # Re-centring the attitude error on the corrected mean: dtheta+ = (I - [dtheta/2]x) dtheta.
        G = np.eye(ERROR_STATE_DIM)
        G[DTH, DTH] -= 0.5 * skew(dx[DTH])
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
            if not all_finite(self.x, self.P):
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
                z_mean, dZ = quaternion_mean(Z, self._Wm)
                y = batch_quat_log(batch_quat_multiply(quat_conjugate(z_mean), np.asarray(z))[None, :])[0]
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
            if not all_finite(self.x, self.P):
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
        if q.shape != (4,) or not all_finite(q) or np.linalg.norm(q) < 0.5:
            return False
        q = quat_normalize(q)
        R = self._attitude_noise(q)
        if not self._attitude_initialised:
            self.q_RB = q
            P = self._P.copy()
            P[DTH, :] = 0.0
            P[:, DTH] = 0.0
            P[DTH, DTH] = R
            self._set_covariance(P)
            self._attitude_initialised = True
            return True
        # With the right-perturbation error, log(q_hat^-1 (q_hat exp(dtheta))) = dtheta: the
        # measurement is exactly linear in the error state (H selects dtheta), so the
        # unscented transform reduces to this Kalman update (see the tests).
        H = np.zeros((3, ERROR_STATE_DIM))
        H[:, DTH] = np.eye(3)
        y = batch_quat_log(batch_quat_multiply(quat_conjugate(self.q_RB), q)[None, :])[0]
        ok, _ = self._linear_update(H, y, R)
        return ok

    def _hold_imu(self, *readings) -> tuple[tuple | None, bool]:
        """Finite readings pass; a dropout holds the last finite ones for up to
        ``imu_hold_steps`` steps, then (or when there are none) returns None and the
        caller propagates with neutral readings.  Returns ``(readings, fresh)``."""
        arrs = tuple(np.asarray(r, dtype=float).reshape(-1) for r in readings)
        if all(a.shape == (3,) for a in arrs) and all_finite(*arrs):
            self._last_imu = arrs
            self._imu_held = 0
            return arrs, True
        self._imu_held = getattr(self, "_imu_held", 0) + 1
        if self._last_imu is not None and self._imu_held <= self.config.imu_hold_steps:
            return self._last_imu, False
        return None, False

    def confidence(self) -> float:
        """``tr(P_pp)``: trace of the 3x3 position block of P [m^2] (see the subclasses)."""
        return float(np.trace(self.P[DP, DP]))

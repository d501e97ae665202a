"""The manifold UKF shared by both HUNT filters: sigma points on ``x [+] dx``, the
weighted mean on the manifold, predict and update machinery, covariance hygiene.

Conventions, frames and the state: :mod:`controllers.hunt.ukf`.  The batched quaternion
maps here follow :mod:`hunt_env.frames` (scalar first, Hamilton product) on (M, 4) arrays.

Cost: a filter step works on 33 sigma points of 16 numbers, so its time is the number of
numpy calls, not arithmetic.  The batched maps are therefore a handful of calls each, the
sigma points of the attitude are kept relative to the nominal attitude (the parts of the
process model that are linear need no sigma-point propagation), and single quaternions
are handled with ``math`` on floats.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from controllers.hunt.ukf.config import DBA, DBG, DBP, DP, DTH, DV, ERROR_STATE_DIM, UKFConfig
from hunt_env.frames import quat_conjugate, quat_multiply, quat_normalize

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

# The Hamilton product as a bilinear map, taken from hunt_env.frames on the basis so the
# convention has one source: (q r)_a = sum_bc _HAMILTON[b, c, a] q_b r_c.
_HAMILTON = np.array([[quat_multiply(np.eye(4)[b], np.eye(4)[c]) for c in range(4)] for b in range(4)])
_HAMILTON_BC = _HAMILTON.reshape(16, 4)  # rows b * 4 + c: (q outer r).ravel() @ it = q r
_HAMILTON_LEFT = _HAMILTON.reshape(4, 16)  # q @ it, as (4, 4): the matrix of r -> q r
_HAMILTON_RIGHT = np.ascontiguousarray(_HAMILTON.transpose(0, 2, 1)).reshape(16, 4)  # it @ r: q -> q r
# Cyclic shifts of a vector part: v[..., _CYCLIC][..., 1:4] = (v_y, v_z, v_x), [2:5] = (v_z, v_x, v_y).
_CYCLIC_V = np.array([0, 1, 2, 0, 1])
_CYCLIC_Q = _CYCLIC_V + 1
# Below this norm a rotation vector or a quaternion's vector part divides by it instead
# (the quotient is then multiplied by a vector at least as small: the error is < 1e-300).
_TINY = 1e-300


def batch_quat_multiply(q_AB: np.ndarray, q_BC: np.ndarray) -> np.ndarray:
    """Hamilton product of (M, 4) or (4,) arrays (broadcast), returns (M, 4)
    (:func:`hunt_env.frames.quat_multiply` row by row, to rounding)."""
    a = np.asarray(q_AB, dtype=float)
    b = np.asarray(q_BC, dtype=float)
    if a.ndim == 1:
        return b @ (a @ _HAMILTON_LEFT).reshape(4, 4)
    if b.ndim == 1:
        return a @ (_HAMILTON_RIGHT @ b).reshape(4, 4)
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 16) @ _HAMILTON_BC


def batch_quat_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation vectors (M, 3) [rad] -> unit quaternions (M, 4): the batched form of
    :func:`hunt_env.frames.quat_from_rotvec` (the two agree to 1e-15, not bit for bit)."""
    phi = np.asarray(phi, dtype=float)
    angle = np.sqrt((phi * phi).sum(axis=-1))
    half = 0.5 * angle
    q = np.empty(phi.shape[:-1] + (4,))
    q[..., 0] = np.cos(half)
    q[..., 1:] = phi * (np.sin(half) / np.maximum(angle, _TINY))[..., None]
    return q


def batch_quat_log(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (M, 4) -> rotation vectors (M, 3) [rad], shortest rotation."""
    q = np.asarray(q, dtype=float)
    w = q[..., 0]
    u = q[..., 1:]
    n = np.sqrt((u * u).sum(axis=-1))
    # -q is the same rotation: the sign of w picks the shortest one.
    scale = np.copysign(2.0, w) * np.arctan2(n, np.abs(w)) / np.maximum(n, _TINY)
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
        q_mean = _quat_times_exp(q_mean, e_mean)
        if float(e_mean @ e_mean) < tol * tol:
            return q_mean, e - e_mean
    return q_mean, batch_quat_log(batch_quat_multiply(quat_conjugate(q_mean), Q))


def batch_quat_rotate(q_AB: np.ndarray, v_B: np.ndarray) -> np.ndarray:
    """``v_A = R(q_AB) v_B`` for (M, 4) quaternions and (M, 3) vectors: returns (M, 3),
    C-ordered, bit for bit :func:`hunt_env.frames.quat_rotate` on each row (the same
    operations in the same order, on cyclically shifted columns)."""
    q = np.asarray(q_AB, dtype=float)
    v = np.asarray(v_B, dtype=float)
    uu = q[..., _CYCLIC_Q]
    vv = v[..., _CYCLIC_V]
    t = 2.0 * (uu[..., 1:4] * vv[..., 2:5] - uu[..., 2:5] * vv[..., 1:4])
    tt = t[..., _CYCLIC_V]
    return v + q[..., :1] * t + (uu[..., 1:4] * tt[..., 2:5] - uu[..., 2:5] * tt[..., 1:4])


def all_finite(*arrays) -> bool:
    """Whether every entry of every array is finite."""
    return all(bool(np.isfinite(np.asarray(a, dtype=float)).all()) for a in arrays)


def _quat_product_unit(a, b) -> np.ndarray:
    """``normalize(a b)`` (scalar part >= 0) of two quaternions given as 4 floats each
    (:func:`hunt_env.frames.quat_multiply` then :func:`~hunt_env.frames.quat_normalize`)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n >= 1e-12):
        raise ValueError(f"cannot normalise quaternion {[w, x, y, z]!r}")
    n = n if w >= 0.0 else -n
    return np.array([w / n, x / n, y / n, z / n])


def _quat_times_exp(q: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``normalize(q exp(phi))`` (scalar part >= 0) of one quaternion and one rotation
    vector [rad], on floats (:func:`hunt_env.frames.quat_from_rotvec`, to rounding)."""
    px, py, pz = phi.tolist()
    angle = math.sqrt(px * px + py * py + pz * pz)
    if angle < 1e-12:
        n = math.sqrt(1.0 + 0.25 * angle * angle)
        c, s = 1.0 / n, 0.5 / n
    else:
        c, s = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    return _quat_product_unit(q.tolist(), (c, s * px, s * py, s * pz))


def _rotvec_between(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """``log(q_a^-1 q_b)`` [rad] of two unit quaternions, shortest rotation (one row of
    :func:`batch_quat_log` of the product, on floats)."""
    w1, x1, y1, z1 = q_a.tolist()
    w2, x2, y2, z2 = q_b.tolist()
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    x = w1 * x2 - x1 * w2 - y1 * z2 + z1 * y2
    y = w1 * y2 + x1 * z2 - y1 * w2 - z1 * x2
    z = w1 * z2 - x1 * y2 + y1 * x2 - z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    s = 2.0 / max(w, 1e-12) if n < 1e-8 else 2.0 * math.atan2(n, w) / n
    return np.array([s * x, s * y, s * z])


def _z_axis_in_body(q_RB: np.ndarray) -> np.ndarray:
    """``R(q_RB)^T e_z``: R's z axis in B (the last row of :func:`~hunt_env.frames.quat_to_rotmat`)."""
    w, x, y, z = q_RB.tolist()
    return np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


def _inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite innovation covariance: closed form for
    1x1 and 3x3 (the adjugate, on floats), :func:`numpy.linalg.inv` otherwise.  Raises
    :class:`numpy.linalg.LinAlgError` when it is singular or not finite."""
    m = S.shape[0]
    if m == 1:
        s = float(S[0, 0])
        if not (math.isfinite(s) and s != 0.0):
            raise np.linalg.LinAlgError("singular innovation covariance")
        return np.array([[1.0 / s]])
    if m != 3:
        return np.linalg.inv(S)
    (a, b, c), (_, d, e), (_, _, f) = S.tolist()  # symmetric: the upper triangle
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not (math.isfinite(det) and det != 0.0):
        raise np.linalg.LinAlgError("singular innovation covariance")
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array([[A, B, C], [B, D, E], [C, E, F]]) / det


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class ManifoldUKF(ABC):
    """Sigma points, manifold mean, predict/update machinery shared by both filters.

    The process model shared by both filters (the velocity model is the subclass's,
    :meth:`_propagate_velocity`)::

        p <- p + v dt                         (v before the step)
        q <- q * exp((omega_B - b_g) dt)
        b_p, b_a, b_g: random walks
    """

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
        self._Wc_col = self._Wc[:, None]
        self._I = _read_only(np.eye(n))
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
        if P[0, 0] > cap or P[1, 1] > cap or P[2, 2] > cap:
            d = np.diag(P)[:3]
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
        """Error-state offsets of the 2n+1 sigma points (2n+1, 16): 0, then the columns
        of ``gamma L`` (``L L^T = P``), then their negatives."""
        n = ERROR_STATE_DIM
        dX = np.empty((2 * n + 1, n))
        dX[0] = 0.0
        np.multiply(self._sqrt_P().T, self._gamma, out=dX[1 : n + 1])
        np.negative(dX[1 : n + 1], out=dX[n + 1 :])
        return dX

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

    # ---- predict -----------------------------------------------------------------------

    @abstractmethod
    def _propagate_velocity(self, dX: np.ndarray, r: np.ndarray, dt: float, inputs):
        """The filter's velocity model on the sigma points.

        :param dX: error-state offsets of the sigma points (M, 16).
        :param r: their propagated attitudes relative to the nominal one, ``q_i =
            q_RB r_i`` (M, 4).
        :param dt: step [s].
        :param inputs: the filter's process inputs besides the gyroscope.
        :returns: ``(v_mean (3,), deviations (M, 3))`` of the propagated velocity, or
            ``(v_RB, None)`` for an identity model (deviations ``dX[:, DV]``).
        """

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

    def _unscented_predict(self, dt: float, omega_B: np.ndarray, inputs=None) -> bool:
        """Unscented prediction over ``dt`` [s] with the gyroscope ``omega_B`` [rad/s] and
        the velocity model's ``inputs`` (see the class docstring for the model).

        The sigma points are ``x [+] dX_i``.  Their attitudes are kept relative to the
        nominal one, ``q_i = q r_i`` with ``r_i = exp(dtheta_i) exp((omega_B - b_g,i)
        dt)``, so the manifold mean is ``q m`` with ``m`` the mean of the ``r_i`` and the
        deviations ``log(m^-1 r_i)`` are those of the ``q_i``.  Position and biases are
        linear in dX and their weighted mean is the nominal value (the offsets are
        symmetric), so their deviations are ``dX`` through the linear map, without
        propagating sigma points.
        """
        snap = self._snapshot()
        try:
            dX = self._sigma_offsets()
            M = dX.shape[0]
            phi = np.empty((2 * M, 3))
            phi[:M] = dX[:, DTH]
            phi[M:] = (omega_B - (self.b_g + dX[:, DBG])) * dt
            E = batch_quat_exp(phi)
            r = batch_quat_multiply(E[:M], E[M:])
            m, e = quaternion_mean(r, self._Wm)
            v_mean, dv = self._propagate_velocity(dX, r, dt, inputs)
            dev = dX.copy()
            dev[:, DP] += dt * dX[:, DV]
            dev[:, DTH] = e
            if dv is not None:
                dev[:, DV] = dv
            q_mean = _quat_product_unit(self.q_RB.tolist(), m.tolist())
            P = dev.T @ (self._Wc_col * dev) + self._process_noise(dt)
            # Yaw drift of the frame: white rate about R's z axis, i.e. about R(q)^T e_z in B.
            r_z = _z_axis_in_body(q_mean)
            P[DTH, DTH] += (self.config.attitude_yaw_drift_walk**2 * dt) * (r_z[:, None] * r_z)
            if not math.isfinite(float(v_mean.sum())):
                raise FloatingPointError("non-finite prediction")
            self.p_RB = self.p_RB + self.v_RB * dt
            self.v_RB = v_mean
            self.q_RB = q_mean
            self._set_covariance(P)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False
        return True

    # ---- updates ------------------------------------------------------------------------

    def _inject(self, dx: np.ndarray, P: np.ndarray):
        """``x <- x [+] dx`` and the covariance reset of the attitude error."""
        if not math.isfinite(float(dx.sum())):
            raise FloatingPointError("non-finite correction")
        dth = dx[DTH]
        self.p_RB = self.p_RB + dx[DP]
        self.v_RB = self.v_RB + dx[DV]
        self.q_RB = _quat_times_exp(self.q_RB, dth)
        self.b_p = float(self.b_p + dx[DBP])
        self.b_a = self.b_a + dx[DBA]
        self.b_g = self.b_g + dx[DBG]
        # Re-centring the attitude error on the corrected mean: dtheta+ = (I - [dtheta/2]x) dtheta.
        hx, hy, hz = (0.5 * dth).tolist()
        G = self._I.copy()
        G[DTH, DTH] = [[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]]  # I - skew(dtheta / 2)
        self._set_covariance(G @ P @ G.T)

    def _linear_update(self, H: np.ndarray, y: np.ndarray, R: np.ndarray, gate: float = math.inf):
        """Kalman update for a measurement linear in the error state (the unscented
        transform is exact there, so no sigma points are needed).  Joseph form.
        Returns ``(applied, nis)``.

        ``H`` is an (m, 16) matrix, or a slice of the error state for a measurement of
        that block itself (``z = x[H] + noise``: H is the identity there, zero elsewhere;
        the same numbers without multiplying by it).

        Stacked measurements (rows of H) with independent noises (block-diagonal R) give
        the result of their sequential updates up to what the attitude correction of one
        changes for the next (the re-centring, the residual of another attitude
        measurement): second order in the attitude corrections, and nothing (in exact
        arithmetic) when the corrections leave the attitude unchanged."""
        snap = self._snapshot()
        try:
            P = self._P
            if isinstance(H, slice):
                PHt = P[:, H]
                S = PHt[H] + R
            else:
                PHt = P @ H.T
                S = H @ PHt + R
            S = 0.5 * (S + S.T)
            S_inv = _inv_small(S)
            nis = float(y @ S_inv @ y)
            if not nis <= gate:
                return False, nis
            K = PHt @ S_inv
            if isinstance(H, slice):
                IKH = self._I.copy()
                IKH[:, H] -= K
            else:
                IKH = self._I - K @ H
            P_new = IKH @ P @ IKH.T + K @ R @ K.T
            self._inject(K @ y, P_new)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False, math.nan
        return True, nis

    def _sigma_update(self, h_offsets, z, R: np.ndarray, quaternion: bool = False) -> bool:
        """Unscented update for ``z = h(x [+] dX) + noise`` where ``h_offsets`` maps the
        sigma points' error-state offsets dX (M, 16) to (M, m) predicted measurements
        (see :meth:`_unscented_update`)."""
        snap = self._snapshot()
        try:
            dX = self._sigma_offsets()
            Z = h_offsets(dX)
            if quaternion:
                z_mean, dZ = quaternion_mean(Z, self._Wm)
                y = _rotvec_between(z_mean, np.asarray(z, dtype=float))
            else:
                z_mean = self._Wm @ Z
                dZ = Z - z_mean
                y = np.asarray(z, dtype=float) - z_mean
            WdZ = self._Wc_col * dZ
            S = dZ.T @ WdZ + R
            S = 0.5 * (S + S.T)
            Pxz = dX.T @ WdZ
            K = np.linalg.solve(S, Pxz.T).T
            P_new = self._P - K @ S @ K.T
            self._inject(K @ y, P_new)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError):
            self._restore(snap)
            return False
        return True

    def _unscented_update(self, h, z, R: np.ndarray, quaternion: bool = False) -> bool:
        """Unscented update for a nonlinear measurement ``z = h(x) + noise``.

        ``h`` maps the batched sigma points (:meth:`_boxplus`) to (M, m) predicted
        measurements.  With ``quaternion=True`` the measurement is a unit quaternion: its
        mean is taken on the manifold and residuals are body-frame rotation vectors (R is
        then 3x3).
        """
        return self._sigma_update(lambda dX: h(self._boxplus(dX)), z, R, quaternion)

    def _attitude_noise(self, q_RB: np.ndarray) -> np.ndarray:
        """Attitude measurement covariance in the body-frame error coordinates [rad^2]:
        ``R(q)^T diag(s_tilt^2, s_tilt^2, s_yaw^2) R(q) = s_tilt^2 I + (s_yaw^2 - s_tilt^2)
        r r^T`` with ``r = R(q)^T e_z``."""
        c = self.config
        w, x, y, z = np.asarray(q_RB, dtype=float).tolist()
        r0, r1, r2 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        t2 = c.attitude_tilt_noise**2
        k = c.attitude_yaw_noise**2 - t2
        k0, k1, k2 = k * r0, k * r1, k * r2
        R01, R02, R12 = k0 * r1, k0 * r2, k1 * r2
        return np.array([[t2 + k0 * r0, R01, R02], [R01, t2 + k1 * r1, R12], [R02, R12, t2 + k2 * r2]])

    @staticmethod
    def _attitude_reading(q_RB) -> np.ndarray | None:
        """The normalised attitude reading (4,), or None when it is unusable (not 4
        finite numbers of norm >= 0.5)."""
        q = np.asarray(q_RB, dtype=float).reshape(-1)
        if q.shape != (4,):
            return None
        n2 = float(q @ q)
        if not (math.isfinite(n2) and n2 >= 0.25):
            return None
        q = q / math.sqrt(n2)
        return -q if q[0] < 0 else q

    def _initialise_attitude(self, q: np.ndarray, R: np.ndarray) -> None:
        self.q_RB = q
        P = self._P.copy()
        P[DTH, :] = 0.0
        P[:, DTH] = 0.0
        P[DTH, DTH] = R
        self._set_covariance(P)
        self._attitude_initialised = True

    def _attitude_residual(self, q: np.ndarray):
        """``(H, y, R)`` of a normalised attitude reading, for :meth:`_linear_update`.

        With the right-perturbation error, ``log(q_hat^-1 (q_hat exp(dtheta))) = dtheta``:
        the measurement is exactly linear in the error state (H selects dtheta), so the
        unscented transform reduces to the Kalman update (see the tests)."""
        return DTH, _rotvec_between(self.q_RB, q), self._attitude_noise(q)

    def update_attitude(self, q_RB) -> bool:
        """Fuse the flight controller's attitude ``q_RB`` (observation ``attitude``).

        Measurement model ``z = q_RB`` (direct observable, paper Methodology); residual
        ``log(q_hat^-1 z)`` in body coordinates; noise from the attitude data sheet.
        The first finite reading initialises the attitude.  Returns whether it was fused.
        """
        q = self._attitude_reading(q_RB)
        if q is None:
            return False
        if not self._attitude_initialised:
            self._initialise_attitude(q, self._attitude_noise(q))
            return True
        ok, _ = self._linear_update(*self._attitude_residual(q))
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

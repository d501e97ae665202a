"""The HUNT UKFs' fast formulation against the reference one.

The reference is the filters as first written, here point by point with
``hunt_env.frames``: every sigma point ``x [+] dX_i`` through the whole process model,
the weighted mean on the manifold, the odometry update on the sigma points ``x [+] dX_i``
and sequential linear updates.  The fast one keeps the attitude sigma points relative
to the nominal attitude, skips the propagation of what is linear, and stacks the loiter
filter's attitude and barometer updates.
"""

import math

import numpy as np
import pytest

from controllers.hunt.ukf import ERROR_STATE_DIM, LoiterUKF, TrackingUKF, UKFConfig
from controllers.hunt.ukf import core as U
from controllers.hunt.ukf.config import DBA, DBG, DBP, DP, DTH, DV
from hunt_env.frames import (
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_rotmat,
)
from tests.test_ukf import DT, simulate_loiter_flight, simulate_tracking

E_Z = np.array([0.0, 0.0, 1.0])


def _rotvec(q):
    """Shortest-rotation log of one unit quaternion [rad]."""
    q = q if q[0] >= 0 else -q
    n = np.linalg.norm(q[1:])
    return q[1:] * (2.0 / q[0] if n < 1e-12 else 2.0 * math.atan2(n, q[0]) / n)


def _reference_quaternion_mean(Q, W, iterations=5, tol=1e-4):
    q = Q[0]
    for _ in range(iterations):
        e = np.array([_rotvec(quat_multiply(quat_conjugate(q), Qi)) for Qi in Q])
        e_mean = W @ e
        q = quat_normalize(quat_multiply(q, quat_from_rotvec(e_mean)))
        if e_mean @ e_mean < tol * tol:
            return q, e - e_mean
    return q, np.array([_rotvec(quat_multiply(quat_conjugate(q), Qi)) for Qi in Q])


def reference_predict(f, dt, omega_B, a_B=None):
    """``(x, P)`` after one unscented prediction, sigma point by sigma point.  ``a_B`` is
    the loiter filter's accelerometer reading; without it the velocity is a random walk
    (the tracking filter)."""
    pts = []
    for d in f._sigma_offsets():
        p, v = f.p_RB + d[DP], f.v_RB + d[DV]
        q = quat_multiply(f.q_RB, quat_from_rotvec(d[DTH]))
        b_a, b_g = f.b_a + d[DBA], f.b_g + d[DBG]
        q_next = quat_multiply(q, quat_from_rotvec((omega_B - b_g) * dt))
        v_next = v if a_B is None else v + (quat_rotate(q_next, a_B - b_a) - f.config.gravity * E_Z) * dt
        pts.append((p + v * dt, v_next, q_next, [f.b_p + d[DBP]], b_a, b_g))
    Pp, Vv, Qq, Bp, Ba, Bg = (np.array(c) for c in zip(*pts))
    W = f._Wm
    q_mean, e = _reference_quaternion_mean(Qq, W)
    mean = [W @ Pp, W @ Vv, q_mean, W @ Bp, W @ Ba, W @ Bg]
    dev = np.column_stack([Pp - mean[0], Vv - mean[1], e, Bp - mean[3], Ba - mean[4], Bg - mean[5]])
    P = dev.T @ (f._Wc[:, None] * dev) + f._process_noise(dt)
    r = quat_to_rotmat(q_mean)[2]
    P[DTH, DTH] += f.config.attitude_yaw_drift_walk**2 * dt * np.outer(r, r)
    return np.concatenate(mean), P


def _odometry_h(X):
    """The odometry model on the sigma points ``x [+] dX``: ``R(q)^T v``."""
    return U.batch_quat_rotate(quat_conjugate(X[2].T).T, X[1])


class ReferenceLoiterUKF(LoiterUKF):
    def _unscented_predict(self, dt, omega_B, inputs=None):
        x, P = reference_predict(self, dt, omega_B, inputs)
        self._set_state(x[0:3], x[3:6], x[6:10], x[10], x[11:14], x[14:17])
        self._set_covariance(P)
        return True

    def step(self, observation, dt):
        applied = {"predict": self.predict(observation["accel"], observation["gyro"], dt)}
        applied["attitude"] = self.update_attitude(observation["attitude"])
        applied["altitude"] = self.update_altitude(observation["altitude"])
        applied["velocity"] = self._velocity_reading(observation["velocity"], observation["velocity_valid"]) is not None
        if applied["velocity"]:
            sigma = self.velocity_noise(self.v_RB, None)
            applied["velocity"] = self._unscented_update(_odometry_h, observation["velocity"], sigma**2 * np.eye(3))
        return applied


class ReferenceTrackingUKF(TrackingUKF):
    def _unscented_predict(self, dt, omega_B, inputs=None):
        x, P = reference_predict(self, dt, omega_B)
        self._set_state(x[0:3], x[3:6], x[6:10], x[10], x[11:14], x[14:17])
        self._set_covariance(P)
        return True


def _random_state(f, rng, sigma_theta=0.2, sigma_bg=0.05):
    """A random nominal state and a random correlated covariance (wide attitude and gyro
    bias spreads, so the sigma points see the nonlinearity)."""
    q = quat_normalize(rng.normal(size=4))
    f._set_state(
        rng.normal(0, 5, 3), rng.normal(0, 2, 3), q, rng.normal(0, 0.2), rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3)
    )
    s = np.array([1.0, 1.0, 0.5] + [0.5] * 3 + [sigma_theta] * 3 + [0.2] + [0.05] * 3 + [sigma_bg] * 3)
    A = rng.normal(size=(ERROR_STATE_DIM, ERROR_STATE_DIM))
    C = A @ A.T + ERROR_STATE_DIM * np.eye(ERROR_STATE_DIM)
    d = np.sqrt(np.diag(C))
    f.P = s[:, None] * (C / np.outer(d, d)) * s[None, :]


def _normalised_gap(P, P_ref):
    """max |P - P_ref|_ij / sqrt(P_ref_ii P_ref_jj): the gap in correlation units."""
    d = np.sqrt(np.diag(P_ref))
    return float(np.max(np.abs(P - P_ref) / np.outer(d, d)))


# ------------------------------------------------------------------------------------ #


def test_batched_maps_broadcast_and_match_frames():
    rng = np.random.default_rng(0)
    Q = U.batch_quat_exp(rng.normal(0, 1.0, (8, 3)))
    q = quat_normalize(rng.normal(size=4))
    left = U.batch_quat_multiply(q, Q)
    right = U.batch_quat_multiply(Q, q)
    for i in range(8):
        assert np.allclose(left[i], quat_multiply(q, Q[i]), atol=1e-15)
        assert np.allclose(right[i], quat_multiply(Q[i], q), atol=1e-15)
    # The sign of the scalar part does not change the (shortest) rotation vector.
    assert np.allclose(U.batch_quat_log(-Q), U.batch_quat_log(Q), atol=1e-15)
    assert np.array_equal(U.batch_quat_log(np.array([[1.0, 0, 0, 0]])), np.zeros((1, 3)))
    assert np.array_equal(U.batch_quat_exp(np.zeros((1, 3))), np.array([[1.0, 0, 0, 0]]))


def test_small_inverse_and_attitude_noise_match_numpy():
    rng = np.random.default_rng(1)
    for m in (1, 3, 4):
        A = rng.normal(size=(m, m))
        S = A @ A.T + 0.1 * np.eye(m)
        S = 0.5 * (S + S.T)
        assert np.allclose(U._inv_small(S), np.linalg.inv(S), rtol=1e-12, atol=0.0)
    with pytest.raises(np.linalg.LinAlgError):
        U._inv_small(np.zeros((3, 3)))
    f = LoiterUKF(UKFConfig.from_sensor_params())
    c = f.config
    S_R = np.diag([c.attitude_tilt_noise**2, c.attitude_tilt_noise**2, c.attitude_yaw_noise**2])
    for _ in range(5):
        q = quat_normalize(rng.normal(size=4))
        R_RB = quat_to_rotmat(q)
        R = f._attitude_noise(q)
        assert np.array_equal(R, R.T)
        assert np.allclose(R, R_RB.T @ S_R @ R_RB, rtol=0.0, atol=1e-19)  # entries ~1e-5 rad^2


def test_median_depth_is_numpys_median():
    rng = np.random.default_rng(2)
    for n in (2, 3, 64 * 48, 64 * 48 - 1):
        d = rng.uniform(0.2, 20.0, n)
        d[1::7] = 0.0  # no return
        d[2::11] = np.nan
        assert LoiterUKF.median_depth(d) == np.median(d[np.isfinite(d) & (d > 0)])
    assert LoiterUKF.median_depth(np.zeros((4, 4))) is None
    assert LoiterUKF.median_depth(None) is None


@pytest.mark.parametrize("cls", [LoiterUKF, TrackingUKF])
def test_prediction_equals_the_sigma_point_by_sigma_point_reference(cls):
    rng = np.random.default_rng(3)
    for _ in range(5):
        f = cls(config=UKFConfig.from_sensor_params())
        _random_state(f, rng)
        omega_B = rng.normal(0, 1.0, 3)
        a_B = rng.normal(0, 3.0, 3) + 9.81 * E_Z
        x_ref, P_ref = reference_predict(f, 0.05, omega_B, a_B if cls is LoiterUKF else None)
        assert f._unscented_predict(0.05, omega_B, a_B if cls is LoiterUKF else None)
        assert np.allclose(f.x, x_ref, rtol=0.0, atol=1e-12)
        assert _normalised_gap(f.P, P_ref) < 1e-12


def test_odometry_update_equals_the_update_on_the_sigma_points():
    rng = np.random.default_rng(4)
    for _ in range(5):
        a, b = LoiterUKF(UKFConfig.from_sensor_params()), LoiterUKF(UKFConfig.from_sensor_params())
        _random_state(a, rng)
        b._set_state(a.p_RB, a.v_RB, a.q_RB, a.b_p, a.b_a, a.b_g)
        b.P = a.P
        z = rng.normal(0, 2.0, 3)
        assert a.update_velocity(z, 1.0, 6.0)
        sigma = b.velocity_noise(b.v_RB, 6.0)
        assert b._unscented_update(_odometry_h, z, sigma**2 * np.eye(3))
        assert np.allclose(a.x, b.x, rtol=0.0, atol=1e-12)
        assert _normalised_gap(a.P, b.P) < 1e-12


def _twins(rng, attitude_coupled=True):
    """Two loiter filters in the same random state (attitude sigma 0.01 rad); without
    ``attitude_coupled`` the attitude error is uncorrelated with the rest."""
    a, b = LoiterUKF(UKFConfig.from_sensor_params()), LoiterUKF(UKFConfig.from_sensor_params())
    _random_state(a, rng, sigma_theta=0.01)
    if not attitude_coupled:
        P = a.P.copy()
        th, rest = np.r_[DTH], np.r_[0:6, 9:16]
        P[np.ix_(th, rest)] = 0.0
        P[np.ix_(rest, th)] = 0.0
        a.P = P
    b._set_state(a.p_RB, a.v_RB, a.q_RB, a.b_p, a.b_a, a.b_g)
    b.P = a.P
    a._attitude_initialised = b._attitude_initialised = True
    return a, b


def test_stacked_linear_updates_equal_sequential_ones_off_the_attitude():
    """Independent noises and corrections that leave the attitude alone: one stacked
    update is the sequential ones (barometer, then a direct velocity measurement)."""
    rng = np.random.default_rng(5)
    H = np.zeros((4, ERROR_STATE_DIM))
    H[0, 2] = H[0, DBP] = 1.0
    H[1:, DV] = np.eye(3)
    R = np.diag([0.08**2] + [0.1**2] * 3)
    for _ in range(20):
        a, b = _twins(rng, attitude_coupled=False)
        z_alt = a.p_RB[2] + a.b_p + rng.normal(0, 0.3)
        z_vel = a.v_RB + rng.normal(0, 0.5, 3)
        y = np.concatenate([[z_alt - (a.p_RB[2] + a.b_p)], z_vel - a.v_RB])
        assert a._linear_update(H, y, R)[0]
        assert b.update_altitude([z_alt])
        assert b._linear_update(DV, z_vel - b.v_RB, R[1:, 1:])[0]  # residual at the corrected state
        assert np.allclose(a.x, b.x, rtol=0.0, atol=1e-9)
        assert _normalised_gap(a.P, b.P) < 1e-9


def test_stacked_attitude_and_altitude_update_is_second_order_close_to_sequential():
    """With the attitude in the stack, what one correction changes for the other (the
    re-centring of the attitude error) is second order in the corrections: a tenth of the
    innovations leaves a hundredth of the covariance gap, and a thousandth of the state
    gap (the re-centring cancels the second-order term of the quaternion composition)."""
    rng = np.random.default_rng(6)
    for _ in range(10):
        gaps, state = [], rng.bit_generator.state
        for scale in (1.0, 0.1):
            rng.bit_generator.state = state  # the same filters and draws at both scales
            a, b = _twins(rng)
            q_obs = quat_multiply(a.q_RB, quat_from_rotvec(scale * rng.normal(0, 0.01, 3)))
            alt = a.p_RB[2] + a.b_p + scale * rng.normal(0, 0.3)
            assert a.update_attitude_and_altitude(q_obs, [alt]) == (True, True)
            assert b.update_attitude(q_obs) and b.update_altitude([alt])
            gaps.append((np.abs(a.x - b.x).max(), _normalised_gap(a.P, b.P)))
        (dx1, dP1), (dx01, dP01) = gaps
        assert dx1 < 1e-8 and dP1 < 1e-5
        assert dx01 < 3e-3 * dx1 + 1e-14 and dP01 < 2e-2 * dP1 + 1e-14  # + rounding


def test_closed_loop_loiter_estimate_follows_the_reference_formulation():
    """600 steps of the synthetic flight: the fast filter (stacked attitude and barometer)
    against the reference (sigma point by sigma point, sequential updates)."""
    truth, obs = simulate_loiter_flight(steps=600, seed=7)
    fast, ref = LoiterUKF(UKFConfig.from_sensor_params()), ReferenceLoiterUKF(UKFConfig.from_sensor_params())
    for f in (fast, ref):
        f.reset(obs[0]["attitude"], obs[0]["altitude"][0], obs[0]["velocity"])
    dx, dP = 0.0, 0.0
    for k in range(1, len(obs)):
        assert fast.step(obs[k], DT) == ref.step(obs[k], DT)
        dx = max(dx, np.abs(fast.x - ref.x).max())
        dP = max(dP, _normalised_gap(fast.P, ref.P))
    assert dx < 1e-9  # [m, m/s, quaternion, biases]
    assert dP < 1e-7
    assert np.linalg.norm(fast.v_RB - truth[-1]["v"]) < 0.25  # and it still estimates


def test_closed_loop_tracking_estimate_follows_the_reference_formulation():
    truth, obs = simulate_tracking(steps=500, seed=8, rng_dist=12.0)
    fast, ref = (
        TrackingUKF(config=UKFConfig.from_sensor_params()),
        ReferenceTrackingUKF(config=UKFConfig.from_sensor_params()),
    )
    dx, dP, fused = 0.0, 0.0, 0
    for k in range(len(obs)):
        flags = fast.step(obs[k], DT)
        assert flags == ref.step(obs[k], DT)
        fused += flags["detection"]
        if fast.has_target:
            assert fast.update_relative_velocity(ref.v_RB + 0.01, 0.5) and ref.update_relative_velocity(
                ref.v_RB + 0.01, 0.5
            )
            dx = max(dx, np.abs(fast.x - ref.x).max())
            dP = max(dP, _normalised_gap(fast.P, ref.P))
    assert fused > 200
    assert dx < 1e-11
    assert dP < 1e-11
    assert np.linalg.norm(fast.p_RB - truth[-1]["p_RB"]) < 1.0

"""HUNT UKFs on synthetic flights generated with the filters' own kinematics and the
published sensor noise (hunt_env.sensors.params), observation timing as in the env: the
accelerometer at step k is the mean specific force over the interval that ended at k."""

import math

import numpy as np
import pytest

from controllers.hunt.ukf import ERROR_STATE_DIM, LoiterUKF, TrackingUKF, UKFConfig
from controllers.hunt.ukf import core as U
from hunt_env.camera import CameraParams
from hunt_env.frames import (
    quat_conjugate,
    quat_from_euler,
    quat_from_rotvec,
    quat_from_yaw,
    quat_integrate,
    quat_multiply,
    quat_rotate,
    quat_to_rotmat,
)
from hunt_env.sensors.params import SensorParams

DT = 0.02  # 50 Hz control
SP = SensorParams()
G = 9.81


def _attitude_reading(q_RB, yaw_drift, rng):
    a = SP.attitude
    tilt = quat_from_euler(rng.normal(0, a.tilt_noise), rng.normal(0, a.tilt_noise), 0.0)
    return quat_multiply(quat_from_yaw(yaw_drift + rng.normal(0, a.yaw_noise)), quat_multiply(q_RB, tilt))


def simulate_loiter_flight(steps=2000, seed=0):
    """Truth (p, v, q in R) and observation dicts of a manoeuvring flight at ~2 m/s."""
    rng = np.random.default_rng(seed)
    imu, baro, vo = SP.imu, SP.barometer, SP.odometry
    p, v, q = np.array([0.0, 0.0, 10.0]), np.zeros(3), quat_from_euler(0.05, -0.03, 0.0)
    b_a = rng.normal(0, imu.accel_bias_init, 3)
    b_g = rng.normal(0, imu.gyro_bias_init, 3)
    b_p = rng.normal(0, baro.bias_init)
    yaw_drift = 0.0
    truth, obs = [], []
    for k in range(steps):
        if k > 0:  # advance the truth over [k-1, k] with constant acceleration and rate
            t = (k - 1) * DT
            a_R = np.array([1.2 * math.cos(0.4 * t), 0.8 * math.sin(0.3 * t), 0.3 * math.sin(0.5 * t)])
            w_B = np.array([0.3 * math.sin(0.7 * t), 0.25 * math.cos(0.5 * t), 0.2 * math.sin(0.2 * t)])
            p = p + v * DT + 0.5 * a_R * DT * DT
            v = v + a_R * DT
            q = quat_integrate(q, w_B, DT)
            b_a = b_a + rng.normal(0, imu.accel_bias_walk * math.sqrt(DT), 3)
            b_g = b_g + rng.normal(0, imu.gyro_bias_walk * math.sqrt(DT), 3)
            b_p = b_p + rng.normal(0, baro.bias_walk * math.sqrt(DT))
        else:
            a_R, w_B = np.zeros(3), np.zeros(3)
        yaw_drift += rng.normal(0, SP.attitude.yaw_drift_walk * math.sqrt(DT))
        R = quat_to_rotmat(q)
        sigma_vo = vo.base + vo.per_speed * np.linalg.norm(v) + vo.per_depth * 8.0
        fresh = k % 2 == 0  # VO at 25 Hz
        obs.append(
            {
                "accel": R.T @ (a_R + G * np.array([0, 0, 1.0])) + b_a + rng.normal(0, imu.accel_noise, 3),
                "gyro": w_B + b_g + rng.normal(0, imu.gyro_noise, 3),
                "attitude": _attitude_reading(q, yaw_drift, rng),
                "altitude": np.array([p[2] + b_p + rng.normal(0, baro.noise)]),
                "velocity": R.T @ v + rng.normal(0, sigma_vo, 3),
                "velocity_valid": np.array([float(fresh and rng.random() > vo.dropout)]),
            }
        )
        truth.append({"p": p.copy(), "v": v.copy(), "q": q.copy(), "b_g": b_g.copy(), "b_p": b_p})
    return truth, obs


def _assert_spd(P):
    assert P.shape == (ERROR_STATE_DIM, ERROR_STATE_DIM)
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0.0


# ------------------------------------------------------------------------------------ #


def test_batched_quaternion_maps_agree_with_frames():
    rng = np.random.default_rng(1)
    phi = rng.normal(0, 1.0, (20, 3))
    phi *= np.minimum(1.0, 3.0 / np.linalg.norm(phi, axis=1))[:, None]  # log is the shortest rotation
    phi[0] = 0.0
    phi[1] = [1e-10, -2e-10, 0.0]
    q = U.batch_quat_exp(phi)
    for i in range(len(phi)):
        assert np.allclose(q[i], quat_from_rotvec(phi[i]), atol=1e-12)
    assert np.allclose(U.batch_quat_log(q), phi, atol=1e-9)
    v = rng.normal(0, 1, (20, 3))
    ref = np.array([quat_rotate(q[i], v[i]) for i in range(20)])
    assert np.array_equal(U.batch_quat_rotate(q, v), ref) and U.batch_quat_rotate(q, v).flags.c_contiguous
    prod = U.batch_quat_multiply(q[0:10], q[10:20])
    assert np.allclose(prod[3], quat_multiply(q[3], q[13]), atol=1e-15)


def test_config_validates_and_follows_noise_scale():
    with pytest.raises(ValueError, match="alpha"):
        UKFConfig(alpha=0.0)
    with pytest.raises(ValueError, match="baro_noise"):
        UKFConfig(baro_noise=-1.0)
    with pytest.raises(ValueError, match="max_gate_rejections"):
        UKFConfig(max_gate_rejections=0)
    c2 = UKFConfig.from_sensor_params(noise_scale=2.0)
    assert c2.accel_noise == pytest.approx(0.16)
    assert c2.box_noise == pytest.approx(3.0)
    c0 = UKFConfig.from_sensor_params(noise_scale=0.0)  # floored, still a valid filter
    assert c0.gyro_noise == pytest.approx(0.0004)
    with pytest.raises(ValueError, match="noise_scale"):
        UKFConfig.from_sensor_params(noise_scale=float("nan"))


def test_loiter_ukf_converges_and_keeps_P_spd_over_2000_steps():
    truth, obs = simulate_loiter_flight(steps=2000, seed=0)
    ukf = LoiterUKF(UKFConfig.from_sensor_params())
    ukf.reset(obs[0]["attitude"], obs[0]["altitude"][0], obs[0]["velocity"])
    assert np.allclose(ukf.p_RB, [0.0, 0.0, obs[0]["altitude"][0]])  # R_t anchored here
    ev, ez = [], []
    for k in range(1, len(obs)):
        flags = ukf.step(obs[k], DT)
        assert flags["predict"] and flags["attitude"] and flags["altitude"]
        _assert_spd(ukf.P)
        ev.append(np.linalg.norm(ukf.v_RB - truth[k]["v"]))
        ez.append(ukf.p_RB[2] - truth[k]["p"][2])
    ev, ez = np.array(ev), np.array(ez)
    after5 = ev[int(5.0 / DT) :]
    # Speed up to ~3 m/s: VO sigma ~0.1 m/s per axis; the fused velocity is much better.
    assert np.sqrt(np.mean(after5**2)) < 0.08
    assert after5.max() < 0.25
    # Altitude: the barometer bias (0.2 m sigma) is not separable from p_z (z = p_z + b_p).
    assert np.abs(ez).max() < 0.6
    assert np.sqrt(np.diag(ukf.P))[2] < 0.3
    # The gyro bias is observable through the attitude updates (yaw: up to the slow yaw
    # drift of the attitude reading, which moves R_t itself).
    assert np.abs(ukf.b_g - truth[-1]["b_g"]).max() < 1.5e-3  # initial sigma 3e-3
    # The NMPC's view: [p, v, q, omega] without biases.
    x13 = ukf.nmpc_state()
    assert x13.shape == (13,) and np.allclose(x13[10:], obs[-1]["gyro"] - ukf.b_g)


def test_loiter_ukf_treats_nan_and_invalid_inputs_as_dropouts():
    truth, obs = simulate_loiter_flight(steps=300, seed=2)
    ukf = LoiterUKF()
    ukf.reset(obs[0]["attitude"], obs[0]["altitude"][0])
    nan3 = np.full(3, np.nan)
    for k in range(1, 300):
        o = dict(obs[k])
        if 100 <= k < 110:  # IMU dropout: the last reading is held, predict reports False
            o["accel"], o["gyro"] = nan3, nan3
        if k % 7 == 0:
            o["altitude"] = np.array([np.nan])
            o["attitude"] = np.array([np.nan, 0, 0, 0])
        if k % 5 == 0:
            o["velocity"] = nan3
        flags = ukf.step(o, DT)
        assert flags["predict"] == (not 100 <= k < 110)
        assert not flags["altitude"] or k % 7
        assert not flags["velocity"] or (k % 5 and o["velocity_valid"][0] == 1)
        assert np.all(np.isfinite(ukf.x)) and np.all(np.isfinite(ukf.P))
    assert np.linalg.norm(ukf.v_RB - truth[299]["v"]) < 0.25
    # Bad dt and malformed readings never raise.
    assert not ukf.predict(obs[1]["accel"], obs[1]["gyro"], float("nan"))
    assert not ukf.predict(obs[1]["accel"], obs[1]["gyro"], -0.01)
    assert not ukf.update_velocity(np.zeros(3), valid=0.0)
    assert not ukf.update_velocity(np.zeros(2), valid=1.0)
    assert not ukf.update_attitude(np.zeros(4))
    assert not ukf.update_altitude(None)
    _assert_spd(ukf.P)


def test_attitude_update_equals_the_unscented_transform():
    """The attitude residual is linear in the right-perturbation error, so the Kalman
    form used in update_attitude equals the sigma-point update."""
    truth, obs = simulate_loiter_flight(steps=60, seed=4)
    a, b = LoiterUKF(), LoiterUKF()
    for f in (a, b):
        f.reset(obs[0]["attitude"], obs[0]["altitude"][0])
        for k in range(1, 60):
            f.predict(obs[k]["accel"], obs[k]["gyro"], DT)
    z = quat_multiply(a.q_RB, quat_from_rotvec([0.01, -0.02, 0.015]))
    assert a.update_attitude(z)
    assert b._unscented_update(lambda X: X[2], z, b._attitude_noise(z), quaternion=True)
    assert np.allclose(a.x, b.x, atol=1e-9)
    assert np.allclose(a.P, b.P, atol=1e-12)


# ------------------------------------------------------------------------------------ #


def simulate_tracking(steps=600, seed=0, rng_dist=10.0, height=2.0, blind=None):
    """A target walking at ~1.5 m/s, the vehicle orbiting it at ``rng_dist`` [m] and
    looking at it; detector frames at 30 Hz, held (repeated) between frames as in the
    env.  ``blind = (t0, t1)`` removes the detections in that window [s]."""
    rng = np.random.default_rng(seed)
    cam = CameraParams().scaled(320, 240)
    det_p = SP.detector
    b_g = rng.normal(0, SP.imu.gyro_bias_init, 3)

    def pose(t):
        p_T = np.array([1.5 * t, 2.0 * math.sin(0.3 * t), 0.0])
        ang = 0.15 * t
        p_B = p_T + np.array([-rng_dist * math.cos(ang), -rng_dist * math.sin(ang), height])
        d = p_T - p_B
        q = quat_multiply(
            quat_from_yaw(math.atan2(d[1], d[0])), quat_from_euler(0.03 * math.sin(t), 0.04 * math.cos(0.7 * t), 0.0)
        )
        return p_T, p_B, q

    truth, obs = [], []
    detection = np.zeros(7, np.float32)
    next_frame = 0.0
    for k in range(steps):
        t = k * DT
        p_T, p_B, q = pose(t)
        q_next = pose(t + DT)[2]
        w_B = U.batch_quat_log(quat_multiply(quat_conjugate(q), q_next)[None, :])[0] / DT
        if t + 1e-9 >= next_frame:
            next_frame += 1.0 / 30.0
            detection = np.zeros(7, np.float32)
            p_CT = cam.R_BC.T @ (quat_to_rotmat(q).T @ (p_T - p_B) - np.array(cam.p_BC))
            uv = cam.project(p_CT)
            seen = 0 <= uv[0] < 320 and 0 <= uv[1] < 240 and rng.random() > det_p.miss_rate
            if seen and not (blind is not None and blind[0] <= t < blind[1]):
                z = p_CT[2]
                detection = np.array(
                    [
                        1.0,
                        math.exp(-z / det_p.range_scale),
                        uv[0] + rng.normal(0, det_p.box_noise),
                        uv[1] + rng.normal(0, det_p.box_noise),
                        20.0,
                        40.0,
                        z + rng.normal(0, det_p.depth_noise * z * z),
                    ],
                    np.float32,
                )
        obs.append(
            {
                "gyro": w_B + b_g + rng.normal(0, SP.imu.gyro_noise, 3),
                "attitude": _attitude_reading(q, 0.0, rng),
                "detection": detection.copy(),
            }
        )
        truth.append({"p_RB": p_B - p_T, "q": q})
    return truth, obs


def test_tracking_ukf_converges_on_a_moving_target_and_trace_follows_detections():
    truth, obs = simulate_tracking(steps=700, seed=0, rng_dist=10.0, blind=(8.0, 12.0))
    ukf = TrackingUKF(CameraParams(), UKFConfig.from_sensor_params())
    assert ukf.confidence() == math.inf  # nothing acquired yet
    tr, err, fused = [], [], 0
    for k in range(700):
        flags = ukf.step(obs[k], DT)
        fused += flags["detection"]
        tr.append(ukf.confidence())
        err.append(np.linalg.norm(ukf.p_RB - truth[k]["p_RB"]))
        _assert_spd(ukf.P)
    tr, err = np.array(tr), np.array(err)
    i = lambda t: int(round(t / DT))  # noqa: E731
    # Held frames are not fused twice: ~30 Hz over the 10 s with detections (95 % seen).
    assert 255 < fused < 300
    # Converged on the moving, orbiting target (10 m away, depth sigma 1 m per frame).
    assert np.sqrt(np.mean(err[i(2) : i(8)] ** 2)) < 0.5
    # Trace falls while detections arrive...
    tr_acquired = tr[np.isfinite(tr)][0]
    assert 3.0 < tr_acquired < 6.0  # acquisition: 1 m sigma per axis on top of the detection
    assert tr[i(0.5)] < 0.3 and np.median(tr[i(2) : i(8)]) < 0.2
    # ... and rises monotonically while they stop (4 s blind).
    blind = tr[i(8.05) : i(12)]
    assert np.all(np.diff(blind) > 0)
    assert tr[i(9.5)] > 8.0 > tr[i(8.5)]  # crosses the default tau_down after ~1 s
    assert tr[i(11.9)] > 50.0
    # The next detections bring it back (no special case needed after a long gap).
    assert tr[-1] < 1.0 and err[-1] < 1.0


def test_tracking_detection_geometry_matches_hand_computation():
    cam = CameraParams()
    ukf = TrackingUKF(cam)
    det_cam = cam.scaled(320, 240)
    # Box centre on the optical axis at 10 m, level flight heading +x: target 10.08 m ahead
    # (lever arm 0.08 m), so the body sits at -10.08 m along x from the target.
    p, cov = ukf.detection_to_p_RB([1, 0.8, det_cam.cx, det_cam.cy, 10, 10, 10.0], [1, 0, 0, 0])
    assert np.allclose(p, [-10.08, 0.0, 0.0])
    # depth noise k d^2 along the axis, the attitude noise |p| sigma_tilt, the target's extent
    assert cov[0, 0] == pytest.approx((0.01 * 100) ** 2 + 2e-6 + 0.004**2 * 10.08**2 + 0.15**2, rel=1e-9)
    # Heading 90 deg (body x = R +y, body right = R +x), box 40 px right of centre: the
    # target is 10 * 40 / fx m toward R +x, so the body sits at -x (and -y) from it.
    q = quat_from_yaw(math.pi / 2)
    p, _ = ukf.detection_to_p_RB([1, 0.8, det_cam.cx + 40.0, det_cam.cy, 10, 10, 10.0], q)
    x_right = 10.0 * 40.0 / det_cam.fx
    assert np.allclose(p, [-x_right, -10.08, 0.0], atol=1e-12)
    assert ukf.detection_to_p_RB([0, 0, 0, 0, 0, 0, 0], q) is None
    assert ukf.detection_to_p_RB([1, 0.5, np.nan, 100, 10, 10, 5.0], q) is None
    assert ukf.detection_to_p_RB([1, 0.5, 100, 100, 10, 10, 0.0], q) is None


def test_tracking_ukf_gates_outliers_and_reacquires_a_jumped_target():
    truth, obs = simulate_tracking(steps=200, seed=3, rng_dist=8.0)
    ukf = TrackingUKF(CameraParams())
    for k in range(200):
        ukf.step(obs[k], DT)
    p_before = ukf.p_RB.copy()
    cam = CameraParams().scaled(320, 240)
    q = obs[-1]["attitude"]
    jumped = [np.array([1, 0.6, cam.cx + 80.0 + j, cam.cy, 20, 40, 4.0], np.float32) for j in range(6)]
    for j in range(5):  # inconsistent with the estimate: rejected by the chi-square gate
        assert not ukf.update_detection(jumped[j], q)
    assert np.allclose(ukf.p_RB, p_before)
    assert ukf.update_detection(jumped[5], q)  # five in a row: the target is re-acquired
    assert np.linalg.norm(ukf.p_RB[:2]) < 5.0
    assert ukf.update_detection(obs[-1]["detection"] * np.float32(1.0001), q) in (True, False)
    assert np.all(np.isfinite(ukf.P))


def _tracked(seed=3):
    """A tracking filter locked on a target 8 m away, its last observation, and the
    detector camera."""
    truth, obs = simulate_tracking(steps=200, seed=seed, rng_dist=8.0)
    ukf = TrackingUKF(CameraParams())
    for k in range(200):
        ukf.step(obs[k], DT)
    return ukf, obs[-1], CameraParams().scaled(320, 240)


def test_tracking_ukf_counts_a_held_gated_frame_once():
    ukf, last, cam = _tracked()
    q = last["attitude"]
    far = [np.array([1, 0.6, cam.cx + 80.0 + j, cam.cy, 20, 40, 4.0], np.float32) for j in range(3)]
    # Three frames, each held over three control steps: three rejections, not nine.
    for det in far:
        for _ in range(3):
            assert not ukf.update_detection(det, q)
    assert ukf._gate_rejections == 3
    assert ukf.update_detection(last["detection"] * np.float32(1.0001), q) in (True, False)


def test_tracking_ukf_is_not_reacquired_by_one_false_positive_after_rejections():
    ukf, last, cam = _tracked()
    q = last["attitude"]
    p_before = ukf.p_RB.copy()
    far = [np.array([1, 0.6, cam.cx + 80.0 + j, cam.cy, 20, 40, 4.0], np.float32) for j in range(8)]
    for j in range(5):
        assert not ukf.update_detection(far[j], q)
    # A spurious box on the other side of the image, 15 m away: it disagrees with the
    # gated run, so it does not re-acquire (and the estimate does not move).
    spurious = np.array([1, 0.3, 20.0, 200.0, 10, 20, 15.0], np.float32)
    assert not ukf.update_detection(spurious, q)
    assert np.allclose(ukf.p_RB, p_before)
    # The next consistent detection disagrees with the spurious one; the one after agrees
    # with it, and the target is re-acquired where the gated run put it.
    assert not ukf.update_detection(far[5], q)
    assert ukf.update_detection(far[6], q)
    z, _ = ukf.detection_to_p_RB(far[6], q)
    assert np.linalg.norm(ukf.p_RB - z) < 0.05
    assert np.linalg.norm(ukf.p_RB - p_before) > 3.0


def test_tracking_ukf_reanchor_transports_state_and_covariance():
    ukf = TrackingUKF()
    ukf.update_attitude(quat_from_yaw(0.3))
    ukf.reset(None, [-8.0, 2.0, 3.0], [1.0, -0.5, 0.0], p_cov=np.diag([2.0, 0.1, 0.05]))
    x0, P0 = ukf.x.copy(), ukf.P.copy()
    o, dpsi = np.array([1.0, -2.0, 0.5]), 0.4
    ukf.reanchor(o, dpsi)
    Rz = quat_to_rotmat(quat_from_yaw(dpsi))
    assert np.allclose(ukf.p_RB, Rz.T @ (x0[:3] - o))
    assert np.allclose(ukf.v_RB, Rz.T @ x0[3:6])
    assert np.allclose(ukf.P[:3, :3], Rz.T @ P0[:3, :3] @ Rz)
    assert math.isclose(math.atan2(2 * ukf.q_RB[0] * ukf.q_RB[3], 1 - 2 * ukf.q_RB[3] ** 2), 0.3 - dpsi)
    assert ukf.confidence() == pytest.approx(np.trace(P0[:3, :3]))  # trace is rotation invariant
    ukf.reanchor(-Rz.T @ o, -dpsi)  # and back
    assert np.allclose(ukf.x, x0) and np.allclose(ukf.P, P0)


def test_tracking_ukf_never_raises_on_bad_input():
    ukf = TrackingUKF()
    assert not ukf.predict([np.nan, 0, 0], DT)  # no reading yet: bias-only propagation
    assert ukf.predict([0.0, 0.0, 0.1], DT)
    assert not ukf.predict(None, DT)
    for det in (None, np.full(7, np.nan), np.zeros(7), [1, 0.5, 10, 10, 5, 5, -3.0], [1, 2, 3]):
        assert not ukf.update_detection(det, [1, 0, 0, 0])
    assert ukf.confidence() == math.inf
    assert ukf.update_detection([1, 0.5, 160, 120, 10, 10, 6.0], [1, 0, 0, 0])
    assert 3.0 < ukf.confidence() < 4.0  # acquisition: 1 m sigma per axis plus the detection
    ukf.drop_target()
    assert ukf.confidence() == math.inf
    assert np.all(np.isfinite(ukf.P))

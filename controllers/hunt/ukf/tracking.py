"""The tracking UKF of the HUNT expert (:mod:`controllers.hunt.ukf`)."""

from __future__ import annotations

import math

import numpy as np

from controllers.hunt.ukf.config import DP, DV, ERROR_STATE_DIM, UKFConfig
from controllers.hunt.ukf.core import ManifoldUKF, all_finite
from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.frames import quat_from_yaw, quat_multiply, quat_normalize, quat_to_rotmat, rotz

__all__ = ["TrackingUKF"]


class TrackingUKF(ManifoldUKF):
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
        self._last_detection = None  # the last detection handled: its repeats are held frames
        self._gate_rejections = 0
        self._candidate = None  # the last gated measurement: (z, R, p_RB then)

    def reset(self, q_RB, p_RB, v_RB=None, carry_from: ManifoldUKF | None = None, p_cov=None) -> None:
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
            if q.shape == (4,) and all_finite(q) and np.linalg.norm(q) > 0.5:
                self.q_RB = quat_normalize(q)
                self._attitude_initialised = True
        p = np.asarray(p_RB, dtype=float).reshape(3)
        cov = np.zeros((3, 3)) if p_cov is None else np.asarray(p_cov, dtype=float).reshape(3, 3)
        if not (all_finite(p, cov)):
            raise ValueError(f"TrackingUKF.reset needs a finite p_RB and p_cov, got {p_RB!r}, {p_cov!r}")
        self._acquire(p, cov, v_RB)
        self._last_detection = None

    def _acquire(self, p_RB, R_meas, v_RB=None):
        c = self.config
        v = np.zeros(3) if v_RB is None else np.asarray(v_RB, dtype=float).reshape(3)
        if not all_finite(v):
            v = np.zeros(3)
        self.p_RB = p_RB.copy()
        self.v_RB = v
        P = self._P.copy()
        P[0:6, :] = 0.0
        P[:, 0:6] = 0.0
        P[DP, DP] = R_meas + c.track_sigma_p0**2 * np.eye(3)
        P[DV, DV] = c.track_sigma_v0**2 * np.eye(3)
        self._set_covariance(P)
        self.has_target = True
        self._gate_rejections = 0
        self._candidate = None

    def drop_target(self) -> None:
        """Forget the target (``confidence()`` becomes inf until the next detection)."""
        self.has_target = False
        self._gate_rejections = 0
        self._last_detection = None
        self._candidate = None

    def reanchor(self, p_RoldRnew=(0.0, 0.0, 0.0), dpsi: float = 0.0) -> None:
        """Move R_t by a known offset and yaw, transporting state and covariance.

        The new frame's origin is ``p_RoldRnew`` [m] (expressed in the old frame) and its
        axes are the old ones yawed by ``dpsi`` [rad] about z.  With ``R_z = rotz(dpsi)``:
        ``p' = R_z^T (p - o)``, ``v' = R_z^T v``, ``q' = q_z(-dpsi) * q``; the body-frame
        attitude error and the biases are unchanged, so ``P' = J P J^T`` with J =
        blockdiag(R_z^T, R_z^T, I, I).
        """
        o = np.asarray(p_RoldRnew, dtype=float).reshape(3)
        if not (all_finite(o) and math.isfinite(dpsi)):
            return
        Rz = rotz(dpsi)
        self.p_RB = Rz.T @ (self.p_RB - o)
        self.v_RB = Rz.T @ self.v_RB
        self.q_RB = quat_normalize(quat_multiply(quat_from_yaw(-dpsi), self.q_RB))
        J = np.eye(ERROR_STATE_DIM)
        J[DP, DP] = Rz.T
        J[DV, DV] = Rz.T
        self._set_covariance(J @ self._P @ J.T)
        if self._candidate is not None:
            z_c, R_c, p_then = self._candidate
            self._candidate = (Rz.T @ (z_c - o), Rz.T @ R_c @ Rz, Rz.T @ (p_then - o))

    def _propagate_velocity(self, dX, r, dt, inputs):
        return self.v_RB, None  # a random walk: its noise is in the process noise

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
        ok = self._unscented_predict(float(dt), imu[0])
        if ok:
            self._gyro = np.array(imu[0], dtype=float)
        return ok and fresh

    def detection_to_p_RB(self, detection, q_RB=None, noise_at_prediction: bool = False):
        """Target-relative body position from a detection, and its covariance.

        ``p_C = d [(u - cx)/fx, (v - cy)/fy, 1]`` on the 320x240 detector camera,
        ``p_B = R_BC p_C + p_BC`` (lever arm), ``p_RB = -R(q_RB) p_B``.

        The covariance pushes the box-centre noise (``box_noise`` px) and the depth noise
        (``k d^2``) through the deprojection, rotates it into R and adds the attitude noise
        (``|p| sigma_tilt``) and the target's extent (``detection_extent``).  It is
        strongly elongated along the line of sight (9 m vs 0.3 m at 30 m), so its shape
        must not depend on this measurement's own noise: with ``noise_at_prediction``
        (used for fusion) it is evaluated at the *predicted* target position and attitude
        of the filter.  Evaluating it at the measured ray and
        depth correlates the weights with the errors and biases the fused range short.

        :param detection: observation ``detection`` [valid, confidence, u, v, w, h, depth].
        :param q_RB: attitude used for the rotation into R (the observation's, or None for
            the filter's estimate).
        :param noise_at_prediction: evaluate the covariance at the filter's prediction
            (needs a target); otherwise at the measurement.
        :returns: ``(p_RB (3,), cov (3, 3))`` in [m], [m^2], or None when unusable.
        """
        det = np.asarray(detection, dtype=float).reshape(-1)
        if det.shape != (7,) or not all_finite(det) or det[0] < 0.5:
            return None
        _, conf, u, v, _, _, depth = det.tolist()
        if not depth > 0.0 or conf < self.config.min_detection_confidence:
            return None
        q = None
        if q_RB is not None:
            qa = np.asarray(q_RB, dtype=float).reshape(-1)
            if qa.shape == (4,) and all_finite(qa) and np.linalg.norm(qa) > 0.5:
                q = quat_normalize(qa)
        if q is None:
            q = self.q_RB
        cam, c = self.camera, self.config
        xn, yn = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
        p_C = depth * np.array([xn, yn, 1.0])
        R_RB = quat_to_rotmat(q.tolist())
        p_B = self._R_BC @ p_C + self._p_BC
        p_RB = -R_RB @ p_B
        # Where the noise model is evaluated: the prediction (fusion) or the measurement.
        p_CT = self.predicted_target_in_camera() if noise_at_prediction else None
        if p_CT is not None:
            R_RB_n = quat_to_rotmat(self.q_RB.tolist())
            d_n, xn_n, yn_n = p_CT[2], p_CT[0] / p_CT[2], p_CT[1] / p_CT[2]
            r2 = float(self.p_RB @ self.p_RB)
        else:
            R_RB_n, d_n, xn_n, yn_n = R_RB, depth, xn, yn
            r2 = float(p_B @ p_B)
        J = np.array([[d_n / cam.fx, 0.0, xn_n], [0.0, d_n / cam.fy, yn_n], [0.0, 0.0, 1.0]])
        s_in = np.array([c.box_noise**2, c.box_noise**2, (c.detection_depth_noise * d_n**2) ** 2 + 1e-6])
        R_RC = R_RB_n @ self._R_BC
        # J diag(s_in) J^T, with the diagonal as a column scaling.
        floor = c.attitude_tilt_noise**2 * r2 + c.detection_extent**2 + 1e-6
        cov = R_RC @ ((J * s_in) @ J.T) @ R_RC.T + floor * self._I[DP, DP]
        return p_RB, 0.5 * (cov + cov.T)

    def update_relative_velocity(self, v_RB, sigma: float) -> bool:
        """Fuse a pseudo-measurement of the relative velocity ``v_RB`` [m/s] (sigma [m/s]).

        The HUNT expert supplies ``v_body - v_target`` from the loiter filter's velocity
        (accelerometer and visual odometry) and a slow estimate of the target's velocity;
        without it, velocity is learnt only from successive detections and lags the
        vehicle's own accelerations, and dead reckoning through a detection gap drifts.
        """
        z = np.asarray(v_RB, dtype=float).reshape(-1)
        if z.shape != (3,) or not all_finite(z) or not self.has_target or not sigma > 0:
            return False
        ok, _ = self._linear_update(DV, z - self.v_RB, np.eye(3) * sigma**2)
        return ok

    def predicted_target_in_camera(self) -> np.ndarray | None:
        """Target position in the detector camera predicted by the state [m]:
        ``p_CT = R_BC^T (R(q)^T (-p_RB) - p_BC)``; None without a target or when the
        predicted target is not in front of the camera."""
        if not self.has_target:
            return None
        p_BT = quat_to_rotmat(self.q_RB.tolist()).T @ (-self.p_RB)
        p_CT = self._R_BC.T @ (p_BT - self._p_BC)
        return p_CT if p_CT[2] > 0.1 else None

    def update_detection(self, detection, q_RB=None, v_RB_prior=None) -> bool:
        """Fuse a detection as the target-relative position ``z = p_RB`` (linear, H = [I 0]).

        The first usable detection acquires the target instead.  After
        ``max_gate_rejections`` gated detections in a row (the target was lost or jumped)
        a detection re-acquires it only if it agrees with the previous gated one (their
        difference, less the motion the filter predicts between them, inside the gate of
        their summed covariances): a single false positive after a run of rejections does
        not move the track.  A long blind spell needs no special case: P grows, the gate
        widens and the gain tends to one, so the next detection pulls the estimate onto
        itself.  A detection identical to the last one handled, fused or gated, is a held
        frame (hunt_env repeats the last detector output between frames), not a new
        measurement: it is skipped and counts no second rejection.  Innovations beyond the
        chi-square gate are rejected.

        :param detection: observation ``detection`` (7,).
        :param q_RB: observation ``attitude`` for the rotation into R (None: estimate).
        :param v_RB_prior: relative velocity prior used at acquisition [m/s].
        :returns: whether the detection changed the estimate.
        """
        det = np.asarray(detection, dtype=float).reshape(-1)
        if det.shape != (7,) or not det[0] >= 0.5:  # no detection (the common case)
            return False
        if self._last_detection is not None and np.array_equal(det, self._last_detection):
            return False
        lost = not self.has_target or self._gate_rejections >= self.config.max_gate_rejections
        meas = self.detection_to_p_RB(det, q_RB, noise_at_prediction=not lost)
        if meas is None:
            return False
        z, R = meas
        self._last_detection = det.copy()
        if lost:
            if self.has_target and not self._agrees_with_candidate(z, R):
                self._candidate = (z, R, self.p_RB.copy())
                return False
            self._acquire(z, R, v_RB_prior)
            return True
        ok, nis = self._linear_update(DP, z - self.p_RB, R, gate=self.config.gate_chi2)
        if ok:
            self._gate_rejections = 0
            self._candidate = None
        elif math.isfinite(nis):
            self._gate_rejections += 1
            measured = self.detection_to_p_RB(det, q_RB)  # its own noise, not the prediction's
            self._candidate = None if measured is None else (*measured, self.p_RB.copy())
        return ok

    def _agrees_with_candidate(self, z: np.ndarray, R: np.ndarray) -> bool:
        """Whether measurement ``z`` (covariance ``R``) and the last gated one agree: their
        difference, less the filter's predicted motion since, inside the chi-square gate."""
        if self._candidate is None:
            return False
        z_c, R_c, p_then = self._candidate
        d = (z - z_c) - (self.p_RB - p_then)
        try:
            nis = float(d @ np.linalg.solve(R + R_c, d))
        except np.linalg.LinAlgError:
            return False
        return math.isfinite(nis) and nis <= self.config.gate_chi2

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

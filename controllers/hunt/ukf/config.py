"""State layout and configuration of the HUNT filters (:mod:`controllers.hunt.ukf`).

State ``x = [p_RB (3), v_RB (3), q_RB (4), b_p (1), b_a (3), b_g (3)]`` (17 numbers), error
state ``dx = [dp, dv, dtheta, db_p, db_a, db_g]`` (16, attitude error a body-frame
rotation vector); the slices ``DP`` ... ``DBG`` index ``dx`` and the covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from hunt_env.sensors.params import SensorParams
from hunt_env.validation import check_at_least, check_positive
from hunt_env.vehicle import VehicleParams

__all__ = ["UKFConfig", "STATE_DIM", "ERROR_STATE_DIM", "DP", "DV", "DTH", "DBP", "DBA", "DBG"]

#: Nominal state size (quaternion attitude) and error-state size (rotation-vector attitude).
STATE_DIM = 17
ERROR_STATE_DIM = 16

#: Error-state index blocks: dp, dv, dtheta, db_p (an index), db_a, db_g.
DP = slice(0, 3)
DV = slice(3, 6)
DTH = slice(6, 9)
DBP = 9
DBA = slice(10, 13)
DBG = slice(13, 16)

# UKFConfig number fields that may be zero (random walks, noise coefficients, the
# confidence floor); alpha, beta and kappa have their own checks, the integers a minimum,
# and every other number must be > 0.
_MAY_BE_ZERO = frozenset(
    {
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
    }
)
_OWN_CHECKS = ("alpha", "beta", "kappa")
_MIN_INTEGER = {"max_gate_rejections": 1, "imu_hold_steps": 0}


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
    :param detection_extent: sigma of where on the target a detection's box centre falls
        [m], added to each axis of the detection covariance: the box frames the visible
        part, whose centre moves with occlusion and the image edge (a mannequin is 0.5 m
        wide).  Without it the covariance shrinks with the square of the range, to 0.02 m
        at 3 m, and the filter gated the real target's detections in the final approach
        and ran off after its own prediction (HuntForest-v0 test seed 2 000 010).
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
    detection_extent: float = 0.15

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
                raise ValueError(f"UKFConfig.{f.name} must be a number, got {v!r}")
            if f.name in _MIN_INTEGER:
                if not (isinstance(v, int) and v >= _MIN_INTEGER[f.name]):
                    raise ValueError(f"UKFConfig.{f.name} must be an integer >= {_MIN_INTEGER[f.name]}, got {v!r}")
            elif f.name in _MAY_BE_ZERO:
                if not (v >= 0.0 and math.isfinite(v)):
                    raise ValueError(f"UKFConfig.{f.name} must be finite and >= 0, got {v!r}")
            elif f.name not in _OWN_CHECKS:
                check_positive(f"UKFConfig.{f.name}", v)
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"UKFConfig.alpha must be in (0, 1], got {self.alpha!r}")
        check_at_least("UKFConfig.beta", self.beta, 0)
        if not self.alpha**2 * (ERROR_STATE_DIM + self.kappa) > 0.0:
            raise ValueError(f"UKFConfig.kappa must keep alpha^2 (n + kappa) > 0, got {self.kappa!r}")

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

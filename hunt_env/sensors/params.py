"""Published sensor parameters: rates and 1-sigma noise levels at ``noise_scale = 1``.

Every standard deviation is multiplied by the environment's ``noise_scale`` (0 gives
clean readings); rates and dropout probabilities of structure-less views are not.
Controllers may read these (they are a sensor's data sheet), never the draws.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from hunt_env.validation import check_at_least

__all__ = [
    "ImuParams",
    "AttitudeParams",
    "BarometerParams",
    "OdometryParams",
    "DepthParams",
    "DetectorParams",
    "SensorParams",
]


def _check_non_negative(obj):
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, (int, float)):
            check_at_least(f"{type(obj).__name__}.{f.name}", v, 0)


@dataclass(frozen=True)
class ImuParams:
    """Accelerometer and gyroscope: white noise per sample, bias random walk, initial bias."""

    accel_noise: float = 0.08  # m/s^2 per sample
    accel_bias_walk: float = 0.002  # m/s^2 / sqrt(s)
    accel_bias_init: float = 0.05  # m/s^2
    gyro_noise: float = 0.004  # rad/s per sample
    gyro_bias_walk: float = 0.0002  # rad/s / sqrt(s)
    gyro_bias_init: float = 0.003  # rad/s

    def __post_init__(self):
        _check_non_negative(self)


@dataclass(frozen=True)
class AttitudeParams:
    """Flight-controller attitude ``q_RB``: small roll/pitch noise, slow yaw drift."""

    tilt_noise: float = 0.004  # rad per sample (roll and pitch)
    yaw_noise: float = 0.002  # rad per sample
    yaw_drift_walk: float = 0.002  # rad / sqrt(s)

    def __post_init__(self):
        _check_non_negative(self)


@dataclass(frozen=True)
class BarometerParams:
    """Barometric altitude: white noise, a constant-ish bias with a slow random walk."""

    noise: float = 0.08  # m per sample
    bias_init: float = 0.2  # m
    bias_walk: float = 0.01  # m / sqrt(s)

    def __post_init__(self):
        _check_non_negative(self)


@dataclass(frozen=True)
class OdometryParams:
    """Visual-odometry body velocity, refreshed with each depth frame.

    Per-axis noise ``sigma = base + per_speed * |v| + per_depth * median_depth``.
    The reading drops out (``velocity_valid = 0``) when fewer than ``min_structure`` of
    the pixels have a return, or at random with ``dropout``.
    """

    base: float = 0.03  # m/s
    per_speed: float = 0.02  # (m/s) per (m/s)
    per_depth: float = 0.004  # (m/s) per m
    min_structure: float = 0.15  # fraction of pixels with a depth return
    dropout: float = 0.02  # probability per frame

    def __post_init__(self):
        _check_non_negative(self)


@dataclass(frozen=True)
class DepthParams:
    """Depth camera noise: ``sigma = per_depth_sq * d^2`` and missing pixels."""

    rate: float = 30.0  # Hz
    per_depth_sq: float = 0.004  # 1/m (sigma [m] = k d^2)
    missing: float = 0.02  # fraction of pixels without a return

    def __post_init__(self):
        _check_non_negative(self)
        if not 1.0 <= self.rate <= 240.0:
            raise ValueError(f"DepthParams.rate must be in [1, 240] Hz, got {self.rate!r}")


@dataclass(frozen=True)
class DetectorParams:
    """Target detector (stands in for YOLO) on the 320 x 240 detector image.

    Confidence ``c = visible * exp(-distance / range_scale) * exp(-|omega| / rate_scale)``
    (``visible``: unoccluded fraction of the target's sample points); a detection is
    reported when ``c >= min_confidence`` and it is not missed.
    """

    range_scale: float = 20.0  # m
    rate_scale: float = 4.0  # rad/s
    min_confidence: float = 0.15
    miss_rate: float = 0.05  # probability per frame of missing a visible target
    false_positive_rate: float = 0.01  # probability per frame of a spurious box
    box_noise: float = 1.5  # px
    depth_noise: float = 0.004  # sigma [m] = k d^2, 1/m (median depth over the box)

    def __post_init__(self):
        _check_non_negative(self)
        for name in ("miss_rate", "false_positive_rate", "min_confidence"):
            if getattr(self, name) > 1:
                raise ValueError(f"DetectorParams.{name} must be in [0, 1], got {getattr(self, name)!r}")


@dataclass(frozen=True)
class SensorParams:
    """All sensor data sheets together."""

    imu: ImuParams = ImuParams()
    attitude: AttitudeParams = AttitudeParams()
    barometer: BarometerParams = BarometerParams()
    odometry: OdometryParams = OdometryParams()
    depth: DepthParams = DepthParams()
    detector: DetectorParams = DetectorParams()

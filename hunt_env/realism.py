"""Field realism: sensor latency, command delay, a plant that differs from the model, wind,
the barometer's airspeed error and perception statistics.

``HuntEnv(realism=...)`` takes a preset name or a :class:`RealismParams`; the individual
knobs (the dataclass's fields) are environment keywords too and override the preset's
value (:func:`resolve`):

==================  ==============================================================
preset              meaning
==================  ==============================================================
``"ideal"``         no latency, no command delay, the simulated vehicle is exactly
                    the published :class:`~hunt_env.vehicle.VehicleParams` (the
                    default: no extra random draw, episodes as before)
``"field"``         :data:`FIELD`: tens of milliseconds on the camera streams, a few
                    on the flight controller's, a command delay, per episode a true
                    vehicle drawn around the published one and a wind with gusts,
                    the barometer's airspeed error, and burstier, coarser perception
==================  ==============================================================

Latency: the observation at time ``t`` holds each sensor's reading of the state at
``t - latency`` (the state between two control steps linearly interpolated, the
attitude normalised-linearly), so a latency shorter than one control period still
delays by exactly its value.  The camera streams (depth, visual odometry, detector)
keep their frame schedule: a frame due at ``t`` is the one captured at ``t - latency``
(rendered from that pose, with the target where it was), held until the next frame.
Before ``t = 0`` the state is the take-off hover.

Command delay: the motor commands (or, for ``ctbr`` and ``velocity``, the set-points of
the onboard rate loop, which itself acts on the current body rate) of the action given
at ``t`` reach the motors from ``t + command_delay`` on, rounded to the nearest physics
step; until the first action arrives the motors hold the take-off hover.

Mismatch: each relative half-width ``r`` draws a factor uniformly from
``[1 - r, 1 + r]`` once per episode (from the environment's ``np_random``, after the
scene and sensor seeds, and only when some half-width is non-zero): the true mass
(the inertia scales with it, the geometry is the published one), the thrust per
commanded newton, the motor time constants up and down (drawn independently: the
simulated motors may be asymmetric, the published model is a single symmetric lag),
the rotor yaw-torque ratio and the body drag (one factor for the three axes).
``env.unwrapped.published`` keeps the nominal values; the reset ``info["realism"]``
records the episode's draw and delays (:meth:`PlantParams.as_info`).

Wind (:mod:`hunt_env.wind`): per episode a mean wind, horizontal, of a speed drawn
uniformly in ``[0, max_wind_speed]`` and a direction drawn uniformly relative to the
take-off heading, plus Dryden gusts: one first-order shaping filter of white noise per
axis (along the mean wind, across it, vertical), integrated at the physics rate, of
horizontal standard deviation ``gust_intensity`` and the MIL-F-8785C low-altitude
vertical intensity and length scales at the task's loiter altitude
(:func:`hunt_env.wind.low_altitude_turbulence`).  The body drag acts on the airspeed
``v - wind``; nothing about the wind is published (the reset ``info["realism"]`` has the
mean wind and the gusts' parameters).

Barometer airspeed error: the barometric altitude reads ``-k |v_air|^2 / (2 g)`` off
(``k = barometer_airspeed_coefficient``: a positive ``k`` reads low, the static port
seeing a share ``k`` of the dynamic pressure), ``v_air`` the airspeed, wind and gusts
included (:class:`~hunt_env.sensors.barometer.Barometer`).

Perception statistics (:mod:`hunt_env.sensors.bursts`):

* the detector reports a box only when its shorter side is at least
  ``detector_min_box`` pixels of the 320 x 240 detector image (the task's acquisition,
  scored on ``info["target_confidence"]``, does not change);
* misses and false positives are two-state Markov chains, advanced once per detector
  frame, with the published per-frame rates as their long-run shares and mean burst
  lengths ``miss_burst_frames`` and ``false_positive_burst_frames`` (0: i.i.d. draws as
  in ``"ideal"``); a false-positive burst repeats one spurious box;
* visual odometry: with ``odometry_frame_average`` the velocity is the mean over the
  frame interval (the displacement between two frames over the interval, in the body
  frame of the newer); it is scaled by a per-episode factor drawn uniformly in
  ``[1 - r, 1 + r]`` (``r = odometry_scale_bias``); its dropout probability per frame
  grows with the body rate, ``p(w) = min(1, p0 (1 + g w^2))`` (``p0`` the published
  ``OdometryParams.dropout``, ``g = odometry_dropout_rate_gain``, ``w = |omega_B|``),
  and with ``odometry_dropout_burst_frames`` the dropouts come in bursts of that mean
  length ``L`` (longer where ``p(w) > L / (L + 1)`` needs it), with ``p(w)`` their
  long-run share; a dropped frame reads ``velocity_valid = 0``;
* with ``imu_noise_density`` the IMU's white noise is a density: the published
  per-sample sigmas hold at :data:`IMU_DENSITY_REFERENCE_RATE` and scale with
  ``sqrt(ctrl_freq / 50 Hz)`` (200 Hz: twice the sigma per sample).

These effects do not scale with ``noise_scale``.  Their random draws come from streams
of their own, derived from the episode's sensor seed (the wind's and the perception
statistics' apart), so that switching one effect off leaves every other draw as it was;
``"ideal"`` creates none of them.

Camera extrinsics: with ``camera_mismatch`` the true mount of the cameras (the depth
camera and the detector, one rigid mount) is rotated from the published one by a
rotation drawn per episode with the plant (each body-axis angle uniform in ``[-c, c]``):
frames are rendered and detected from the true mount, controllers read the published one.

Depth edges: with ``depth_edge_rate`` a share of the pixels at a depth discontinuity
returns an artefact, no return or a flying pixel between the two sides
(:mod:`hunt_env.sensors.depth_edges`, its own stream).  The image itself is the
rendered one at the observation's resolution; the policies' grids min-pool it further
(``FlattenHuntObservation``'s 12 x 16).

Not modelled: vibration, rolling shutter, motion blur.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from hunt_env.validation import check_choice, check_in_range
from hunt_env.vehicle import VehicleParams

__all__ = [
    "RealismParams",
    "DisturbanceBounds",
    "NO_DISTURBANCE",
    "IDEAL",
    "FIELD",
    "PRESETS",
    "KNOBS",
    "resolve",
    "PlantParams",
    "draw_plant",
    "command_delay_steps",
    "IMU_DENSITY_REFERENCE_RATE",
    "EFFECT_STREAMS",
    "effect_rng",
]

#: Largest latency or command delay a knob accepts [s].
MAX_DELAY = 0.5
#: Largest relative half-width of a mismatch draw (keeps every drawn value positive and
#: the vehicle able to hover).
MAX_MISMATCH = 0.5

_LATENCIES = (
    "depth_latency",
    "odometry_latency",
    "detector_latency",
    "imu_latency",
    "attitude_latency",
    "barometer_latency",
)
_MISMATCHES = ("mass_mismatch", "thrust_mismatch", "motor_tau_mismatch", "yaw_torque_mismatch", "drag_mismatch")
#: Knobs that are a mean burst length in frames: 0 (off: i.i.d.) or in ``[1, MAX_BURST]``.
_BURSTS = ("miss_burst_frames", "false_positive_burst_frames", "odometry_dropout_burst_frames")
_SWITCHES = ("odometry_frame_average", "imu_noise_density")
#: Knobs of the perception statistics that draw from their own per-episode stream.
_PERCEPTION_DRAWS = (*_BURSTS, "odometry_scale_bias")

#: Largest half-width of the camera mount's rotation error [rad] (about 11 deg).
MAX_CAMERA_MISMATCH = 0.2
#: Largest mean wind speed a draw may reach [m/s].
MAX_WIND_SPEED = 15.0
#: Largest horizontal gust standard deviation [m/s].
MAX_GUST_INTENSITY = 5.0
#: Largest mean burst length [frames].
MAX_BURST = 1000.0
#: Largest minimum detector box [px] (half the detector image's height).
MAX_MIN_BOX = 120.0
#: Control rate at which the published per-sample IMU sigmas hold when they are read as
#: densities (``imu_noise_density``) [Hz]: the default ``ctrl_freq``.
IMU_DENSITY_REFERENCE_RATE = 50.0


def _check_burst(name: str, value) -> float:
    """A mean burst length: 0 (off) or in ``[1, MAX_BURST]`` frames."""
    try:
        ok = float(value) == 0.0 or 1.0 <= float(value) <= MAX_BURST
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be 0 (off) or in [1, {MAX_BURST:g}] frames, got {value!r}")
    return float(value)


def _check_switch(name: str, value) -> bool:
    """An on/off knob: ``True``/``False`` (or 1/0)."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, float)) and value in (0, 1)):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r}")


@dataclass(frozen=True)
class RealismParams:
    """How far the simulation departs from the ideal, nominal-model one (SI units).

    :param depth_latency: depth image age when delivered [s].
    :param odometry_latency: visual-odometry velocity age [s].
    :param detector_latency: target detection age [s].
    :param imu_latency: gyro and accelerometer age [s].
    :param attitude_latency: flight-controller attitude age [s].
    :param barometer_latency: barometric altitude age [s].
    :param command_delay: from an action to the motors (link, flight controller, ESC)
        [s], rounded to the physics step.
    :param mass_mismatch: relative half-width of the true mass draw (0.1: +-10 %).
    :param thrust_mismatch: relative half-width of the thrust per commanded newton
        (the thrust constant; thrust-to-weight follows with the mass).
    :param motor_tau_mismatch: relative half-width of the motor time constants, up and
        down drawn independently.
    :param yaw_torque_mismatch: relative half-width of the rotor yaw-torque ratio
        ``kappa``.
    :param drag_mismatch: relative half-width of the body drag (one factor, three axes).
    :param max_wind_speed: largest mean wind speed [m/s]; each episode draws its speed
        uniformly in ``[0, max_wind_speed]``, horizontal, in a uniform direction.
    :param gust_intensity: horizontal standard deviation of the Dryden gusts [m/s]
        (along and across the mean wind; vertical and length scales from the
        low-altitude model).
    :param barometer_airspeed_coefficient: share ``k`` of the dynamic pressure the
        barometer reads: its altitude is off by ``-k |v_air|^2 / (2 g)`` [m], in
        ``[-1, 1]`` (positive reads low).
    :param detector_min_box: shortest box side the detector reports [px of the 320 x 240
        detector image]; 0: any box of at least a pixel, as in ``"ideal"``.
    :param miss_burst_frames: mean length of a burst of missed detections [frames];
        0: i.i.d. misses.
    :param false_positive_burst_frames: mean length of a false-positive burst [frames];
        0: i.i.d. false positives.
    :param odometry_frame_average: visual odometry reports the mean velocity over its
        frame interval instead of the velocity at the frame instant.
    :param odometry_scale_bias: relative half-width of the per-episode VO scale factor.
    :param odometry_dropout_rate_gain: ``g`` of the VO dropout probability
        ``p0 (1 + g |omega_B|^2)`` [s^2/rad^2]; 0: independent of the body rate.
    :param odometry_dropout_burst_frames: mean length of a VO dropout burst [frames];
        0: i.i.d. dropouts.
    :param imu_noise_density: the IMU white noise is a density (per-sample sigma
        ``~ sqrt(ctrl_freq)``, the published values at 50 Hz) instead of per sample.
    :param camera_mismatch: half-width of the true camera mount's rotation error about
        each body axis [rad] (one rigid mount: the depth camera and the detector turn
        together), drawn per episode with the plant.
    :param depth_edge_rate: share of the pixels at a depth discontinuity that return an
        artefact, half no return and half a flying pixel
        (:mod:`hunt_env.sensors.depth_edges`); 0: clean edges.
    """

    depth_latency: float = 0.0
    odometry_latency: float = 0.0
    detector_latency: float = 0.0
    imu_latency: float = 0.0
    attitude_latency: float = 0.0
    barometer_latency: float = 0.0
    command_delay: float = 0.0
    mass_mismatch: float = 0.0
    thrust_mismatch: float = 0.0
    motor_tau_mismatch: float = 0.0
    yaw_torque_mismatch: float = 0.0
    drag_mismatch: float = 0.0
    max_wind_speed: float = 0.0
    gust_intensity: float = 0.0
    barometer_airspeed_coefficient: float = 0.0
    detector_min_box: float = 0.0
    miss_burst_frames: float = 0.0
    false_positive_burst_frames: float = 0.0
    odometry_frame_average: bool = False
    odometry_scale_bias: float = 0.0
    odometry_dropout_rate_gain: float = 0.0
    odometry_dropout_burst_frames: float = 0.0
    imu_noise_density: bool = False
    camera_mismatch: float = 0.0
    depth_edge_rate: float = 0.0

    def __post_init__(self):
        def check(name, lo, hi, unit=""):
            object.__setattr__(self, name, check_in_range(name, getattr(self, name), lo, hi, unit=unit))

        for name in (*_LATENCIES, "command_delay"):
            check(name, 0.0, MAX_DELAY, "s")
        for name in (*_MISMATCHES, "odometry_scale_bias"):
            check(name, 0.0, MAX_MISMATCH)
        check("max_wind_speed", 0.0, MAX_WIND_SPEED, "m/s")
        check("gust_intensity", 0.0, MAX_GUST_INTENSITY, "m/s")
        check("barometer_airspeed_coefficient", -1.0, 1.0)
        check("detector_min_box", 0.0, MAX_MIN_BOX, "px")
        check("odometry_dropout_rate_gain", 0.0, 100.0, "s^2/rad^2")
        check("camera_mismatch", 0.0, MAX_CAMERA_MISMATCH, "rad")
        check("depth_edge_rate", 0.0, 1.0)
        for name in _BURSTS:
            object.__setattr__(self, name, _check_burst(name, getattr(self, name)))
        for name in _SWITCHES:
            object.__setattr__(self, name, _check_switch(name, getattr(self, name)))

    @property
    def latencies(self) -> dict[str, float]:
        """Latency per sensor stream [s], keyed ``depth``, ``odometry``, ``detector``,
        ``imu``, ``attitude``, ``barometer``."""
        return {name.removesuffix("_latency"): getattr(self, name) for name in _LATENCIES}

    @property
    def max_latency(self) -> float:
        """The largest sensor latency [s]."""
        return max(getattr(self, name) for name in _LATENCIES)

    @property
    def draws_plant(self) -> bool:
        """Whether an episode draws its true vehicle (some mismatch half-width > 0, the
        camera mount's included)."""
        return any(getattr(self, name) > 0.0 for name in (*_MISMATCHES, "camera_mismatch"))

    @property
    def blows(self) -> bool:
        """Whether an episode has wind (a mean wind or gusts)."""
        return self.max_wind_speed > 0.0 or self.gust_intensity > 0.0

    @property
    def draws_perception(self) -> bool:
        """Whether the perception statistics draw (a burst chain or the VO scale)."""
        return any(getattr(self, name) > 0.0 for name in _PERCEPTION_DRAWS)

    @property
    def bounds(self) -> DisturbanceBounds:
        """The ranges an episode's plant and wind are drawn from (what a flight computer
        may know of them: a data sheet's tolerances, a flight envelope's wind), never the
        draw itself."""
        return DisturbanceBounds(
            mass=self.mass_mismatch,
            thrust=self.thrust_mismatch,
            motor_tau=self.motor_tau_mismatch,
            drag=self.drag_mismatch,
            wind_speed=self.max_wind_speed,
            gust_intensity=self.gust_intensity,
        )

    def imu_noise_factor(self, ctrl_freq: float) -> float:
        """What multiplies the published per-sample IMU sigmas at ``ctrl_freq`` [Hz]:
        ``sqrt(ctrl_freq / 50)`` with ``imu_noise_density``, else exactly 1."""
        return math.sqrt(ctrl_freq / IMU_DENSITY_REFERENCE_RATE) if self.imu_noise_density else 1.0


@dataclass(frozen=True)
class DisturbanceBounds:
    """Published bounds of the plant's departure from the published vehicle and of the
    wind (:attr:`RealismParams.bounds`; all zero under ``"ideal"``).

    :param mass: relative half-width of the true mass.
    :param thrust: relative half-width of the thrust per commanded newton.
    :param motor_tau: relative half-width of the motor time constants (up and down).
    :param drag: relative half-width of the body drag.
    :param wind_speed: largest mean wind speed [m/s].
    :param gust_intensity: the gusts' horizontal standard deviation [m/s].
    """

    mass: float = 0.0
    thrust: float = 0.0
    motor_tau: float = 0.0
    drag: float = 0.0
    wind_speed: float = 0.0
    gust_intensity: float = 0.0

    def __post_init__(self):
        for name in ("mass", "thrust", "motor_tau", "drag"):
            check_in_range(f"DisturbanceBounds.{name}", getattr(self, name), 0.0, MAX_MISMATCH)
        check_in_range("DisturbanceBounds.wind_speed", self.wind_speed, 0.0, MAX_WIND_SPEED, unit="m/s")
        check_in_range("DisturbanceBounds.gust_intensity", self.gust_intensity, 0.0, MAX_GUST_INTENSITY, unit="m/s")

    @property
    def thrust_ratio_range(self) -> tuple[float, float]:
        """The range of the thrust per commanded newton over the published vehicle's, per
        unit mass: ``((1 - thrust) / (1 + mass), (1 + thrust) / (1 - mass))``."""
        return (1.0 - self.thrust) / (1.0 + self.mass), (1.0 + self.thrust) / (1.0 - self.mass)

    @property
    def any(self) -> bool:
        """Whether any bound is non-zero."""
        values = (self.mass, self.thrust, self.motor_tau, self.drag, self.wind_speed, self.gust_intensity)
        return any(v > 0.0 for v in values)


#: No mismatch, no wind.
NO_DISTURBANCE = DisturbanceBounds()

#: Today's simulation: no latency, no delay, plant = published model.
IDEAL = RealismParams()

#: Nominal field conditions.  Latencies: a depth stream with its USB transfer (and the
#: paper's 19 ms depth completion) about 40 ms, visual odometry one frame late (30 ms),
#: a detector pipeline 50 ms; IMU, attitude and barometer through the flight
#: controller's link 5 ms; link plus ESC 20 ms to the motors.  Per episode: mass
#: +-10 %, thrust constant +-8 %, motor time constants +-25 %, yaw-torque ratio +-15 %,
#: drag +-20 %.  Wind: a mean of 0-3 m/s (a light to gentle breeze) and gusts of
#: 0.5 m/s horizontal standard deviation.  The barometer reads 10 % of the dynamic
#: pressure (0.51 m low at 10 m/s, 0.13 m at 5 m/s; ArduPilot and PX4 calibrate such
#: errors of 0.5-1 m at 10 m/s away).  The detector needs a 6 px box (a mannequin at
#: about 14 m), misses in bursts of 6 frames and false positives in bursts of 4 (0.2 s
#: and 0.13 s at 30 Hz).  VO: mean velocity over the frame, +-3 % scale per episode,
#: dropouts in bursts of 4 frames, twice as likely at 2 rad/s and five times at 4 rad/s.
#: IMU noise as densities.  The camera mount off by up to 1 deg about each axis (an
#: uncalibrated mount), and half the pixels at a depth edge an artefact (stereo
#: matchers drop or mix them).
FIELD = RealismParams(
    depth_latency=0.040,
    odometry_latency=0.030,
    detector_latency=0.050,
    imu_latency=0.005,
    attitude_latency=0.005,
    barometer_latency=0.005,
    command_delay=0.020,
    mass_mismatch=0.10,
    thrust_mismatch=0.08,
    motor_tau_mismatch=0.25,
    yaw_torque_mismatch=0.15,
    drag_mismatch=0.20,
    max_wind_speed=3.0,
    gust_intensity=0.5,
    barometer_airspeed_coefficient=0.1,
    detector_min_box=6.0,
    miss_burst_frames=6.0,
    false_positive_burst_frames=4.0,
    odometry_frame_average=True,
    odometry_scale_bias=0.03,
    odometry_dropout_rate_gain=0.25,
    odometry_dropout_burst_frames=4.0,
    imu_noise_density=True,
    camera_mismatch=math.radians(1.0),
    depth_edge_rate=0.5,
)

#: The presets by name.
PRESETS: dict[str, RealismParams] = {"ideal": IDEAL, "field": FIELD}
#: The knobs: the fields of :class:`RealismParams`, each an environment keyword.
KNOBS: tuple[str, ...] = tuple(f.name for f in fields(RealismParams))


def resolve(realism: str | RealismParams = "ideal", **overrides) -> RealismParams:
    """The preset ``realism`` (a name of :data:`PRESETS` or a :class:`RealismParams`)
    with the non-None ``overrides`` (knobs of :data:`KNOBS`) applied, each checked.

    A ``ValueError`` names an unknown preset, an unknown knob or a value out of range.
    """
    unknown = sorted(set(overrides) - set(KNOBS))
    if unknown:
        raise ValueError(f"unknown realism knob(s) {unknown}; the knobs are {KNOBS}")
    if not isinstance(realism, RealismParams):
        realism = PRESETS[check_choice("realism", realism, tuple(PRESETS))]
    changes = {k: v for k, v in overrides.items() if v is not None}
    return replace(realism, **changes) if changes else realism


@dataclass(frozen=True)
class PlantParams:
    """The simulated vehicle's true values where they may differ from the published ones.

    :param mass: true mass [kg] (the inertia scales with it).
    :param thrust_scale: true thrust per commanded newton of thrust.
    :param motor_time_constant_up: lag of a rising motor [s].
    :param motor_time_constant_down: lag of a falling motor [s].
    :param rotor_drag_coefficient: true yaw torque per unit thrust ``kappa`` [m].
    :param body_drag: true linear drag along body x, y, z [N s/m].
    :param camera_rotation: the true camera mount's rotation from the published one, a
        rotation vector in body axes [rad] (zero: the published mount).
    """

    mass: float
    thrust_scale: float
    motor_time_constant_up: float
    motor_time_constant_down: float
    rotor_drag_coefficient: float
    body_drag: tuple[float, float, float]
    camera_rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def nominal(cls, vehicle: VehicleParams) -> PlantParams:
        """The plant that is exactly ``vehicle``."""
        tau = vehicle.motor_time_constant
        return cls(vehicle.mass, 1.0, tau, tau, vehicle.rotor_drag_coefficient, tuple(vehicle.body_drag))

    def vehicle(self, nominal: VehicleParams) -> VehicleParams:
        """``nominal`` with this plant's mass (so its inertia), drag and yaw-torque ratio;
        the thrust scale and the asymmetric lag have no field there."""
        return replace(
            nominal,
            mass=self.mass,
            rotor_drag_coefficient=self.rotor_drag_coefficient,
            body_drag=tuple(self.body_drag),
        )

    def hover_thrust(self, gravity: float) -> float:
        """True per-motor thrust that balances gravity [N]."""
        return self.mass * gravity / 4.0

    def thrust_to_weight(self, nominal: VehicleParams) -> float:
        """True full thrust over true weight."""
        return nominal.thrust_to_weight * self.thrust_scale * nominal.mass / self.mass

    def as_info(self, nominal: VehicleParams) -> dict[str, float | tuple[float, ...]]:
        """The plant as plain numbers, with the derived true thrust-to-weight."""
        return {
            "mass": self.mass,
            "thrust_scale": self.thrust_scale,
            "thrust_to_weight": self.thrust_to_weight(nominal),
            "motor_time_constant_up": self.motor_time_constant_up,
            "motor_time_constant_down": self.motor_time_constant_down,
            "rotor_drag_coefficient": self.rotor_drag_coefficient,
            "body_drag": tuple(self.body_drag),
            "camera_rotation": tuple(self.camera_rotation),
        }


def draw_plant(nominal: VehicleParams, realism: RealismParams, rng: np.random.Generator) -> PlantParams:
    """One episode's true vehicle around ``nominal``: six uniform factors drawn in a fixed
    order (mass, thrust, motor up, motor down, yaw torque, drag), each in ``[1 - r, 1 + r]``
    of its knob's half-width ``r`` (a zero half-width gives exactly 1), then the camera
    mount's rotation error about body x, y, z, each uniform in ``[-c, c]`` of
    ``camera_mismatch`` (drawn last, so the six factors do not depend on it)."""
    half = (
        realism.mass_mismatch,
        realism.thrust_mismatch,
        realism.motor_tau_mismatch,
        realism.motor_tau_mismatch,
        realism.yaw_torque_mismatch,
        realism.drag_mismatch,
    )
    m, k, up, down, kappa, drag = (float(rng.uniform(1.0 - r, 1.0 + r)) for r in half)
    c = realism.camera_mismatch
    camera_rotation = tuple(float(x) for x in rng.uniform(-c, c, 3)) if c > 0 else (0.0, 0.0, 0.0)
    tau = nominal.motor_time_constant
    return PlantParams(
        mass=nominal.mass * m,
        thrust_scale=k,
        motor_time_constant_up=tau * up,
        motor_time_constant_down=tau * down,
        rotor_drag_coefficient=nominal.rotor_drag_coefficient * kappa,
        body_drag=tuple(float(d) * drag for d in nominal.body_drag),
        camera_rotation=camera_rotation,
    )


#: The per-episode random streams of the effects that draw while an episode runs:
#: ``numpy.random.default_rng([sensor_seed, EFFECT_STREAMS[name]])``, apart from the
#: sensor noise's ``default_rng(sensor_seed)`` and from each other.
EFFECT_STREAMS: dict[str, int] = {
    "wind": 1,
    "miss": 2,
    "false_positive": 3,
    "odometry_scale": 4,
    "odometry_dropout": 5,
    "depth_edges": 6,
}


def effect_rng(sensor_seed: int, effect: str) -> np.random.Generator:
    """The episode's stream of ``effect`` (a key of :data:`EFFECT_STREAMS`)."""
    return np.random.default_rng([int(sensor_seed), EFFECT_STREAMS[effect]])


def command_delay_steps(realism: RealismParams, physics_freq: float) -> int:
    """The command delay in physics steps (nearest)."""
    return int(math.floor(realism.command_delay * physics_freq + 0.5))

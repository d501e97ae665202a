"""``HuntEnv``: the Gymnasium environment composing world, scene, sensors and task."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from hunt_env import actions
from hunt_env.camera import MOUNTS, CameraParams
from hunt_env.clearance import Clearance
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.frames import quat_from_yaw, rotz
from hunt_env.latency import CommandDelayLine, TruthHistory
from hunt_env.realism import (
    KNOBS,
    NO_DISTURBANCE,
    DisturbanceBounds,
    PlantParams,
    RealismParams,
    command_delay_steps,
    draw_plant,
    effect_rng,
    resolve,
)
from hunt_env.scenes.base import Obstacle, Scene, Target, TargetPath
from hunt_env.sensors.attitude import AttitudeSensor
from hunt_env.sensors.barometer import Barometer
from hunt_env.sensors.depth import DepthCamera
from hunt_env.sensors.depth_edges import edge_artefacts
from hunt_env.sensors.detector import TargetDetector, camera_pose
from hunt_env.sensors.imu import Imu
from hunt_env.sensors.odometry import VisualOdometry
from hunt_env.sensors.params import DetectorParams, SensorParams
from hunt_env.sensors.truth import Truth
from hunt_env.tasks import TASKS, TaskSpec, build_scene, check_setpoint, make_task, with_overrides
from hunt_env.validation import check_choice, check_in_range
from hunt_env.vehicle import VehicleParams
from hunt_env.wind import CALM_INFO, draw_wind
from hunt_env.world import World

__all__ = ["HuntEnv", "PublishedParams", "DEFAULT_CTRL_FREQ", "DEFAULT_DEPTH_RATE"]

_TILT_LIMIT = math.radians(85.0)
#: Below this height of the body centre [m] the vehicle is on the floor (a crash).
_FLOOR_HEIGHT = 0.05
#: The physics runs at the smallest multiple of the control rate at or above this [Hz].
_MIN_PHYSICS_FREQ = 240.0
#: The control rate [Hz] of an environment made without ``ctrl_freq``.
DEFAULT_CTRL_FREQ = 50.0
#: The depth / odometry / detector rate [Hz] of an environment made without ``depth_rate``.
DEFAULT_DEPTH_RATE = 30.0
_RENDERERS = ("tiny", "egl")
#: Keys of ``reset(options=...)``.
_RESET_OPTIONS = ("density", "scene", "speed")

#: The ``rgb_array`` chase view: its camera, and where it sits relative to the body:
#: ``_CHASE_BACK`` metres behind along the heading and ``_CHASE_UP`` above, looking at the
#: point ``_CHASE_AHEAD`` metres ahead of the body.
_CHASE_CAMERA = CameraParams(width=320, height=240, fov_h=math.radians(80), fov_v=math.radians(64), near=0.1, far=150.0)
_CHASE_BACK = 4.0
_CHASE_UP = 1.5
_CHASE_AHEAD = 3.0


class PublishedParams:
    """What a flight computer may know: vehicle, cameras, sensor data sheets, rates, task.

    Controllers are built from this (``HuntExpert.for_env(env)``), never from the world.
    """

    def __init__(self, vehicle, camera, detector_camera, sensors, ctrl_freq, depth_rate, action_type, task):
        self.vehicle: VehicleParams = vehicle
        self.camera: CameraParams = camera
        self.detector_camera: CameraParams = detector_camera
        self.sensors: SensorParams = sensors
        self.ctrl_freq: float = ctrl_freq
        self.depth_rate: float = depth_rate
        self.action_type: str = action_type
        self.task: TaskSpec = task
        self.depth_enabled: bool = True
        #: The pipeline's own timing, which a flight computer knows from its timestamps
        #: (set by the environment from its ``realism``; fixed for its life, never drawn):
        #: each sensor stream's latency [s] (``depth``, ``odometry``, ``detector``,
        #: ``imu``, ``attitude``, ``barometer``) and the command delay to the motors [s],
        #: as applied (rounded to physics steps).  All zero under ``"ideal"``.
        self.latencies: dict[str, float] = {}
        self.command_delay: float = 0.0
        #: The ranges the episode's plant and wind are drawn from (relative half-widths of
        #: mass, thrust, motor lag and drag; the wind's largest mean speed and its gusts'
        #: intensity), never the draw: a flight computer's data sheet and envelope.  All
        #: zero under ``"ideal"``.
        self.bounds: DisturbanceBounds = NO_DISTURBANCE

    def __repr__(self):
        return f"PublishedParams(task={self.task.name}, ctrl_freq={self.ctrl_freq}, action_type={self.action_type})"


def _rates(ctrl_freq, physics_freq) -> tuple[float, float, int]:
    """Checked control and physics rates [Hz] and the physics substeps per control step."""
    ctrl_freq = check_in_range("ctrl_freq", ctrl_freq, 10.0, 500.0)
    if physics_freq is None:  # smallest multiple of the control rate at or above 240 Hz
        physics_freq = ctrl_freq * math.ceil(_MIN_PHYSICS_FREQ / ctrl_freq - 1e-9)
    physics_freq = check_in_range("physics_freq", physics_freq, _MIN_PHYSICS_FREQ, 2000.0)
    ratio = physics_freq / ctrl_freq
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"physics_freq ({physics_freq:g} Hz) must be an integer multiple of ctrl_freq ({ctrl_freq:g} Hz)"
        )
    return ctrl_freq, physics_freq, int(round(ratio))


def _depth_size(depth_resolution) -> tuple[int, int]:
    """Checked ``(width, height)`` of the depth image [px]."""
    if not (isinstance(depth_resolution, (tuple, list)) and len(depth_resolution) == 2):
        raise ValueError(f"depth_resolution must be (width, height), got {depth_resolution!r}")
    w = check_in_range("depth_resolution width", depth_resolution[0], 16, 320, int)
    h = check_in_range("depth_resolution height", depth_resolution[1], 12, 240, int)
    return w, h


def _task_spec(task: str, camera_mount, density, **setpoints) -> TaskSpec:
    """The registered task ``task`` with the keyword overrides (checked) applied."""
    return _overridden(TASKS[task], density, camera_mount=camera_mount, **setpoints)


def _overridden(base: TaskSpec, density, camera_mount=None, **setpoints) -> TaskSpec:
    """``base`` with the non-None overrides applied, checked as the constructor's keywords
    (the constructor, :meth:`HuntEnv.set_curriculum` and the reset options share it)."""
    if density is not None:
        density = check_in_range("density", density, 1e-3, 1.0)
    setpoints = {k: check_setpoint(k, v) for k, v in setpoints.items() if v is not None}
    scene_options = dict(base.scene_options)
    if density is not None:
        if base.scene != "forest":
            raise ValueError(f"density applies to forest tasks only, {base.name} has a {base.scene} scene")
        scene_options["density"] = density
    return with_overrides(base, camera_mount=camera_mount, scene_options=scene_options, **setpoints)


def _detector_params(miss_rate, false_positive_rate) -> DetectorParams:
    rates = {"miss_rate": miss_rate, "false_positive_rate": false_positive_rate}
    return DetectorParams(**{k: check_in_range(k, v, 0.0, 1.0) for k, v in rates.items() if v is not None})


def _check_realism_keywords(cls: str, realism_overrides: dict) -> None:
    """Every keyword past the named ones must be a realism knob (a field of
    :class:`~hunt_env.realism.RealismParams`); a ``TypeError``, as for any unexpected
    keyword argument, names the others and lists the knobs."""
    unknown = sorted(set(realism_overrides) - set(KNOBS))
    if unknown:
        raise TypeError(
            f"{cls}() got unexpected keyword argument(s) {unknown}; besides its named arguments it takes "
            f"the realism knobs, the fields of hunt_env.realism.RealismParams: {', '.join(KNOBS)}"
        )


def _world_offset(world_offset) -> tuple[float, float, float]:
    """Checked ``(dx [m], dy [m], dyaw [rad])``.  A test hook: the whole scene and the
    take-off pose are rigidly translated and rotated; observations must not change
    (nothing global reaches them)."""
    if len(world_offset) != 3:
        raise ValueError(f"world_offset must be (dx, dy, dyaw), got {world_offset!r}")
    return tuple(float(v) for v in world_offset)


def _observation_space(camera: CameraParams, depth: bool) -> spaces.Dict:
    """The Dict observation space (see the environments' documentation)."""
    obs = {
        "attitude": spaces.Box(-1.0, 1.0, (4,), np.float32),
        "gyro": spaces.Box(-50.0, 50.0, (3,), np.float32),
        "accel": spaces.Box(-200.0, 200.0, (3,), np.float32),
        "altitude": spaces.Box(-20.0, 200.0, (1,), np.float32),
        "velocity": spaces.Box(-50.0, 50.0, (3,), np.float32),
        "velocity_valid": spaces.Box(0.0, 1.0, (1,), np.float32),
    }
    if depth:
        obs["depth"] = spaces.Box(0.0, camera.far, (camera.height, camera.width), np.float32)
    W_det, H_det = DETECTOR_IMAGE_SIZE
    obs["detection"] = spaces.Box(
        np.zeros(7, np.float32),
        np.array([1, 1, W_det, H_det, W_det, H_det, 100.0], np.float32),
        dtype=np.float32,
    )
    obs["command"] = spaces.Box(0.0, 100.0, (4,), np.float32)
    return spaces.Dict(obs)


class HuntEnv(gym.Env):
    """Base class of the ``Hunt*-v0`` environments (see each subclass's documentation)."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 25}

    def __init__(
        self,
        task: str = "HuntForest-v0",
        ctrl_freq: float = DEFAULT_CTRL_FREQ,
        physics_freq: float | None = None,
        action_type: str = "thrusts",
        depth: bool = True,
        depth_resolution: tuple[int, int] = (64, 48),
        depth_rate: float = DEFAULT_DEPTH_RATE,
        camera_mount: str | None = None,
        noise_scale: float = 1.0,
        speed: float | None = None,
        altitude: float | None = None,
        density: float | None = None,
        time_limit: float | None = None,
        hold_time: float | None = None,
        miss_rate: float | None = None,
        false_positive_rate: float | None = None,
        render_mode: str | None = None,
        renderer: str = "tiny",
        vehicle: VehicleParams | None = None,
        world_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        realism: str | RealismParams = "ideal",
        **realism_overrides: float | bool | None,
    ):
        """The environment flying ``task`` (an id of ``hunt_env.ENV_IDS``); every keyword is
        documented in the Arguments section of the ``Hunt*-v0`` environments
        (``help(hunt_env.envs.HuntForestEnv)``).

        :param realism: a preset of :data:`hunt_env.realism.PRESETS` (``"ideal"``,
            ``"field"``) or a :class:`~hunt_env.realism.RealismParams`.
        :param realism_overrides: fields of :class:`~hunt_env.realism.RealismParams`
            overriding the preset's value (``None``: the preset's), e.g.
            ``gym.make("HuntForest-v0", realism="field", command_delay=0.03)``; resolved
            by :func:`hunt_env.realism.resolve`, each value checked (a ``ValueError`` names
            the field).  Any other keyword raises ``TypeError`` naming it.
        """
        _check_realism_keywords(type(self).__name__, realism_overrides)
        check_choice("task", task, tuple(TASKS))
        ctrl_freq, physics_freq, self.substeps = _rates(ctrl_freq, physics_freq)
        if renderer not in _RENDERERS:
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {renderer!r}")
        self._action = actions.action_type(action_type)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if camera_mount is not None:
            check_choice("camera_mount", camera_mount, tuple(MOUNTS))
        w, h = _depth_size(depth_resolution)
        depth_rate = check_in_range("depth_rate", depth_rate, 1.0, ctrl_freq)
        noise_scale = check_in_range("noise_scale", noise_scale, 0.0, 10.0)
        #: Latency, command delay, mismatch, wind and perception statistics
        #: (:mod:`hunt_env.realism`), fixed for the environment's life; ``plant`` is the
        #: episode's true vehicle and ``wind`` its wind (never published).
        self.realism = resolve(realism, **realism_overrides)
        self.spec_task = _task_spec(
            task, camera_mount, density, speed=speed, altitude=altitude, time_limit=time_limit, hold_time=hold_time
        )
        # The task as made (what set_curriculum's None restores) and the one the next
        # episode flies unless its reset options say otherwise.
        self._made_task = self._curriculum_task = self.spec_task
        sensors = SensorParams(detector=_detector_params(miss_rate, false_positive_rate))
        self._offset = _world_offset(world_offset)

        self.vehicle = vehicle if vehicle is not None else VehicleParams()
        self.camera = CameraParams(width=w, height=h, pitch=MOUNTS[self.spec_task.camera_mount])
        self.detector_camera = self.camera.scaled(*DETECTOR_IMAGE_SIZE)
        self.ctrl_freq, self.physics_freq = ctrl_freq, physics_freq
        self.ctrl_dt = 1.0 / ctrl_freq
        self.depth_enabled = bool(depth)
        self.depth_rate = depth_rate
        self.action_type = action_type
        self.noise_scale = noise_scale
        self.render_mode = render_mode
        self.published = PublishedParams(
            self.vehicle, self.camera, self.detector_camera, sensors, ctrl_freq, depth_rate, action_type, self.spec_task
        )
        self.published.depth_enabled = self.depth_enabled
        self._make_sensors(sensors, noise_scale)
        self.task = make_task(self.spec_task, self.ctrl_dt)
        self._make_spaces()
        self.world = World(self.vehicle, physics_freq, gui=(render_mode == "human"), renderer=renderer)
        self._init_episode_state()
        self._make_delay_lines()

    def _make_spaces(self) -> None:
        """The action and observation spaces, and the bounds observations are clipped to."""
        self.action_space = self._action.space()
        self.observation_space = _observation_space(self.camera, self.depth_enabled)
        self._obs_bounds = {k: (s.low, s.high) for k, s in self.observation_space.spaces.items()}

    def _init_episode_state(self) -> None:
        """What each :meth:`reset` draws anew, as it stands before the first one."""
        self._sensor_rng = np.random.default_rng()
        self.scene = None
        self.plant = PlantParams.nominal(self.vehicle)
        self._R_mount = None  # the true camera mount's rotation from the published one
        self._edge_rng = None  # the depth edge artefacts' stream while they are on
        self.wind = None  # a hunt_env.wind.Wind while an episode has wind

    def _make_delay_lines(self) -> None:
        """The pipeline's timing from ``realism``: the truth history the delayed sensor
        streams read and the command delay line (each only where a delay is set: the
        ideal path runs as it always did), published in ``published.latencies`` and
        ``published.command_delay``."""
        self._latency = self.realism.latencies
        # The VO frame average reads the truth a frame interval before its frame.
        self._frame_interval = 1.0 / self.depth_rate
        horizon = self.realism.max_latency + (self._frame_interval if self.realism.odometry_frame_average else 0.0)
        self._history = TruthHistory(self.ctrl_dt, horizon) if horizon > 0 else None
        delay_steps = command_delay_steps(self.realism, self.physics_freq)
        self._commands = CommandDelayLine(delay_steps) if delay_steps > 0 else None
        self._command_delay = delay_steps / self.physics_freq
        self.published.latencies = dict(self._latency)
        self.published.command_delay = self._command_delay
        self.published.bounds = self.realism.bounds

    def _make_sensors(self, sensors: SensorParams, noise_scale: float) -> None:
        r, g = self.realism, self.vehicle.gravity
        self.imu = Imu(sensors.imu, noise_scale, g, r.imu_noise_factor(self.ctrl_freq))
        self.attitude_sensor = AttitudeSensor(sensors.attitude, noise_scale)
        self.barometer = Barometer(sensors.barometer, noise_scale, r.barometer_airspeed_coefficient, g)
        self.odometry = VisualOdometry(
            sensors.odometry,
            noise_scale,
            scale_bias=r.odometry_scale_bias,
            dropout_rate_gain=r.odometry_dropout_rate_gain,
            dropout_burst_frames=r.odometry_dropout_burst_frames,
        )
        self.depth_camera = DepthCamera(self.camera, sensors.depth, noise_scale)
        self.detector = TargetDetector(
            self.detector_camera,
            sensors.detector,
            noise_scale,
            min_box=r.detector_min_box,
            miss_burst_frames=r.miss_burst_frames,
            false_positive_burst_frames=r.false_positive_burst_frames,
        )

    # ------------------------------------------------------------------ helpers
    def _transform_scene(self, scene):
        dx, dy, dyaw = self._offset
        if dx == dy == dyaw == 0.0:
            return scene
        R = rotz(dyaw)
        off = np.array([dx, dy, 0.0])

        def tf(p):
            return tuple(R @ np.asarray(p, float) + off)

        obstacles = tuple(Obstacle(o.kind, tf(o.position), o.size, o.yaw + dyaw) for o in scene.obstacles)
        target = None
        if scene.target is not None:
            path = scene.target.path
            target = Target(scene.target.kind, TargetPath(path.times, path.positions @ R.T + off, path.yaws + dyaw))
        x0, x1, y0, y1 = scene.bounds
        corners = np.array([[x0, y0, 0], [x1, y0, 0], [x0, y1, 0], [x1, y1, 0]]) @ R.T + off
        bounds = (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())
        return replace(
            scene,
            obstacles=obstacles,
            target=target,
            start=tf(scene.start),
            start_yaw=scene.start_yaw + dyaw,
            bounds=bounds,
        )

    def _truth(self, st, a_W) -> Truth:
        wind_W = None if self.wind is None else np.array(self.wind.current_W)
        return Truth(self.t, st.p_WB, st.q_WB, st.v_WB, st.omega_B, a_W, self.scene.start_yaw, st.R_WB, wind_W)

    def _target_pose(self, t: float | None = None):
        """The target's position in W and yaw at ``t`` (default: now)."""
        if self.scene.target is None:
            return None, 0.0
        path = self.scene.target.path
        t = self.t if t is None else t
        return path.position(t), path.yaw(t)

    def _delayed(self, stream: str, truth: Truth) -> Truth:
        """What sensor ``stream`` reads now: the truth its latency ago."""
        latency = self._latency[stream]
        return truth if latency == 0.0 else self._history.at(latency)

    def _move_target_to(self, t: float) -> None:
        """Put the target body where it was at ``t`` (a delayed frame sees it there); a
        stationary target stays where it is."""
        target = self.scene.target
        if target is not None and t != self._target_time and len(target.path.times) > 1:
            self.world.move_target(*self._target_pose(t))
            self._target_time = t

    def _camera_pose(self, camera, st: Truth) -> tuple[np.ndarray, np.ndarray]:
        """``(p_WC, R_WC)`` of ``camera`` on the true mount (the published one rotated by
        the episode's ``plant.camera_rotation``)."""
        if self._R_mount is None:
            return camera_pose(camera, st.p_WB, st.R_WB)
        return st.p_WB + st.R_WB @ np.asarray(camera.p_BC), st.R_WB @ self._R_mount @ camera.R_BC

    def _frame(self, now: Truth) -> None:
        """Depth, visual odometry and detection: refreshed at ``depth_rate``, each stream
        captured its latency ago."""
        rng = self._sensor_rng
        st = self._delayed("depth", now)
        self._move_target_to(st.t)
        p_WC, R_WC = self._camera_pose(self.camera, st)
        if self.depth_enabled:
            clean = self.world.render_depth(self.camera, p_WC, R_WC)
            self._depth = self.depth_camera.read(clean, rng)
            if self._edge_rng is not None:
                rate = self.realism.depth_edge_rate
                self._depth = edge_artefacts(self._depth, clean, self.camera.far, rate, self._edge_rng)
            valid = clean > 0
            structure = float(valid.mean())
            median_depth = float(np.median(clean[valid])) if structure > 0 else self.camera.far
        else:
            # Ground-plane proxy of the view's structure: is the ground within range?
            R_BC = self.camera.R_BC if self._R_mount is None else self._R_mount @ self.camera.R_BC
            z_C = st.R_WB @ R_BC[:, 2]
            down = -z_C[2] + math.sin(0.5 * self.camera.fov_v)
            ground_range = st.p_WB[2] / down if down > 1e-3 else np.inf
            structure = 0.5 if ground_range <= self.camera.far else 0.0
            median_depth = min(ground_range, self.camera.far)
        st = self._delayed("odometry", now)
        # the mean over the frame interval: from the truth one interval before this frame's
        earlier = (
            self._history.at(self._latency["odometry"] + self._frame_interval)
            if self.realism.odometry_frame_average
            else None
        )
        velocity, valid_vo = self.odometry.read(st, structure, median_depth, rng, earlier, self._frame_interval)
        if valid_vo:  # a dropout keeps the last good estimate; velocity_valid says it is stale
            self._velocity = velocity
        self._velocity_valid = 1.0 if valid_vo else 0.0
        st = self._delayed("detector", now)
        target_p, target_yaw = self._target_pose(st.t)
        self._move_target_to(st.t)
        he = self.scene.target.half_extents if self.scene.target is not None else None
        p_WD, R_WD = self._camera_pose(self.detector_camera, st)
        box, visible = self.detector.measure(
            p_WD, R_WD, target_p, target_yaw, he, self.world.target_body, self.world.first_hits
        )
        self._move_target_to(now.t)
        self._detection = self.detector.read(box, visible, st.omega_B, rng)
        params = self.detector.params
        self._target_confidence = (
            visible
            * math.exp(-box[4] / params.range_scale)
            * math.exp(-float(np.linalg.norm(st.omega_B)) / params.rate_scale)
            if visible > 0
            else 0.0
        )

    def _observe(self, st) -> dict[str, np.ndarray]:
        rng = self._sensor_rng
        truth = self._truth(st, self._a_W)
        if self._history is not None:
            self._history.push(truth)
        accel, gyro = self.imu.read(self._delayed("imu", truth), self.ctrl_dt, rng)
        q_RB = self.attitude_sensor.read(self._delayed("attitude", truth), self.ctrl_dt, rng)
        alt = self.barometer.read(self._delayed("barometer", truth), self.ctrl_dt, rng)
        if self.t + 1e-9 >= self._next_frame:
            self._frame(truth)
            self._next_frame += 1.0 / self.depth_rate
            fresh = True
        else:
            fresh = False
        obs = {
            "attitude": q_RB,
            "gyro": gyro,
            "accel": accel,
            "altitude": np.array([alt]),
            "velocity": self._velocity,
            "velocity_valid": np.array([self._velocity_valid if fresh else 0.0]),
        }
        if self.depth_enabled:
            obs["depth"] = self._depth
        obs["detection"] = self._detection if fresh else self._held_detection()
        obs["command"] = self.spec_task.command
        out = {}
        for k, v in obs.items():
            lo, hi = self._obs_bounds[k]
            out[k] = np.minimum(np.maximum(np.asarray(v, dtype=np.float32), lo), hi)
        self._last_obs = out  # what the onboard velocity controller of the next step reads
        return out

    def _held_detection(self) -> np.ndarray:
        # Between detector frames the last detection is repeated: a detector output is a
        # state of the perception stack, not an event.
        return self._detection

    def _info(self, st, outcome=None) -> dict[str, Any]:
        target_p, _ = self._target_pose()
        return {
            "t": self.t,
            "p_W": st.p_WB.copy(),
            "v_W": st.v_WB.copy(),
            "q_W": st.q_WB.copy(),
            "omega_B": st.omega_B.copy(),
            "a_W": self._a_W.copy(),
            "target_p_W": None if target_p is None else target_p.copy(),
            "target_v_W": None if self.scene.target is None else self.scene.target.path.velocity(self.t),
            "nearest_obstacle": self._clearance.nearest(st.p_WB),
            "collision": self._collided,
            "is_success": bool(outcome.success) if outcome is not None else False,
            "phase": self.task.phase,
            "termination": None if outcome is None else outcome.reason,
            "target_confidence": self._target_confidence,
            "motor_thrust": self.world.motor_thrust.copy(),
            "start_yaw": self.scene.start_yaw,
            "start_p_W": np.asarray(self.scene.start, dtype=float),
        }

    def _use_task(self, spec: TaskSpec) -> None:
        """Fly ``spec`` from now on: the task spec, the published task, the scorer."""
        self.spec_task = spec
        self.published.task = spec
        self.task = make_task(spec, self.ctrl_dt)

    # ------------------------------------------------------------------ curriculum
    def set_curriculum(self, speed: float | None = None, density: float | None = None) -> TaskSpec:
        """Commanded loiter speed [m/s] and forest density [trees/m^2] of every episode
        from the next ``reset`` on (sticky until the next call; the episode in flight
        keeps its task).

        ``None`` restores the value the environment was made with.  The values are
        checked as the constructor's ``speed`` and ``density`` keywords (``density``:
        forest tasks only).  The ``command`` observation, the reward's speed, the scene
        generator, ``spec_task`` and ``published.task`` all follow; a controller that
        copied ``published.task`` when it was built keeps the old one.  Training calls it
        on every environment of a VecEnv with ``venv.env_method("set_curriculum", ...)``
        (:mod:`train.curriculum`).

        :return: the task spec the next episode flies (without reset options).
        """
        self._curriculum_task = _overridden(self._made_task, density, speed=speed)
        return self._curriculum_task

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Re-generate the scene from the seed (bodies are moved, not re-created).

        Options (all optional):

        * ``"scene"``: a hand-made :class:`hunt_env.scenes.base.Scene` flown instead of
          the generated one;
        * ``"speed"`` [m/s], ``"density"`` [trees/m^2, forest tasks]: this episode's
          commanded loiter speed and forest density, checked as the constructor's
          keywords, over the task of :meth:`set_curriculum` (for this episode only; the
          next reset without them flies that task again).  ``density`` cannot apply to a
          hand-made ``"scene"``.

        Without options or :meth:`set_curriculum`, an episode is the task made, draw for draw.
        """
        super().reset(seed=seed)
        scene_seed, sensor_seed = self.np_random.integers(0, 2**63 - 1, size=2)
        options = options or {}
        unknown = set(options) - set(_RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; supported: {sorted(_RESET_OPTIONS)}")
        if options.get("density") is not None and "scene" in options:
            raise ValueError("options['density'] sets the generated forest; it cannot apply to a hand-made 'scene'")
        spec = self._curriculum_task
        if options.get("speed") is not None or options.get("density") is not None:
            spec = _overridden(spec, options.get("density"), speed=options.get("speed"))
        if spec != self.spec_task:
            self._use_task(spec)
        if "scene" in options:  # a hand-made hunt_env.scenes.Scene (tests, custom layouts)
            scene = options["scene"]
            if not isinstance(scene, Scene):
                raise ValueError(f"options['scene'] must be a hunt_env.scenes.base.Scene, got {type(scene).__name__}")
        else:
            scene = build_scene(self.spec_task, np.random.default_rng(int(scene_seed)))
        self.scene = self._transform_scene(scene)
        self._sensor_rng = np.random.default_rng(int(sensor_seed))
        if self.realism.draws_plant:  # after the scene and sensor seeds: those stay the ideal ones
            plant_seed = int(self.np_random.integers(0, 2**63 - 1))
            self.plant = draw_plant(self.vehicle, self.realism, np.random.default_rng(plant_seed))
            self.world.set_plant(self.plant)
        rot = self.plant.camera_rotation
        self._R_mount = Rotation.from_rotvec(rot).as_matrix() if any(rot) else None
        # Wind and perception statistics draw from streams of their own (derived from the
        # sensor seed, nothing drawn from np_random): one effect off leaves the others'.
        self._start_effects(int(sensor_seed))
        self.world.build(self.scene)
        self._target_time = 0.0
        self._clearance = Clearance(self.scene)
        q0 = quat_from_yaw(self.scene.start_yaw)
        self.world.reset_vehicle(self.scene.start, q0)
        if self._commands is not None:  # the motors hold the take-off hover until the first action arrives
            self._commands.reset((np.full(4, self.world.hover_thrust / self.plant.thrust_scale), None))
        if self._history is not None:
            self._history.clear()
        for sensor in (self.imu, self.attitude_sensor, self.barometer, self.odometry, self.depth_camera, self.detector):
            sensor.reset(self._sensor_rng)
        self.task.reset(self.scene, self.scene.start_yaw)
        self.t = 0.0
        self._next_frame = 0.0
        self._a_W = np.zeros(3)
        self._collided = False
        self._velocity = np.zeros(3)
        self._velocity_valid = 0.0
        self._depth = np.zeros((self.camera.height, self.camera.width), np.float32)
        self._detection = np.zeros(7, np.float32)
        self._target_confidence = 0.0
        st = self.world.state()
        self._state = st
        obs = self._observe(st)
        info = self._info(st)
        info["realism"] = self._realism_info()
        return obs, info

    def _start_effects(self, sensor_seed: int) -> None:
        """The episode's wind and perception statistics, each on its own stream, only
        where its knob is on (``"ideal"`` creates none)."""
        r = self.realism

        def stream(on, effect):
            return effect_rng(sensor_seed, effect) if on else None

        self.wind = None
        if r.blows:
            spec = self.spec_task
            dt = 1.0 / self.physics_freq
            self.wind = draw_wind(r, spec.altitude, spec.speed, self.scene.start_yaw, dt, stream(True, "wind"))
        self.detector.reset_statistics(
            stream(r.miss_burst_frames > 0, "miss"), stream(r.false_positive_burst_frames > 0, "false_positive")
        )
        self.odometry.reset_statistics(
            stream(r.odometry_scale_bias > 0, "odometry_scale"),
            stream(r.odometry_dropout_burst_frames > 0, "odometry_dropout"),
        )
        self._edge_rng = stream(r.depth_edge_rate > 0, "depth_edges")

    def _realism_info(self) -> dict[str, float | tuple[float, ...]]:
        """The episode's delays [s] (the command delay as applied, in physics steps), true
        vehicle (:meth:`hunt_env.realism.PlantParams.as_info`), wind
        (:meth:`hunt_env.wind.Wind.as_info`: mean wind in W, its speed, gust sigmas and
        correlation times along, across the mean wind and up) and VO scale factor."""
        out: dict[str, float | tuple[float, ...]] = {f"{k}_latency": v for k, v in self._latency.items()}
        out["command_delay"] = self._command_delay
        out.update(self.plant.as_info(self.vehicle))
        out.update(CALM_INFO if self.wind is None else self.wind.as_info())
        out["odometry_scale"] = self.odometry.scale_factor
        return out

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {np.shape(action)}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise ValueError(f"action[{int(bad[0])}] is {a[bad[0]]!r}; actions must be finite")
        a = np.clip(a, -1.0, 1.0)
        f_cmd, rate_loop = self._action.motor_commands(self.vehicle, a, self._last_obs)
        v_prev = self._state.v_WB
        touched = False
        commands, wind = self._commands, self.wind
        if commands is None and wind is None:
            for _ in range(self.substeps):
                touched |= self.world.step(f_cmd, rate_loop)
        else:  # each physics step applies what was commanded command_delay ago, in its wind
            for _ in range(self.substeps):
                f, loop = (f_cmd, rate_loop) if commands is None else commands.push((f_cmd, rate_loop))
                touched |= self.world.step(f, loop, None if wind is None else wind.step())
        self.t += self.ctrl_dt
        target_p, target_yaw = self._target_pose()
        if target_p is not None:
            self.world.move_target(target_p, target_yaw)
            self._target_time = self.t
        st = self.world.state()
        self._a_W = (st.v_WB - v_prev) / self.ctrl_dt
        self._state = st
        self._collided = touched
        obs = self._observe(st)

        reason = self._crash_reason(st, touched)
        if reason is not None:
            outcome = self.task.crash()
            outcome.reason = reason
            if reason == "floor":
                self._collided = True
        else:
            outcome = self.task.step(self.t, st.p_WB, st.v_WB, self._a_W, target_p, self._target_confidence)
        truncated = (not outcome.terminated) and self.t >= self.spec_task.time_limit - 1e-9
        if truncated:
            outcome.reason = "timeout"
        info = self._info(st, outcome)
        return obs, float(outcome.reward), bool(outcome.terminated), bool(truncated), info

    def _crash_reason(self, st, touched: bool) -> str | None:
        """``"floor"``, ``"collision"``, ``"flip"``, ``"out_of_bounds"`` or ``None``."""
        x0, x1, y0, y1 = self.scene.bounds
        if touched:
            return "floor" if self.world.ground in self.world.contact_bodies() else "collision"
        if st.R_WB[2, 2] < math.cos(_TILT_LIMIT):
            return "flip"
        if st.p_WB[2] < _FLOOR_HEIGHT:
            return "floor"
        if not (x0 <= st.p_WB[0] <= x1 and y0 <= st.p_WB[1] <= y1) or st.p_WB[2] > self.scene.ceiling:
            return "out_of_bounds"
        return None

    def render(self):
        if self.render_mode != "rgb_array" or self.scene is None:
            return None
        st = self._state
        yaw = math.atan2(st.R_WB[1, 0], st.R_WB[0, 0])
        back = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        p_cam = st.p_WB - _CHASE_BACK * back + np.array([0.0, 0.0, _CHASE_UP])
        z_C = st.p_WB + _CHASE_AHEAD * back - p_cam
        z_C /= np.linalg.norm(z_C)
        x_C = np.cross(z_C, [0.0, 0.0, 1.0])
        x_C /= np.linalg.norm(x_C)
        y_C = np.cross(z_C, x_C)
        return self.world.render_rgb(_CHASE_CAMERA, p_cam, np.column_stack([x_C, y_C, z_C]))

    def close(self):
        if getattr(self, "world", None) is not None:
            self.world.close()
            self.world = None

"""``HuntExpert``: the paper's loop, flown from the onboard observation only.

Each control cycle (paper, Methodology)::

    observation -> loiter UKF (accel + gyro; baro, VO, attitude updates)
                -> tracking UKF (gyro; detection updates), trace(P) -> mode switch
    mode LOITER : R_t anchored to gravity and the take-off heading;
                  reference = loiter_reference(altitude, speed, heading)
                  heading   = take-off heading biased toward low-confidence detections,
                              or the free-space heading (``heading="free_space"``)
    mode TRACK  : R_t re-anchored on the target every cycle;
                  reference = track_reference(d_xy, d_z, look-at heading), the standoff
                              d_xy behind the target along its estimated path
                              (``standoff="path"``; the paper's radial one: ``"radial"``)
    depth frame -> point cloud in R_t -> K points of least time-to-collision
    NMPC-CBF(x_0 = UKF state, rolled over the published latency and command delay,
             reference, K points) -> four motor thrusts

Where this departs from the paper, the paper's choice stays one setting away
(``docs/expert.md``): the NMPC bounds the attitude softly (45 deg, 20 deg while
tracking) and uses the barrier rate 5 (:data:`EXPERT_NMPC`; the paper's NMPC:
``nmpc=NmpcConfig(), track_tilt_limit=None``); the tracking standoff follows the target's
path (``standoff="radial"``: the paper's); the approach to the standoff is rolled out at
a bounded, ramped speed.

Obstacle points are refreshed at the depth rate; between frames they are kept as
offsets from the body in R's axes and moved by the visual-odometry velocity, so they
stay valid in both modes (in tracking, R_t's origin moves with the target, the trees do
not).  On each switch the NMPC's warm start is dropped and the filters are
re-initialised with the new frame, as the paper says.

Faults never raise during a rollout: NaN or missing observation entries are dropouts;
a failed or slow QP falls back to the previous plan shifted in time (``fallback="shift"``
while it lasts), then to a brake-and-hover command from the cascade controller
(``fallback="brake"``); each is counted in :attr:`HuntExpert.stats`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from controllers.cascade import CascadeConfig, CascadeController
from controllers.hunt.delay import DelayPredictor
from controllers.hunt.model import OMEGA_B, P_RB, V_RB
from controllers.hunt.nmpc import NmpcCbf, NmpcConfig
from controllers.hunt.obstacles import depth_to_points_R, select_obstacles_by_ttc
from controllers.hunt.plan_following import PlanFollowing
from controllers.hunt.references import (
    detection_biased_heading,
    free_space_heading,
    loiter_reference,
    path_standoff,
    track_heading,
    track_reference,
)
from controllers.hunt.switching import Mode, ModeSwitch
from controllers.hunt.ukf import LoiterUKF, TrackingUKF, UKFConfig
from hunt_env.actions import ACTIONS
from hunt_env.contract import DETECTION_FIELDS
from hunt_env.frames import quat_rotate, quat_to_rotmat, quat_yaw, rotz, wrap_angle
from hunt_env.validation import check_at_least, check_choice, check_in_range, check_positive
from hunt_env.velocity_control import velocity_command_for

__all__ = ["HuntExpertConfig", "HuntExpert", "HEADING_MODES", "STANDOFF_MODES", "VELOCITY_LABELS", "EXPERT_NMPC"]

HEADING_MODES = ("takeoff", "free_space")
#: Obstacle-point selections of the expert (``HuntExpertConfig.obstacle_selection``).
OBSTACLE_SELECTIONS = ("paper", "spread")
#: Where the tracking standoff sits (``HuntExpertConfig.standoff``).
STANDOFF_MODES = ("radial", "path")
#: How the ``velocity`` action is made of the plan (``HuntExpertConfig.velocity_label``).
VELOCITY_LABELS = ("inverse", "lead")

_FLAG_SET = 0.5  # observation flags (velocity_valid, detection valid) are 0 or 1
_HEADING_SMOOTHING = 0.2  # low-pass gain per step on the free-space heading
_MAX_TARGET_JUMP_M = 3.0  # a larger step of the target's ground position is a filter jump, not motion
_MIN_APPROACH_M = 1e-6  # closer to the standoff than this: the reference is the paper's
_PATH_SPACING_M = 0.5  # the target's path is kept as ground points this far apart
_PATH_POINTS = 96  # ... and this many of them (48 m, beyond any standoff)
_PATH_MIN_SPEED = 2.5  # a target counts as moving above this estimated speed [m/s] ...
_PATH_MIN_CROSS_SPEED = 1.0  # ... or above this speed across the line of sight [m/s] ...
_PATH_MOVING_S = 1.0  # ... held this long [s] ...
_PATH_SETTLE_S = 2.0  # ... after the estimate has settled this long past the confirmation [s] ...
_PATH_MOVED_M = 3.0  # ... and gone this far from where it stood then [m]
_IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])
_VIEW_MARGIN = 0.1  # share of the image width/height beyond its edges still counted in view (drop_unseen)

#: The expert's NMPC: the paper's, with a soft attitude bound of 45 deg and the barrier
#: rate lambda = 5 instead of 3 (``NmpcConfig()`` is the paper's own).  Without an
#: attitude bound the NMPC plans near-flips at speed; with the attitude bounded, the
#: faster barrier lets the vehicle through gaps (the board's speed sweep compares them).
EXPERT_NMPC = NmpcConfig(tilt_limit=math.radians(45.0), cbf_rate=5.0)


@dataclass(frozen=True)
class HuntExpertConfig:
    """Settings of the expert (paper values where the paper gives them).

    :param heading: loiter heading source: ``takeoff`` (fixed take-off heading, biased by
        low-confidence detections) or ``free_space`` (direction of maximum free space).
    :param detection_gain: heading bias per unit detection confidence (0 disables).
    :param detection_bias_tau: time constant of the heading bias [s]: the bias follows
        the detections through a first-order low-pass, so a detection held over seconds
        bends the heading fully while a burst of false positives a few frames long moves
        it by a fraction (0: the bias follows each detection at once, as without the
        filter).
    :param free_space_clearance: depth beyond which a pixel counts as free [m].
    :param max_heading_offset: the free-space heading is held within this angle of the
        take-off heading [rad].
    :param max_accel: ramp rate of the commanded loiter speed and of the tracking
        approach speed, and the approach's deceleration [m/s^2].
    :param tau_up: loiter -> track when ``trace(P) <= tau_up`` [m^2].
    :param tau_down: track -> loiter when ``trace(P) >= tau_down`` [m^2].
    :param depth_stride: pixel stride of the point cloud.
    :param max_fallback_s: how long the shifted previous plan may be used [s].
    :param min_confirmations: consecutive accepted detections before loiter -> track.
    :param max_target_speed: bound on one step's target-speed sample [m/s].
    :param target_velocity_tau: time constant of the target-velocity estimate [s]
        (see :meth:`HuntExpert._relative_velocity`).
    :param relative_velocity_sigma: sigma of the relative-velocity pseudo-measurement
        fused by the tracking UKF each cycle [m/s]; it grows by ``gap_sigma_rate`` [m/s
        per s] while no detection arrives.
    :param obstacle_selection: how the K obstacle points are picked from the depth cloud
        (:func:`controllers.hunt.obstacles.select_obstacles_by_ttc`): ``paper`` (default),
        the paper's TTC ranking with no horizon, points inside ``r_safe`` first; ``spread``,
        TTC within the NMPC horizon with the point ahead along the velocity always kept and
        the K at least ``r_safe / 2`` apart.  ``spread`` is opt-in for the expert (at
        speed its NMPC flies nearer its limits when it sees more of the obstacles); the
        safety filter uses it.
    :param velocity_lead_s: with ``velocity_label="lead"``, the ``velocity`` action (and
        label) is the NMPC plan's velocity this far ahead [s]: the onboard velocity loop's
        lag (``1 / K_v``) is about 0.5 s, so leading the plan keeps the flown path near the
        planned one.
    :param velocity_label: how the ``velocity`` action (and label) is made of the plan
        (:meth:`HuntExpert.plan_velocity_action`): ``inverse`` (default), the velocity
        command whose onboard loop output is the expert's ``ctbr`` command now, or
        ``lead``, the planned velocity ``velocity_lead_s`` ahead.  ``inverse`` flies the
        expert's own ``ctbr`` command wherever no limit of the loop binds; the plan's
        velocity ahead is where the NMPC means to be once the obstacles let it, which the
        loop then flies at once.
    :param delay_compensation: plan from the estimate rolled forward over the published
        sensor latency and command delay through the commands in flight
        (:mod:`controllers.hunt.delay`); nothing changes where both are zero (``"ideal"``).
    :param ground_targets: the targets move over the (flat) ground, so the target's
        velocity estimate is horizontal.  A vertical share can only be the detections'
        latency or the filters' drift, and held through a gap in the detections it flies
        the vehicle up or down after a target it no longer sees.
    :param standoff: where the tracking standoff sits: ``radial`` (the paper's reference,
        ``d_xy`` from the target along the current bearing to the vehicle) or ``path``
        (``d_xy`` behind the target along the ground track it has driven, estimated from
        the detections: :func:`controllers.hunt.references.path_standoff`).  The two are
        the same for a target that stands still; behind a moving one the radial standoff
        keeps the vehicle's bearing, so it cuts the target's corners and lets it pull
        sideways out of the paper's pursuit corridor.
    :param track_tilt_limit: the NMPC's tilt bound while tracking [rad] (``None``: the
        same as loitering, ``nmpc.tilt_limit``; needs ``nmpc.tilt_limit`` set).  Behind
        HuntPursuit-v0's accelerating ATV the catch-up reaches the loiter bound (45 deg);
        the paper's pursuit pitches 19.7 deg at most.  The bound is soft: braking onto the
        standoff passes it by a few degrees.
    :param drop_unseen: while loitering, forget a track whose predicted target lies
        outside the detector's view (``_VIEW_MARGIN`` beyond the image's edges, or behind
        the camera): nothing that could confirm it can be seen any more, and held on, it
        gates the detections of the real target.  At speed a single false positive (or a
        detection ranged on a tree in front of the mannequin) makes a track that the
        vehicle flies past and that then rejects the mannequin's detections.
    :param nmpc: NMPC settings (horizon 2 s, N = 10, K = 10, r_safe, lambda, weights);
        default :data:`EXPERT_NMPC`.
    """

    heading: str = "takeoff"
    detection_gain: float = 0.5
    detection_bias_tau: float = 1.0
    free_space_clearance: float = 6.0
    max_heading_offset: float = math.radians(15.0)
    max_accel: float = 2.0
    tau_up: float = 1.5
    tau_down: float = 8.0
    depth_stride: int = 1
    max_fallback_s: float = 0.3
    target_velocity_tau: float = 1.0
    min_confirmations: int = 5
    max_target_speed: float = 12.0
    relative_velocity_sigma: float = 0.3
    gap_sigma_rate: float = 1.0
    obstacle_selection: str = "paper"
    velocity_lead_s: float = 0.6
    velocity_label: str = "inverse"
    delay_compensation: bool = True
    ground_targets: bool = True
    standoff: str = "path"
    track_tilt_limit: float | None = math.radians(20.0)
    drop_unseen: bool = True
    nmpc: NmpcConfig = field(default_factory=lambda: EXPERT_NMPC)

    def __post_init__(self):
        check_choice("HuntExpertConfig.heading", self.heading, HEADING_MODES)
        check_choice("HuntExpertConfig.obstacle_selection", self.obstacle_selection, OBSTACLE_SELECTIONS)
        check_choice("HuntExpertConfig.standoff", self.standoff, STANDOFF_MODES)
        check_choice("HuntExpertConfig.velocity_label", self.velocity_label, VELOCITY_LABELS)
        if self.track_tilt_limit is not None:
            if self.nmpc.tilt_limit is None:
                raise ValueError("HuntExpertConfig.track_tilt_limit needs nmpc.tilt_limit set (the NMPC's tilt rows)")
            if isinstance(self.track_tilt_limit, bool) or not 0.0 < self.track_tilt_limit < 0.5 * math.pi:
                raise ValueError(
                    f"HuntExpertConfig.track_tilt_limit must be None or in (0, pi/2) rad, got {self.track_tilt_limit!r}"
                )
        if not 0 < self.tau_up < self.tau_down:
            raise ValueError(
                f"HuntExpertConfig needs 0 < tau_up < tau_down, got tau_up={self.tau_up!r}, tau_down={self.tau_down!r}"
            )
        check_at_least("HuntExpertConfig.depth_stride", self.depth_stride, 1)
        check_positive("HuntExpertConfig.target_velocity_tau", self.target_velocity_tau)
        check_in_range("HuntExpertConfig.velocity_lead_s", self.velocity_lead_s, 0.0, 2.0)
        if self.detection_gain < 0 or self.max_fallback_s < 0 or not self.detection_bias_tau >= 0:
            raise ValueError(
                "HuntExpertConfig.detection_gain, detection_bias_tau and max_fallback_s must be >= 0, got "
                f"{self.detection_gain!r}, {self.detection_bias_tau!r}, {self.max_fallback_s!r}"
            )


def _flag_set(entry) -> bool:
    """Whether an observation flag (``velocity_valid``, or ``detection`` by its valid
    field) is present and set."""
    return entry is not None and bool(entry[0] > _FLAG_SET)


class HuntExpert(PlanFollowing):
    """The HUNT expert policy.

    :param published: the environment's :class:`hunt_env.PublishedParams` (vehicle,
        cameras, sensor data sheets, rates, task); nothing else is read.
    :param config: expert settings.
    """

    def __init__(self, published, config: HuntExpertConfig | None = None):
        self.published = published
        cfg = config or HuntExpertConfig()
        ctrl_dt = 1.0 / published.ctrl_freq
        if cfg.nmpc.control_period_s != ctrl_dt:
            cfg = replace(cfg, nmpc=replace(cfg.nmpc, control_period_s=ctrl_dt))
        self.config = cfg
        self.dt = ctrl_dt
        self.vehicle = published.vehicle
        self.camera = published.camera
        self.task = published.task
        self._ukf_cfg = UKFConfig.from_sensor_params(published.sensors, published.vehicle, noise_scale=1.0)
        self.switch = ModeSwitch(cfg.tau_up, cfg.tau_down)
        self.nmpc = NmpcCbf(published.vehicle, cfg.nmpc)
        self._stage_dt = np.diff(self.nmpc.node_times_s)
        self._brake = CascadeController(published.vehicle, "thrusts", CascadeConfig(speed_scale=0.0))
        # The estimate's age is the flight controller's latency (the camera streams are
        # fused as they arrive); None where there is nothing to predict over (ideal).
        lead = max(published.latencies.get("imu", 0.0), published.latencies.get("attitude", 0.0))
        delay = DelayPredictor(published.vehicle, ctrl_dt, lead, published.command_delay)
        self._delay = delay if cfg.delay_compensation and delay.active else None
        self.reset()

    @classmethod
    def for_env(cls, env, config: HuntExpertConfig | None = None, **overrides) -> HuntExpert:
        """Build from ``env.unwrapped.published`` (published parameters only).

        HuntTraverse-v0 defaults to the free-space heading (the paper's dense-forest
        traversal); every other task to the take-off heading.
        """
        published = env.unwrapped.published
        if config is None:
            config = cls.config_for(published.task.name, **overrides)
        elif overrides:
            config = replace(config, **overrides)
        return cls(published, config)

    @staticmethod
    def config_for(task_name: str, **overrides) -> HuntExpertConfig:
        """The configuration :meth:`for_env` builds for the task ``task_name`` (the
        expert's identity on a board: ``eval.provenance``)."""
        overrides.setdefault("heading", "free_space" if task_name == "HuntTraverse-v0" else "takeoff")
        return HuntExpertConfig(**overrides)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Forget the episode (the expert is deterministic; ``seed`` is accepted for the
        Policy interface)."""
        self._started = False
        # Fresh filters: nothing of the previous episode survives a reset.
        self.loiter = LoiterUKF(self._ukf_cfg)
        self.tracking = TrackingUKF(self.published.detector_camera, self._ukf_cfg)
        self._v_ground_R = np.zeros(3)
        self._speed_ramp = 0.0
        self._approach_ramp: float | None = None  # the tracking approach speed limit [m/s]
        self.mode = Mode.LOITER
        self.switch.reset(Mode.LOITER)
        self.nmpc.reset()
        self._brake.reset()
        if self._delay is not None:
            self._delay.reset()
        self._offsets_R = np.zeros((0, 3))  # obstacle points minus body position, R axes
        self._last_depth = None
        self._psi_loiter = 0.0
        self._heading_bias = 0.0  # the low-passed detection bias of the loiter heading [rad]
        self._v_target_R = np.zeros(3)
        self._p_T_prev = None
        # The target's path: its detected ground positions while it moves, R's axes.
        self._target_path: deque[np.ndarray] = deque(maxlen=_PATH_POINTS)
        self._target_start = np.zeros(2)  # where the target stood when its estimate settled
        self._track_age = 0.0  # time since the target was confirmed [s]
        self._moving_for = 0.0  # time the estimated target speed has exceeded _PATH_MIN_SPEED [s]
        self._since_detection = math.inf
        self._confirmed = 0
        self._last_det = None
        self._last_ctbr: tuple[np.ndarray, dict] | None = None
        self._last_result = None
        self._since_ok = math.inf
        self.last_reference = None
        self.last_obstacles = np.zeros((0, 3))
        self.last_status = "none"
        self.timings_ms: dict[str, float] = {}
        self.stats = {
            "steps": 0,
            "switches": 0,
            "nmpc_failed": 0,
            "nmpc_slow": 0,
            "fallback_shift": 0,
            "fallback_brake": 0,
        }

    # ------------------------------------------------------------------ helpers
    def _clean(self, obs: dict) -> dict:
        """Non-finite entries become dropouts: no update (None), no depth return (0),
        an invalid velocity or detection."""
        out = {}
        for k, v in obs.items():
            a = np.asarray(v, dtype=float)
            if k == "depth":
                out[k] = np.where(np.isfinite(a), a, 0.0)
            elif np.all(np.isfinite(a)):
                out[k] = a
            elif k == "detection":
                out[k] = np.zeros(len(DETECTION_FIELDS))
            else:
                out[k] = None
        if out.get("velocity") is None or out.get("velocity_valid") is None:
            out["velocity"], out["velocity_valid"] = np.zeros(3), np.zeros(1)
        return out

    def _start(self, obs: dict) -> None:
        q = obs.get("attitude")
        q = q if q is not None else _IDENTITY_Q.copy()
        alt = obs.get("altitude")
        alt = float(alt[0]) if alt is not None else float(self.task.altitude)
        self.loiter.reset(q, alt, obs.get("velocity") if _flag_set(obs.get("velocity_valid")) else None)
        self.tracking.drop_target()
        self._psi_loiter = 0.0
        self._started = True

    def _update_obstacles(self, obs: dict, est) -> None:
        depth = obs.get("depth")
        v_R = est.v_RB if self.mode is Mode.LOITER else self._world_velocity_R(obs, est)
        # Between frames, body-relative offsets move opposite to the body's own motion.
        if len(self._offsets_R):
            self._offsets_R = self._offsets_R - v_R * self.dt
        if depth is None:
            return
        if self._last_depth is not None and np.array_equal(depth, self._last_depth):
            return
        self._last_depth = depth
        pts = depth_to_points_R(depth, self.camera, est.q_RB, np.zeros(3), stride=self.config.depth_stride)
        nmpc = self.config.nmpc
        if self.config.obstacle_selection == "spread":
            spread = dict(ttc_max=nmpc.horizon_s)  # tube r_safe, spacing r_safe / 2: the defaults
        else:
            spread = dict(ttc_max=np.inf, tube_radius=0.0, min_spacing=0.0)
        sel = select_obstacles_by_ttc(pts, np.zeros(3), v_R, K=nmpc.n_obstacles, r_safe=nmpc.r_safe, **spread)
        self._offsets_R = sel.points_R[sel.is_real]

    def _world_velocity_R(self, obs: dict, est) -> np.ndarray:
        """Body velocity over the ground in R axes (VO), for moving obstacle offsets."""
        v = obs.get("velocity")
        if v is not None and _flag_set(obs.get("velocity_valid")):
            self._v_ground_R = quat_rotate(est.q_RB, v)
        return self._v_ground_R

    def _loiter_heading(self, obs: dict, est) -> float:
        cfg = self.config
        if cfg.heading == "free_space" and obs.get("depth") is not None:
            psi = free_space_heading(obs["depth"], self.camera, est.q_RB, clearance=cfg.free_space_clearance)
            if psi is not None:
                # Held within max_heading_offset of the take-off heading (the mission's
                # direction) and low-passed: the free-space point jumps between gaps.
                psi = float(np.clip(wrap_angle(psi), -cfg.max_heading_offset, cfg.max_heading_offset))
                step = _HEADING_SMOOTHING * wrap_angle(psi - self._psi_loiter)
                self._psi_loiter = float(wrap_angle(self._psi_loiter + step))
        else:
            self._psi_loiter = 0.0
        det = obs.get("detection")
        target = 0.0
        if _flag_set(det) and cfg.detection_gain > 0:
            biased = detection_biased_heading(
                self._psi_loiter, det, self.published.detector_camera, est.q_RB, cfg.detection_gain
            )
            target = float(wrap_angle(biased - self._psi_loiter))
        gain = 1.0 if cfg.detection_bias_tau == 0 else min(1.0, self.dt / cfg.detection_bias_tau)
        self._heading_bias += gain * (target - self._heading_bias)
        return float(wrap_angle(self._psi_loiter + self._heading_bias))

    def _limit_approach(self, xref: np.ndarray, p_RB: np.ndarray, speed: float) -> None:
        """Roll the tracking reference out toward the standoff at a bounded speed.

        The paper holds the standoff point fixed over the horizon.  Acquired 15-35 m
        away, that asks the NMPC to cover the distance within its 2 s horizon, and the
        motor-thrust NMPC (no attitude bounds) answers with a near-flip.  Stage ``i``
        therefore aims at ``p + clip(p_standoff - p, v_a t_i)`` with the approach speed
        ``v_a = min(speed + |v_target|, sqrt(2 a_max d))`` (the loiter speed plus the
        target's own, and slow enough to stop in the remaining distance ``d``), and the
        velocity reference is that approach; within reach it is the paper's reference.
        ``v_a`` also rises no faster than ``max_accel`` from the relative speed toward the
        standoff when tracking began, as the loiter speed is ramped: HuntPursuit-v0's
        parked target is acquired on the ground, and a step from hover to the approach
        speed would pitch the vehicle steeply at take-off.
        """
        goal = xref[:, P_RB]
        gap = goal[0] - p_RB
        dist = float(np.linalg.norm(gap))
        if dist < _MIN_APPROACH_M:
            return
        a_max = self.config.max_accel
        if self._approach_ramp is None:
            self._approach_ramp = max(0.0, float(self.tracking.v_RB @ gap) / dist)
        self._approach_ramp += a_max * self.dt
        # approach speed, and no faster than lets the vehicle stop (relative) at the standoff
        cruise = speed + float(np.linalg.norm(self._v_target_R[:2]))
        self._approach_ramp = min(self._approach_ramp, cruise)
        v_a = min(self._approach_ramp, math.sqrt(2.0 * a_max * dist))
        if v_a <= 0:
            return
        t = self.nmpc.node_times_s
        reach = np.minimum(1.0, v_a * t / dist)[:, None]
        xref[:, P_RB] = p_RB + reach * gap
        moving = (v_a * t < dist)[:, None]
        xref[:, V_RB] = np.where(moving, gap / dist * v_a, 0.0)

    def _in_view(self) -> bool:
        """Whether the tracking filter's predicted target is in the detector's view
        (within ``_VIEW_MARGIN`` of the image, in front of the camera)."""
        p_CT = self.tracking.predicted_target_in_camera()
        if p_CT is None:
            return False
        cam = self.published.detector_camera
        u = cam.fx * p_CT[0] / p_CT[2] + cam.cx
        v = cam.fy * p_CT[1] / p_CT[2] + cam.cy
        mu, mv = _VIEW_MARGIN * cam.width, _VIEW_MARGIN * cam.height
        return -mu <= u <= cam.width + mu and -mv <= v <= cam.height + mv

    def _count_confirmations(self, obs: dict, applied: bool) -> None:
        """Count consecutive fresh detections the tracking filter accepted.

        Two false positives that happen to agree can pull ``trace(P)`` under
        ``tau_up``; a track is confirmed only after ``min_confirmations`` accepted
        detections in a row (a fresh detection rejected by the filter's gate, or a
        dropped target, restarts the count).  Held detections (repeated between detector
        frames) neither count nor break the run.
        """
        det = obs.get("detection")
        fresh = _flag_set(det) and (self._last_det is None or not np.array_equal(det, self._last_det))
        if det is not None:
            self._last_det = det
        if not self.tracking.has_target:
            self._confirmed = 0
            self._forget_path()
        elif fresh:
            self._confirmed = self._confirmed + 1 if applied else 0

    def _relative_velocity(self, detected: bool) -> np.ndarray:
        """Body-minus-target velocity in R_t, fused by the tracking UKF each cycle.

        The tracking UKF (gyro-propagated, as the paper) learns the relative velocity
        only from successive detections, so it lags the vehicle's own accelerations by
        a second or more and an NMPC fed with it overshoots.  The loiter UKF keeps
        running on accelerometer and visual odometry and knows the vehicle's own
        velocity well.  The target's velocity is the slow part: the target's position
        over the ground is ``p_loiter - p_tracking`` (both in R's axes), and ``v_T`` is
        its rate of change over steps with a detection, low-passed with time constant
        ``target_velocity_tau``.  The
        tracking UKF fuses ``v_loiter - v_T`` as a relative-velocity pseudo-measurement
        (:meth:`TrackingUKF.update_relative_velocity`).
        """
        p_T = self.loiter.p_RB - self.tracking.p_RB
        prev = self._p_T_prev
        self._p_T_prev = p_T
        confirmed = self._confirmed >= self.config.min_confirmations or self.mode is Mode.TRACK
        # Only a detection says where the target went: between detections a change of
        # p_T is the filters' own drift, and learning from it would call the vehicle's
        # motion the target's.
        if detected and prev is not None and confirmed and np.linalg.norm(p_T - prev) < _MAX_TARGET_JUMP_M:
            alpha = min(1.0, self.dt / self.config.target_velocity_tau)
            rate = (p_T - prev) / self.dt
            if self.config.ground_targets:
                rate[2] = 0.0
            v_max = self.config.max_target_speed
            n = float(np.linalg.norm(rate))
            if n > v_max:  # a detection correction, not motion: bounded by a plausible speed
                rate = rate * (v_max / n)
            self._v_target_R = self._v_target_R + alpha * (rate - self._v_target_R)
        if confirmed:
            self._extend_path(p_T[:2], detected)
        return self.loiter.v_RB - self._v_target_R

    def _forget_path(self) -> None:
        self._target_path.clear()
        self._track_age = self._moving_for = 0.0

    def _extend_path(self, p_T_xy: np.ndarray, detected: bool) -> None:
        """Follow the confirmed target's ground position ``p_T_xy`` and, once it is seen
        to move, record its path: the position where it stood, then its detected
        positions ``_PATH_SPACING_M`` apart.

        A still target keeps the paper's radial standoff.  Its estimate scatters at range
        (by more than the point spacing) and settles by metres in the first second after
        the confirmation, and a distant still target drifts along the line of sight for
        seconds while its range estimate converges; a path through those positions makes
        the standoff wander.  So the target counts as moving only once, from
        ``_PATH_SETTLE_S`` after the confirmation on, its estimated speed has exceeded
        ``_PATH_MIN_SPEED`` (2.5 m/s), or its speed across the line of sight (which a range
        error cannot make) ``_PATH_MIN_CROSS_SPEED``, for ``_PATH_MOVING_S``, and its
        estimate has gone ``_PATH_MOVED_M`` from where it stood then; the path then starts
        there.  The path goes through the detections, not dead-reckoned from the velocity
        estimate, which would lag the target's turns by the estimate's time constant."""
        self._track_age += self.dt
        if self._track_age < _PATH_SETTLE_S:
            self._target_start = p_T_xy.copy()
            return
        v = self._v_target_R[:2]
        los = self.tracking.p_RB[:2]
        cross = abs(v[0] * los[1] - v[1] * los[0]) / max(math.hypot(los[0], los[1]), 1e-6)
        moving = math.hypot(v[0], v[1]) > _PATH_MIN_SPEED or cross > _PATH_MIN_CROSS_SPEED
        self._moving_for = self._moving_for + self.dt if moving else 0.0
        path = self._target_path
        if not path:
            if self._moving_for < _PATH_MOVING_S or math.hypot(*(p_T_xy - self._target_start)) < _PATH_MOVED_M:
                return
            path.append(self._target_start.copy())
        if detected and math.hypot(*(p_T_xy - path[-1])) >= _PATH_SPACING_M:
            path.append(p_T_xy.copy())

    # ------------------------------------------------------------------ the loop
    def act(self, observation: dict) -> np.ndarray:
        """One control cycle: the action for this observation (never raises on bad data)."""
        t0 = time.perf_counter()
        obs = self._clean(observation)
        if not self._started:
            self._start(obs)
        self.stats["steps"] += 1
        cmd = obs.get("command")
        altitude, speed, d_xy, d_z = (
            (float(c) for c in cmd)
            if cmd is not None
            else (self.task.altitude, self.task.speed, self.task.standoff_xy, self.task.standoff_z)
        )
        self._estimate(obs)
        t1 = time.perf_counter()
        self._switch_mode(obs, altitude)
        est = self.loiter if self.mode is Mode.LOITER else self.tracking

        # Obstacles (depth rate) and the reference of the current mode.
        self._update_obstacles(obs, est)
        t2 = time.perf_counter()
        xref = self._reference(obs, est, altitude, speed, d_xy, d_z)
        t3 = time.perf_counter()
        obstacles_R = est.p_RB + self._offsets_R
        self.last_obstacles = obstacles_R
        self.last_reference = xref

        x0 = est.nmpc_state()
        if self._delay is not None and np.all(np.isfinite(x0)):
            x0 = self._delay.predict(x0)
        res = None
        if self.config.track_tilt_limit is not None:
            tracking = self.mode is Mode.TRACK
            self.nmpc.tilt_limit = self.config.track_tilt_limit if tracking else self.config.nmpc.tilt_limit
        if np.all(np.isfinite(x0)) and np.all(np.isfinite(xref)):
            res = self.nmpc.solve(x0, xref, obstacles_R)
        t4 = time.perf_counter()
        u = self._accept(res)
        if self._delay is not None:
            self._delay.sent(u if u is not None else self._delay.hover)
        action = self._to_action(u, obs)
        t5 = time.perf_counter()
        self.timings_ms = {
            "ukf": 1e3 * (t1 - t0),
            "obstacles": 1e3 * (t2 - t1),
            "reference": 1e3 * (t3 - t2),
            "nmpc": 1e3 * (t4 - t3),
            "total": 1e3 * (t5 - t0),
        }
        return action

    def _estimate(self, obs: dict) -> None:
        """Both filters run on this observation; the tracking filter also fuses the
        relative-velocity pseudo-measurement while it holds a target."""
        self.loiter.step(obs, self.dt)
        applied = self.tracking.step(obs, self.dt, v_RB_prior=self.loiter.v_RB)
        self._count_confirmations(obs, applied["detection"])
        if self.config.drop_unseen and self.mode is Mode.LOITER and self.tracking.has_target and not self._in_view():
            self.tracking.drop_target()
            self._confirmed = 0
        self._since_detection = 0.0 if applied["detection"] else self._since_detection + self.dt
        if self.tracking.has_target:
            # Without detections the target's motion is unknown: the pseudo-measurement
            # loosens with the gap so trace(P) grows as the paper's switch expects.
            sigma = self.config.relative_velocity_sigma + self.config.gap_sigma_rate * self._since_detection
            self.tracking.update_relative_velocity(self._relative_velocity(applied["detection"]), sigma)

    def _switch_mode(self, obs: dict, altitude: float) -> None:
        """The tracking filter's trace(P) drives the loiter/track switch; on a switch the
        plan restarts, and a return to loiter re-anchors R_t."""
        trace_P = self.tracking.confidence()
        if self.mode is Mode.LOITER and self._confirmed < self.config.min_confirmations:
            trace_P = math.inf  # not yet a confirmed track: no switch on a lucky pair
        if not self.switch.update(trace_P):
            return
        self.stats["switches"] += 1
        self.mode = self.switch.mode
        self.nmpc.reset()
        self._last_result = None
        self._p_T_prev = None
        self._approach_ramp = None
        if self.mode is Mode.LOITER:
            # R_t re-anchored here: gravity, the current heading, p = (0, 0, altitude).
            v = obs.get("velocity") if _flag_set(obs["velocity_valid"]) else None
            alt = obs["altitude"][0] if obs.get("altitude") is not None else altitude
            self.loiter.reset(self.loiter.q_RB, float(alt), v, carry_from=self.loiter)
            self._psi_loiter = quat_yaw(self.loiter.q_RB)
            self._heading_bias = 0.0
            self._forget_path()  # a new track starts a new path

    def _reference(self, obs: dict, est, altitude: float, speed: float, d_xy: float, d_z: float) -> np.ndarray:
        """The NMPC reference (N + 1, 13) of the current mode from the estimate ``est``."""
        if self.mode is Mode.LOITER:
            psi = self._loiter_heading(obs, est)
            # The commanded speed is ramped at max_accel (a step from hover to the loiter
            # speed makes the NMPC pitch steeply); the reference is the paper's.
            self._speed_ramp = min(speed, self._speed_ramp + self.config.max_accel * self.dt)
            return loiter_reference(est.p_RB, altitude, self._speed_ramp, psi, self.nmpc.N, self._stage_dt)
        psi = track_heading(est.p_RB, psi_fallback=quat_yaw(est.q_RB))
        xref = track_reference(est.p_RB, d_xy, d_z, psi, self.nmpc.N)
        if self.config.standoff == "path" and self._target_path:
            u = xref[0, 0:2] / d_xy if d_xy > 0 else np.zeros(2)
            p_T = (self.loiter.p_RB - self.tracking.p_RB)[:2]
            xref[:, 0:2] = path_standoff(np.vstack([*self._target_path, p_T]), d_xy, u)
        self._limit_approach(xref, est.p_RB, speed)
        return xref

    def plan_velocity_action(self) -> np.ndarray:
        """The ``velocity`` action (4,) float32 of the current plan, by
        ``HuntExpertConfig.velocity_label``; zero (hover) without a plan.

        * ``inverse`` (default): the command the published velocity loop turns into this
          step's ``ctbr`` action at the observation it acted on
          (:func:`hunt_env.velocity_control.velocity_command_for`), so a ``velocity``
          environment flies the expert's own ``ctbr`` flight while no limit of the loop binds;
        * ``lead``: the NMPC's planned velocity ``velocity_lead_s`` ahead (over the ground:
          plus the target's estimated velocity while tracking, where the plan is relative
          to the target) in the heading frame H of the current estimate, and the plan's
          yaw rate at its first node.

        It is the expert's action in a ``velocity`` environment and the distillation
        label of ``velocity`` students."""
        res = self._last_result
        if res is None:
            return np.zeros(4, np.float32)
        if self.config.velocity_label == "inverse":
            if self._last_ctbr is None:
                return np.zeros(4, np.float32)
            command, obs = self._last_ctbr
            v_H, yaw_rate = velocity_command_for(self.vehicle, *ACTIONS["ctbr"].to_command(self.vehicle, command), obs)
            a = ACTIONS["velocity"].from_command(self.vehicle, (v_H, yaw_rate))
            return np.clip(a, -1.0, 1.0).astype(np.float32)
        est = self.loiter if self.mode is Mode.LOITER else self.tracking
        t = self.nmpc.node_times_s
        lead = min(self.config.velocity_lead_s, float(t[-1]))
        v_R = np.array([np.interp(lead, t, res.states[:, V_RB][:, j]) for j in range(3)])
        if self.mode is Mode.TRACK:
            # While tracking, R_t rides on the target and the plan's velocity is relative
            # to it: the command over the ground adds the target's estimated velocity.
            v_R = v_R + self._v_target_R
        v_H = rotz(-quat_yaw(est.q_RB)) @ v_R
        yaw_rate = float((quat_to_rotmat(est.q_RB) @ res.states[1, OMEGA_B])[2])
        a = ACTIONS["velocity"].from_command(self.vehicle, (v_H, yaw_rate))
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def _to_action(self, u: np.ndarray | None, obs: dict) -> np.ndarray:
        """The normalised action of motor thrusts ``u`` (4,) [N] (``None``: the cascade's
        brake-and-hover command) for the environment's action type; ``ctbr`` takes the
        collective of ``u`` and the plan's body rate at its first node."""
        veh = self.vehicle
        thrusts = ACTIONS["thrusts"]
        # The plan's ctbr command, which the "inverse" velocity label flies.
        self._last_ctbr = None if u is None else (self._ctbr_of(u), obs)
        if self.published.action_type == "velocity":  # the plan, or zero velocity: brake and hover
            return self.plan_velocity_action() if u is not None else np.zeros(4, np.float32)
        if u is None:  # brake and hover, from the observation alone
            brake_obs = {k: v for k, v in obs.items() if v is not None}
            brake_obs.setdefault("command", np.array([self.task.altitude, 0.0, 0.0, 0.0]))
            try:
                a = self._brake.act(brake_obs)
            except (KeyError, TypeError, ValueError, IndexError):
                a = thrusts.from_command(veh, np.full(4, veh.hover_thrust))
            u = thrusts.to_command(veh, np.asarray(a, dtype=float))
        if self.published.action_type == "ctbr":
            return (self._last_ctbr[0] if self._last_ctbr is not None else self._ctbr_of(u)).astype(np.float32)
        a = thrusts.from_command(veh, np.clip(np.asarray(u, dtype=float), 0.0, veh.max_motor_thrust))
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def _ctbr_of(self, u: np.ndarray) -> np.ndarray:
        """The normalised ``ctbr`` action (4,) of motor thrusts ``u`` [N]: their collective
        (each clipped to the motor's range) and the plan's body rate at its first node."""
        veh = self.vehicle
        res = self._last_result
        omega_B = res.states[1, OMEGA_B] if res is not None else np.zeros(3)
        collective = float(np.sum(np.clip(np.asarray(u, dtype=float), 0.0, veh.max_motor_thrust)))
        return np.clip(ACTIONS["ctbr"].from_command(veh, (collective, omega_B)), -1.0, 1.0)

"""``HuntOracle``: the privileged teacher, the HUNT NMPC-CBF flown from the truth.

**A privileged policy: it reads** :func:`hunt_env.privileged.privileged_state` **every
step** (true state, obstacle geometry, target), which no onboard policy may do.  It is
the teacher students are distilled from (as Loquercio et al. 2021 distil a privileged
MPC that knows the state and the map), not the paper's method; a board row flown with
it is privileged.

Each control cycle::

    privileged_state(env) -> x_0 = true [p, v, q, omega] in the take-off frame R
                             (gravity aligned, yaw and horizontal origin at take-off;
                             z from the ground), rolled over the published command delay
    mode LOITER : reference = loiter_reference(altitude, speed, heading); the heading is
                  the take-off heading, or (``heading="map"``) the candidate heading
                  within ``max_heading_offset`` whose corridor is free longest on the map
    mode TRACK  : reference = the standoff d_xy from the true target, d_z above it,
                  looking at it, approached at a bounded, ramped speed
                  (``target_cue="visible"``: once the target has been in the detector's
                  view unoccluded; ``"always"``: from take-off)
    obstacle geometry -> K nearest surface points, to the vehicle and to the previous
                         plan's nodes (earlier nodes first): the CBF rows
    NMPC-CBF (controllers.hunt.nmpc, the expert's model and solver) -> motor thrusts

What differs from :class:`controllers.hunt.HuntExpert`: the state is the truth (no UKF,
no sensor latency; the command delay is still planned over); the obstacle points are the
obstacles' true surfaces near the vehicle and its plan (no depth, no TTC selection from a
point cloud); the target is its true position and velocity (no detections, no
confirmations, no covariance switch).  The NMPC's settings (:data:`ORACLE_NMPC`) take
more obstacle points and a smaller safety radius, which the exact geometry allows.  The
action goes out through the environment's action type as the expert's does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from controllers.cascade import CascadeConfig, CascadeController
from controllers.hunt.delay import DelayPredictor
from controllers.hunt.expert import EXPERT_NMPC
from controllers.hunt.model import OMEGA_B, P_RB, V_RB
from controllers.hunt.nmpc import NmpcCbf, NmpcConfig, NmpcResult
from controllers.hunt.plan_following import PlanFollowing
from controllers.hunt.references import loiter_reference, stage_times, track_heading, track_reference
from controllers.hunt.switching import Mode
from hunt_env import privileged
from hunt_env.actions import ACTIONS
from hunt_env.frames import quat_from_yaw, quat_multiply, rotz, wrap_angle
from hunt_env.validation import check_at_least, check_choice, check_in_range, check_positive
from hunt_env.velocity_control import velocity_command_for

__all__ = ["HuntOracle", "HuntOracleConfig", "ORACLE_NMPC", "ORACLE_HEADINGS", "TARGET_CUES"]

#: Loiter headings of the oracle (``HuntOracleConfig.heading``).
ORACLE_HEADINGS = ("takeoff", "map")
#: When the oracle turns to the target (``HuntOracleConfig.target_cue``).
TARGET_CUES = ("visible", "always")

#: The oracle's NMPC: the expert's (:data:`~controllers.hunt.expert.EXPERT_NMPC`) with
#: 18 obstacle points instead of 10, a safety radius of 0.45 m (the 0.19 m collision
#: radius plus 0.26 m for the unconstrained space between nodes: with the true geometry
#: there is no depth noise or estimator drift to allow for) and five times the weight on
#: the altitude error: points on a trunk at the vehicle's height can be passed over, and
#: each hop raises the next points, so that a cheap climb ratchets up to the ceiling.
ORACLE_NMPC = replace(EXPERT_NMPC, n_obstacles=18, r_safe=0.45, q_position=(20.0, 20.0, 200.0))

_MIN_APPROACH_M = 1e-6  # closer to the standoff than this: the reference is the paper's
_MOVING_TARGET_SPEED = 0.5  # above this true speed [m/s] the standoff sits behind the target's motion


@dataclass(frozen=True)
class HuntOracleConfig:
    """Settings of the privileged teacher.

    :param heading: loiter heading: ``map`` (default), the candidate heading within
        ``max_heading_offset`` of the take-off heading whose corridor (half-width
        ``corridor_m``) stays free longest on the true map, or ``takeoff``.
    :param target_cue: when the oracle turns from loitering to the target: ``visible``
        (default), once the target has been in the detector's view unoccluded (the
        detector's noise-free confidence above zero; latched), or ``always``, from
        take-off.  ``visible`` keeps the teacher's search a search, which a student that
        sees only its camera can imitate.
    :param max_heading_offset: the map heading stays this close to the take-off heading [rad].
    :param heading_candidates: candidate headings over ``[-max_heading_offset, +max_heading_offset]``.
    :param corridor_m: half-width of the corridor a candidate heading must keep free [m].
    :param lookahead_s: a candidate's corridor is examined this far ahead at the
        commanded speed [s] ...
    :param min_lookahead_m: ... and at least this far [m].
    :param deviation_cost: metres of free corridor one radian away from the mission
        heading is worth (the take-off heading, or the bearing to the target).
    :param heading_smoothing: low-pass gain per step on the map heading.
    :param max_accel: ramp of the loiter speed and of the tracking approach [m/s^2].
    :param sensing_radius: obstacles whose surface lies this close to the vehicle give
        CBF points [m].
    :param point_spacing: least distance between two CBF points [m].
    :param column_points: points per upright obstacle (trunk, building): its nearest
        point and ``column_points - 1`` more above and below it, ``column_step_m`` apart
        (1 to 5).
    :param column_step_m: vertical spacing of an upright obstacle's points [m].
    :param time_weight: a surface point near the plan's node at time ``t_j`` ranks as if
        ``time_weight * t_j`` metres farther [m/s] (nearer in time first).
    :param track_tilt_limit: the NMPC's tilt bound while tracking [rad] (``None``: the
        loiter bound ``nmpc.tilt_limit``).
    :param delay_compensation: plan from the true state rolled over the published
        command delay (:mod:`controllers.hunt.delay`).
    :param max_fallback_s: how long the shifted previous plan may be flown after a failed
        solve [s] before the brake.
    :param nmpc: NMPC settings; default :data:`ORACLE_NMPC`.
    """

    heading: str = "map"
    target_cue: str = "visible"
    max_heading_offset: float = math.radians(30.0)
    heading_candidates: int = 25
    corridor_m: float = 0.7
    lookahead_s: float = 2.5
    min_lookahead_m: float = 10.0
    deviation_cost: float = 4.0
    heading_smoothing: float = 0.2
    max_accel: float = 2.0
    sensing_radius: float = 15.0
    point_spacing: float = 0.25
    column_points: int = 3
    column_step_m: float = 0.5
    time_weight: float = 10.0
    track_tilt_limit: float | None = math.radians(20.0)
    delay_compensation: bool = True
    max_fallback_s: float = 0.3
    nmpc: NmpcConfig = field(default_factory=lambda: ORACLE_NMPC)

    def __post_init__(self):
        check_choice("HuntOracleConfig.heading", self.heading, ORACLE_HEADINGS)
        check_choice("HuntOracleConfig.target_cue", self.target_cue, TARGET_CUES)
        if not isinstance(self.nmpc, NmpcConfig):
            raise ValueError(f"HuntOracleConfig.nmpc must be an NmpcConfig, got {type(self.nmpc).__name__}")
        check_in_range("HuntOracleConfig.max_heading_offset", self.max_heading_offset, 0.0, 0.5 * math.pi)
        check_at_least("HuntOracleConfig.heading_candidates", self.heading_candidates, 1)
        if isinstance(self.heading_candidates, bool) or not isinstance(self.heading_candidates, int):
            raise ValueError(
                f"HuntOracleConfig.heading_candidates must be an integer >= 1, got {self.heading_candidates!r}"
            )
        for name in ("corridor_m", "lookahead_s", "min_lookahead_m", "max_accel", "sensing_radius"):
            check_positive(f"HuntOracleConfig.{name}", getattr(self, name), finite=True)
        for name in ("deviation_cost", "point_spacing", "time_weight", "max_fallback_s"):
            check_at_least(f"HuntOracleConfig.{name}", getattr(self, name), 0.0, finite=True)
        check_in_range("HuntOracleConfig.column_points", self.column_points, 1, 5, int)
        check_positive("HuntOracleConfig.column_step_m", self.column_step_m, finite=True)
        check_in_range("HuntOracleConfig.heading_smoothing", self.heading_smoothing, 0.0, 1.0)
        if not isinstance(self.delay_compensation, bool):
            raise ValueError(f"HuntOracleConfig.delay_compensation must be a bool, got {self.delay_compensation!r}")
        if self.track_tilt_limit is not None:
            if self.nmpc.tilt_limit is None:
                raise ValueError("HuntOracleConfig.track_tilt_limit needs nmpc.tilt_limit set (the NMPC's tilt rows)")
            if isinstance(self.track_tilt_limit, bool) or not 0.0 < self.track_tilt_limit < 0.5 * math.pi:
                raise ValueError(
                    f"HuntOracleConfig.track_tilt_limit must be None or in (0, pi/2) rad, got {self.track_tilt_limit!r}"
                )


class HuntOracle(PlanFollowing):
    """The privileged teacher (module docstring): reads
    :func:`hunt_env.privileged.privileged_state` every step.

    :param env: the environment it flies (any wrapper of a ``Hunt*-v0``); its published
        parameters build the NMPC, its truth feeds it.
    :param config: the oracle's settings.
    """

    #: Marks a policy that reads privileged truth (``hunt_env.privileged``).
    privileged = True

    def __init__(self, env, config: HuntOracleConfig | None = None):
        self.env = env
        published = env.unwrapped.published
        self.published = published
        cfg = config or HuntOracleConfig()
        dt = 1.0 / published.ctrl_freq
        if cfg.nmpc.control_period_s != dt:
            cfg = replace(cfg, nmpc=replace(cfg.nmpc, control_period_s=dt))
        self.config = cfg
        self.dt = dt
        self.vehicle = published.vehicle
        self.nmpc = NmpcCbf(published.vehicle, cfg.nmpc)
        self._stage_dt = np.diff(self.nmpc.node_times_s)
        self._brake = CascadeController(published.vehicle, "thrusts", CascadeConfig(speed_scale=0.0))
        # The truth is of now: only the command delay lies between it and the motors.
        delay = DelayPredictor(published.vehicle, dt, 0.0, published.command_delay)
        self._delay = delay if cfg.delay_compensation and delay.active else None
        self.reset()

    @classmethod
    def for_env(cls, env, config: HuntOracleConfig | None = None, **overrides) -> HuntOracle:
        """The oracle for ``env`` with :meth:`config_for` its task (or ``config``, with
        ``overrides`` applied)."""
        if config is None:
            config = cls.config_for(env.unwrapped.published.task.name, **overrides)
        elif overrides:
            config = replace(config, **overrides)
        return cls(env, config)

    @staticmethod
    def config_for(task_name: str, **overrides) -> HuntOracleConfig:
        """The configuration :meth:`for_env` builds for the task ``task_name`` (the same
        for every task; ``overrides`` set fields)."""
        return HuntOracleConfig(**overrides)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Forget the episode (deterministic; ``seed`` is accepted for the Policy interface)."""
        self.mode = Mode.LOITER
        self.nmpc.reset()
        self._brake.reset()
        if self._delay is not None:
            self._delay.reset()
        self._speed_ramp = 0.0
        self._approach_ramp: float | None = None
        self._psi = 0.0
        self._seen_target = False
        self._last_result: NmpcResult | None = None
        self._since_ok = math.inf
        self._last_ctbr: tuple[np.ndarray, dict] | None = None
        self.last_status = "none"
        self.last_obstacles = np.zeros((0, 3))
        self.last_reference = None
        self.timings_ms: dict[str, float] = {}
        self.stats = {
            "steps": 0,
            "switches": 0,
            "privileged_reads": 0,
            "nmpc_failed": 0,
            "nmpc_slow": 0,
            "fallback_shift": 0,
            "fallback_brake": 0,
        }

    # ------------------------------------------------------------------ frames
    def _frame(self, truth) -> None:
        """The take-off frame R of this episode: W turned by ``-start_yaw`` about the
        start's vertical, its origin on the ground below the start."""
        self._o_W = np.array([truth.start_p_W[0], truth.start_p_W[1], 0.0])
        self._R_RW = rotz(-truth.start_yaw)
        self._q_RW = quat_from_yaw(-truth.start_yaw)

    def _to_R(self, p_W: np.ndarray) -> np.ndarray:
        return (np.asarray(p_W) - self._o_W) @ self._R_RW.T

    def _to_W(self, p_R: np.ndarray) -> np.ndarray:
        return np.asarray(p_R) @ self._R_RW + self._o_W

    # ------------------------------------------------------------------ the loop
    def act(self, observation: dict) -> np.ndarray:
        """One control cycle: the action for this step (never raises on a failed solve)."""
        t0 = time.perf_counter()
        cfg = self.config
        truth = privileged.privileged_state(self.env, radius=cfg.sensing_radius)
        self.stats["steps"] += 1
        self.stats["privileged_reads"] += 1
        self._frame(truth)
        task = self.published.task
        x0 = np.concatenate(
            [
                self._to_R(truth.p_WB),
                self._R_RW @ truth.v_WB,
                quat_multiply(self._q_RW, truth.q_WB),
                truth.omega_B,
            ]
        )
        p_RB = x0[P_RB]
        if truth.p_WT is not None and not self._seen_target:
            self._seen_target = cfg.target_cue == "always" or truth.target_confidence > 0.0
        mode = Mode.TRACK if self._seen_target else Mode.LOITER
        if mode is not self.mode:
            self.stats["switches"] += 1
            self.mode = mode
            self._approach_ramp = None
        t1 = time.perf_counter()
        if self.mode is Mode.LOITER:
            xref = self._loiter(truth, p_RB, task)
        else:
            xref = self._track(truth, x0, task)
        t2 = time.perf_counter()
        obstacles_R = self._obstacle_points(truth)
        self.last_obstacles = obstacles_R
        self.last_reference = xref
        if self._delay is not None:
            x0 = self._delay.predict(x0)
        if cfg.track_tilt_limit is not None:
            self.nmpc.tilt_limit = cfg.track_tilt_limit if self.mode is Mode.TRACK else cfg.nmpc.tilt_limit
        res = self.nmpc.solve(x0, xref, obstacles_R)
        t3 = time.perf_counter()
        u = self._accept(res)
        if self._delay is not None:
            self._delay.sent(u if u is not None else self._delay.hover)
        action = self._to_action(u, observation)
        t4 = time.perf_counter()
        self.timings_ms = {
            "truth": 1e3 * (t1 - t0),
            "reference": 1e3 * (t2 - t1),
            "nmpc": 1e3 * (t3 - t2),
            "total": 1e3 * (t4 - t0),
        }
        return action

    # ------------------------------------------------------------------ references
    def _loiter(self, truth, p_RB: np.ndarray, task) -> np.ndarray:
        """The loiter reference at the commanded speed (ramped) along the heading."""
        cfg = self.config
        self._speed_ramp = min(task.speed, self._speed_ramp + cfg.max_accel * self.dt)
        if cfg.heading == "map":
            psi = self._map_heading(truth, p_RB, task.altitude, task.speed, 0.0)
            self._psi = float(wrap_angle(self._psi + cfg.heading_smoothing * wrap_angle(psi - self._psi)))
        else:
            self._psi = 0.0
        return loiter_reference(p_RB, task.altitude, self._speed_ramp, self._psi, self.nmpc.N, self._stage_dt)

    def _map_heading(self, truth, p_RB: np.ndarray, altitude: float, speed: float, psi_goal: float) -> float:
        """The candidate heading (in R) whose corridor of half-width ``corridor_m`` at
        the loiter altitude stays free longest on the true map, less ``deviation_cost``
        per radian from ``psi_goal``."""
        cfg = self.config
        L = max(cfg.min_lookahead_m, speed * cfg.lookahead_s)
        psis = psi_goal + np.linspace(-cfg.max_heading_offset, cfg.max_heading_offset, cfg.heading_candidates)
        psis = np.clip(psis, -cfg.max_heading_offset, cfg.max_heading_offset)
        index = self._nearby(truth, L + cfg.corridor_m)
        free = np.full(len(psis), L)
        if len(index):
            c_W, r = truth.geometry.footprints(altitude, cfg.corridor_m, index)
            reach = np.isfinite(r)
            c = (c_W[reach] - self._o_W[:2]) @ self._R_RW[:2, :2].T - p_RB[:2]  # obstacle centres from the body, R
            r = r[reach]
            dirs = np.stack([np.cos(psis), np.sin(psis)], axis=1)
            along = dirs @ c.T  # (H, M) distance along each ray to the closest approach
            perp2 = np.sum(c * c, axis=1)[None, :] - along**2
            chord2 = r[None, :] ** 2 - perp2
            hit = along - np.sqrt(np.maximum(chord2, 0.0))
            # a disc the ray enters ahead; one the body is inside blocks the rays toward its centre
            inside = (np.sum(c * c, axis=1) < r * r)[None, :]
            blocks = np.where(inside, along > 0, (chord2 > 0) & (hit > 0))
            free = np.minimum(L, np.min(np.where(blocks, np.maximum(hit, 0.0), np.inf), axis=1, initial=np.inf))
        score = free - cfg.deviation_cost * np.abs(wrap_angle(psis - psi_goal))
        # near ties go to the heading flown now (no chatter between equal gaps)
        score = score - 0.5 * cfg.deviation_cost * np.abs(wrap_angle(psis - self._psi))
        return float(psis[int(np.argmax(score))])

    def _nearby(self, truth, radius: float) -> np.ndarray:
        """Indices of the obstacles within ``radius`` [m] of the vehicle (horizontally, a superset)."""
        return truth.geometry.candidates(truth.p_WB, radius)

    def _track(self, truth, x0: np.ndarray, task) -> np.ndarray:
        """The standoff reference from the true target: ``d_xy`` from it (behind a moving
        target, else radially), ``d_z`` above it, looking at it, approached at a bounded,
        ramped speed and moved with the target over the horizon."""
        p_RB = x0[P_RB]
        p_RT = self._to_R(truth.p_WT)
        v_RT = self._R_RW @ truth.v_WT
        rel = p_RB - p_RT
        psi = track_heading(rel, psi_fallback=self._psi)
        self._psi = psi
        xref = track_reference(rel, task.standoff_xy, task.standoff_z, psi, self.nmpc.N)
        speed_T = float(np.hypot(v_RT[0], v_RT[1]))
        if speed_T > _MOVING_TARGET_SPEED:
            xref[:, 0:2] = -task.standoff_xy * v_RT[:2] / speed_T
        t = stage_times(self.nmpc.N, self._stage_dt)
        # the standoff moves with the target over the horizon
        xref[:, P_RB] = xref[:, P_RB] + p_RT + t[:, None] * v_RT
        xref[:, V_RB] = v_RT
        self._limit_approach(xref, p_RB, x0[V_RB], v_RT, task.speed)
        return xref

    def _limit_approach(self, xref, p_RB, v_RB, v_RT, speed: float) -> None:
        """Stage ``i`` aims at ``p + clip(goal_i - p, v_a t_i)``: the approach speed
        ``v_a`` ramps at ``max_accel`` from the speed toward the standoff when tracking
        began, up to the commanded speed plus the target's, and no faster than stops at
        the standoff (as :meth:`controllers.hunt.HuntExpert._limit_approach`)."""
        goal = xref[:, P_RB]
        gap = goal[0] - p_RB
        dist = float(np.linalg.norm(gap))
        if dist < _MIN_APPROACH_M:
            return
        a_max = self.config.max_accel
        if self._approach_ramp is None:
            self._approach_ramp = max(0.0, float((v_RB - v_RT) @ gap) / dist)
        self._approach_ramp = min(self._approach_ramp + a_max * self.dt, speed + float(np.linalg.norm(v_RT[:2])))
        v_a = min(self._approach_ramp, math.sqrt(2.0 * a_max * dist))
        if v_a <= 0:
            return
        t = self.nmpc.node_times_s
        step = goal - p_RB
        n = np.linalg.norm(step, axis=1, keepdims=True)
        reach = np.minimum(1.0, v_a * t[:, None] / np.maximum(n, _MIN_APPROACH_M))
        xref[:, P_RB] = p_RB + reach * step
        moving = v_a * t[:, None] < n
        xref[:, V_RB] = np.where(moving, step / np.maximum(n, _MIN_APPROACH_M) * v_a + v_RT, v_RT)

    # ------------------------------------------------------------------ obstacles
    def _obstacle_points(self, truth) -> np.ndarray:
        """The K CBF points (<= K, 3) in R: the nearest surface points of the nearby
        obstacles to the vehicle and to the previous plan's nodes, ranked by distance plus
        ``time_weight`` times the node's time, at least ``point_spacing`` apart."""
        cfg = self.config
        index = truth.obstacles.index
        if len(index) == 0:
            return np.zeros((0, 3))
        res = self._last_result
        queries = [truth.p_WB[None, :]]
        times = [0.0]
        if res is not None:
            queries.append(self._to_W(res.states[1:, P_RB]))
            times.extend(self.nmpc.node_times_s[1:])
        P = np.vstack(queries)
        q, d = truth.geometry.nearest_points(P, index)
        key = (d + cfg.time_weight * np.asarray(times)[:, None]).reshape(-1)
        pts = q.reshape(-1, 3)
        span = np.tile(truth.geometry.upright_span(index), (len(P), 1))
        order = np.argsort(key, kind="stable")
        chosen = np.empty((self.nmpc.K, 3))
        n = 0
        s2 = cfg.point_spacing**2
        offsets = cfg.column_step_m * np.array([0.0, 1.0, -1.0, 2.0, -2.0])[: cfg.column_points]
        for k in order:
            # an upright obstacle's point comes with a column above and below it: a point
            # cloud at one height lets the plan hop over it, and every hop raises the next
            column = pts[k] + np.outer(np.clip(pts[k, 2] + offsets, *span[k]) - pts[k, 2], [0.0, 0.0, 1.0])
            if not np.all(np.isfinite(span[k])):
                column = pts[k][None, :]
            for p in column:
                if n and np.min(np.sum((chosen[:n] - p) ** 2, axis=1)) < s2:
                    continue
                chosen[n] = p
                n += 1
                if n == self.nmpc.K:
                    return self._to_R(chosen)
        return self._to_R(chosen[:n])

    # ------------------------------------------------------------------ output
    def _to_action(self, u: np.ndarray | None, obs: dict) -> np.ndarray:
        """The normalised action of motor thrusts ``u`` [N] (``None``: the cascade's brake)
        for the environment's action type, as the expert makes it: ``ctbr`` flies their
        collective and the plan's first body rate, ``velocity`` the command whose onboard
        loop output is that ``ctbr`` command."""
        veh = self.vehicle
        thrusts = ACTIONS["thrusts"]
        action_type = self.published.action_type
        if u is None:
            brake_obs = {k: np.asarray(v, dtype=float) for k, v in obs.items()}
            if action_type == "velocity":
                return np.zeros(4, np.float32)
            u = thrusts.to_command(veh, np.asarray(self._brake.act(brake_obs), dtype=float))
            omega_B = np.zeros(3)
        else:
            omega_B = self._last_result.states[1, OMEGA_B]
        u = np.clip(np.asarray(u, dtype=float), 0.0, veh.max_motor_thrust)
        ctbr = np.clip(ACTIONS["ctbr"].from_command(veh, (float(np.sum(u)), omega_B)), -1.0, 1.0)
        if action_type == "ctbr":
            return ctbr.astype(np.float32)
        if action_type == "velocity":
            v_H, yaw_rate = velocity_command_for(veh, *ACTIONS["ctbr"].to_command(veh, ctbr), obs)
            a = ACTIONS["velocity"].from_command(veh, (v_H, yaw_rate))
            return np.clip(a, -1.0, 1.0).astype(np.float32)
        return np.clip(thrusts.from_command(veh, u), -1.0, 1.0).astype(np.float32)

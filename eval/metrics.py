"""Per-episode metrics from ground truth (``info``), which the policy never sees.

:func:`episode_metrics` takes the list of infos of one episode: ``infos[0]`` from
``env.reset`` (the initial condition) and one per ``env.step``.  Per-step statistics are
over the step infos ``infos[1:]``; the distance travelled also counts the first segment
from the reset state.  A metric that does not apply (no target, never tracked, no
safety filter, ...) is ``None`` (JSON ``null``).

Definitions (W world frame, z up, ``g = 9.81 m/s^2``):

* ``outcome``: ``success`` (termination ``success``), ``timeout`` (truncation at the time
  limit) or ``crash`` (any other termination: ``collision``, ``floor``, ``flip``,
  ``out_of_bounds``); ``success``, ``crash``, ``timeout`` are the three exclusive flags.
  ``None`` for an episode that did not finish (the rollout marks it failed).
* ``return``: sum of rewards (``reward_version``: the reward it was summed under).
  ``duration_s``: last ``t``.  ``steps``: env steps.
* ``distance_m``: path length ``sum_k |p_W[k+1] - p_W[k]|``.
* ``time_to_acquire_s``: first ``t`` with ``phase == "track"`` (the task's acquisition).
* ``tracking_error_{mean,p95}_m``: over the tracking phase from ``SETTLE_S`` after
  acquisition on, ``|e|`` with the displacement error
  ``e = [hypot(p - p_T)_xy - standoff_xy, (z - z_T) - standoff_z]`` (``p_T`` the target).
* ``lateral_error_{mean,p95}_m``: same window, where the target's horizontal speed
  exceeds ``MOVING_SPEED``: ``|(p - p_T)_xy x u|``, the horizontal offset perpendicular
  to the target's direction of travel ``u = v_T,xy / |v_T,xy|``.
* ``lateral_path_error_{mean,p95}_m`` and ``lateral_in_corridor_share``: the same steps,
  the offset as the paper measures it, from the target's path: the horizontal distance
  from ``p`` to the polyline of the target's positions so far, and the share of those
  steps within ``CORRIDOR_HALF_WIDTH_M`` of it (the paper's 1.2 m corridor).  Unlike
  ``lateral_error_*``, a vehicle following the path round a corner reads 0.
* ``min_clearance_m``: minimum of ``nearest_obstacle`` (body centre to nearest surface).
* ``velocity_{mean,max}``: ``|v_W|`` [m/s].
* ``effort_{mean,max}``: specific force ``|a_W + g e_z|`` [m/s^2] (``a_W`` the step's mean
  linear acceleration); hovering reads ``g``, as the paper's Table I does (~10.3).
* ``pitch_{mean,max}_deg``: ``|pitch|`` of ``q_W`` (intrinsic Z-Y-X) [deg].
* ``flight_velocity_{mean,max}``, ``flight_effort_{mean,max}``,
  ``flight_pitch_{mean,max}_deg``: the same three over the flight phase, the steps from
  the first whose horizontal speed exceeds ``MOVING_SPEED`` on (transit and tracking,
  not the hover before take-off): the paper's Table I columns.
* ``cruise_s``, ``cruise_speed_mean``, ``cruise_speed_p90``, ``cruise_in_band_share``,
  ``cruise_at_speed_share``, ``success_at_speed``: the speed actually flown against the
  commanded cruise speed ``S`` (the task's ``speed``, the env keyword ``speed``).  The
  cruise phase is the search phase (the whole flight of a traverse task) from
  ``S / CRUISE_RAMP_ACCEL`` seconds after take-off on (the first step whose horizontal
  speed exceeds ``MOVING_SPEED``): the time to reach ``S`` at a nominal 0.3 g is allowed
  for.  Over its steps, the horizontal ground speed's mean and 90th percentile, the
  share within 10 % of ``S`` (``cruise_in_band_share``: ``0.9 S <= |v_xy| <= 1.1 S``)
  and the share at ``>= AT_SPEED_FRACTION * S`` (``cruise_at_speed_share``).
  ``success_at_speed``: a success whose cruise phase lasted at least ``MIN_CRUISE_S``
  and spent at least ``AT_SPEED_SHARE`` of its steps at ``>= AT_SPEED_FRACTION * S``; an
  episode that found its target before it could cruise does not count.  ``None`` for an
  episode that never took off.
* ``heading_error_{mean,max}_deg``: search phase, ``|wrap(yaw - start_yaw)|`` [deg],
  the body heading against the take-off heading (ground truth).
* ``course_error_{mean,max}_deg``: search phase where the horizontal speed exceeds
  ``MOVING_SPEED``, ``|wrap(atan2(v_y, v_x) - start_yaw)|`` [deg].
* ``blind_course_share``: of the steps whose horizontal speed exceeds ``MOVING_SPEED``,
  the share whose horizontal velocity points outside the depth camera's horizontal field
  of view about the body heading (:func:`hunt_env.camera.course_outside_view`, 87 deg):
  flight the policy cannot see ahead of.
* ``policy_ms_{mean,p95,max}``: wall time of ``policy.act`` per step [ms] (a timing: not
  reproducible, kept apart from the other figures by the leaderboard).
* ``filter_intervention_rate``, ``filter_mean_action_change``: from a safety-filtered
  policy's ``filter_stats`` (``interventions / steps`` and ``mean_action_change``).
* ``filter_infeasible_rate``: share of filter steps where no action was admissible and
  the brake flew; ``filter_pass``, ``filter_filtered``, ``filter_infeasible``,
  ``filter_solver_failed``: the filter's steps per status
  (:data:`policies.safety_filter.policy.FILTER_STATUSES`).
* ``nmpc_failed`` (failed solves), ``nmpc_fallbacks`` (steps flown on a fallback:
  shifted previous plan or brake), ``nmpc_fallback_brake`` (of which braking): from the
  expert's ``stats``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from hunt_env.camera import CameraParams, course_outside_view
from hunt_env.frames import quat_to_euler, wrap_angle
from hunt_env.tasks import REWARD_VERSION
from hunt_env.vehicle import STANDARD_GRAVITY
from policies.safety_filter.policy import FILTER_STATUSES

__all__ = [
    "episode_metrics",
    "METRIC_KEYS",
    "FLIGHT_KEYS",
    "TIMING_KEYS",
    "OUTCOMES",
    "SETTLE_S",
    "MOVING_SPEED",
    "CRUISE_RAMP_ACCEL",
    "AT_SPEED_FRACTION",
    "AT_SPEED_SHARE",
    "MIN_CRUISE_S",
    "CRUISE_KEYS",
    "cruise_mask",
    "GRAVITY",
]

GRAVITY = STANDARD_GRAVITY
#: Settling time after acquisition before tracking errors count [s].
SETTLE_S = 2.0
#: Speed above which a direction of travel is defined [m/s].
MOVING_SPEED = 0.5
#: Nominal acceleration to the commanded cruise speed: the cruise phase starts
#: ``speed / CRUISE_RAMP_ACCEL`` after take-off [m/s^2] (about 0.3 g).
CRUISE_RAMP_ACCEL = 3.0
#: Share of the commanded speed that counts as flying at it.
AT_SPEED_FRACTION = 0.9
#: Share of the cruise phase an episode must fly at ``AT_SPEED_FRACTION`` of the command
#: for its success to count as a success at that speed.
AT_SPEED_SHARE = 0.5
#: Shortest cruise phase of a success at speed [s].
MIN_CRUISE_S = 1.0
#: The depth camera's horizontal field of view [rad] (``blind_course_share``).
DEPTH_FOV_H = CameraParams.fov_h
OUTCOMES = ("success", "crash", "timeout")
#: Half the paper's pursuit corridor (1.2 m wide) [m].
CORRIDOR_HALF_WIDTH_M = 0.6
#: Steps per block of the path-offset computation (bounds its memory).
_PATH_BLOCK = 256
#: Slack on the settling window's start, so that a step at exactly ``SETTLE_S`` counts [s].
_TIME_TOLERANCE_S = 1e-9

#: The velocity, effort and pitch figures over the flight phase (the paper's Table I columns).
FLIGHT_KEYS = (
    "flight_velocity_mean",
    "flight_velocity_max",
    "flight_effort_mean",
    "flight_effort_max",
    "flight_pitch_mean_deg",
    "flight_pitch_max_deg",
)
#: The speed flown against the commanded cruise speed.
CRUISE_KEYS = (
    "cruise_s",
    "cruise_speed_mean",
    "cruise_speed_p90",
    "cruise_in_band_share",
    "cruise_at_speed_share",
    "success_at_speed",
)
#: Every metric :func:`episode_metrics` returns, in report order.
METRIC_KEYS = (
    "outcome",
    "success",
    "crash",
    "timeout",
    "termination",
    "return",
    "reward_version",
    "duration_s",
    "steps",
    "distance_m",
    "time_to_acquire_s",
    "tracking_error_mean_m",
    "tracking_error_p95_m",
    "lateral_error_mean_m",
    "lateral_error_p95_m",
    "lateral_path_error_mean_m",
    "lateral_path_error_p95_m",
    "lateral_in_corridor_share",
    "min_clearance_m",
    "velocity_mean",
    "velocity_max",
    "effort_mean",
    "effort_max",
    "pitch_mean_deg",
    "pitch_max_deg",
    *FLIGHT_KEYS,
    *CRUISE_KEYS,
    "heading_error_mean_deg",
    "heading_error_max_deg",
    "course_error_mean_deg",
    "course_error_max_deg",
    "blind_course_share",
    "policy_ms_mean",
    "policy_ms_p95",
    "policy_ms_max",
    "filter_intervention_rate",
    "filter_mean_action_change",
    "filter_infeasible_rate",
    *(f"filter_{status}" for status in FILTER_STATUSES),
    "nmpc_failed",
    "nmpc_fallbacks",
    "nmpc_fallback_brake",
)
#: The wall-clock metrics (not reproducible run to run).
TIMING_KEYS = ("policy_ms_mean", "policy_ms_p95", "policy_ms_max")


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if x.size else None


def _max(x: np.ndarray) -> float | None:
    return float(np.max(x)) if x.size else None


def _p95(x: np.ndarray) -> float | None:
    return float(np.percentile(x, 95)) if x.size else None


def _vectors(infos, key: str) -> np.ndarray:
    """(n, 3) array of ``info[key]``, NaN rows where it is ``None``."""
    out = np.full((len(infos), 3), np.nan)
    for k, info in enumerate(infos):
        v = info.get(key)
        if v is not None:
            out[k] = v
    return out


def _filter_figures(filter_stats: dict | None) -> tuple[float | None, float | None]:
    if not filter_stats:
        return None, None
    rate = filter_stats.get("intervention_rate")
    steps = filter_stats.get("steps")
    if rate is None and steps:
        rate = filter_stats.get("interventions", 0) / steps
    change = filter_stats.get("mean_action_change")
    if change is None and steps and "action_change_sum" in filter_stats:
        change = filter_stats["action_change_sum"] / steps
    return (None if rate is None else float(rate)), (None if change is None else float(change))


def episode_metrics(
    infos: Sequence[dict],
    task: Any,
    *,
    rewards: Sequence[float] | None = None,
    step_ms: Sequence[float] | None = None,
    policy_stats: dict | None = None,
    filter_stats: dict | None = None,
    gravity: float = GRAVITY,
) -> dict[str, Any]:
    """The metrics of one episode (definitions in the module docstring).

    :param infos: the reset info followed by one info per step.
    :param task: the task's :class:`hunt_env.tasks.TaskSpec` (``standoff_xy``,
        ``standoff_z`` [m] and the commanded ``speed`` [m/s] are read).
    :param rewards: the per-step rewards, for ``return``.
    :param step_ms: wall time of each ``policy.act`` call [ms].
    :param policy_stats: the policy's ``stats`` dict (the expert's NMPC counters).
    :param filter_stats: a safety-filtered policy's ``filter_stats`` dict.
    :param gravity: ``g`` [m/s^2] for the specific force.
    :return: a dict with every key of :data:`METRIC_KEYS`.
    """
    if not infos:
        raise ValueError("infos is empty: pass the reset info followed by one info per step")
    m: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
    steps = list(infos[1:])
    p_all = np.array([i["p_W"] for i in infos], dtype=float).reshape(-1, 3)
    _outcome(m, infos, steps, p_all, rewards)
    _counters(m, step_ms, policy_stats, filter_stats)
    if not steps:
        return m

    t = np.array([i["t"] for i in steps], dtype=float)
    phase = np.array([i["phase"] for i in steps])
    _tracking(m, steps, t, p_all[1:], phase, task)
    _flight(m, steps, phase, float(infos[0].get("start_yaw", 0.0)), gravity)
    speed = getattr(task, "speed", None)
    if speed is not None:
        _cruise(m, t, np.array([i["v_W"] for i in steps], dtype=float).reshape(-1, 3), phase, float(speed))
    return m


def cruise_mask(t: np.ndarray, speed_xy: np.ndarray, phase: np.ndarray, speed: float) -> np.ndarray | None:
    """The steps of the cruise phase (module docstring), or ``None`` where the vehicle
    never took off.

    :param t: the steps' times [s]; :param speed_xy: their horizontal ground speeds [m/s];
    :param phase: their task phases; :param speed: the commanded cruise speed [m/s].
    """
    moving = np.flatnonzero(speed_xy > MOVING_SPEED)
    if not moving.size:
        return None
    start = t[int(moving[0])] + speed / CRUISE_RAMP_ACCEL
    return (phase == "search") & (t >= start - _TIME_TOLERANCE_S)


def _cruise(m: dict, t: np.ndarray, v: np.ndarray, phase: np.ndarray, speed: float) -> None:
    """The speed flown over the cruise phase against the command ``speed``."""
    speed_xy = np.hypot(v[:, 0], v[:, 1])
    cruise = cruise_mask(t, speed_xy, phase, speed)
    if cruise is None:
        return
    flown = speed_xy[cruise]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    m["cruise_s"] = float(flown.size * dt)
    at_speed = None
    if flown.size:
        m["cruise_speed_mean"] = _mean(flown)
        m["cruise_speed_p90"] = float(np.percentile(flown, 90))
        m["cruise_in_band_share"] = float(np.mean(np.abs(flown - speed) <= 0.1 * speed))
        at_speed = float(np.mean(flown >= AT_SPEED_FRACTION * speed))
        m["cruise_at_speed_share"] = at_speed
    m["success_at_speed"] = bool(
        m["success"] and m["cruise_s"] >= MIN_CRUISE_S - _TIME_TOLERANCE_S and (at_speed or 0.0) >= AT_SPEED_SHARE
    )


def _outcome(
    m: dict, infos: Sequence[dict], steps: list[dict], p_all: np.ndarray, rewards: Sequence[float] | None
) -> None:
    """``outcome`` and its flags, ``termination``, ``steps``, ``duration_s``, ``return``, ``distance_m``."""
    last = infos[-1]
    termination = last.get("termination") if steps else None
    outcome = None
    if termination is not None:
        outcome = "success" if termination == "success" else "timeout" if termination == "timeout" else "crash"
    m.update(outcome=outcome, termination=termination, steps=len(steps), duration_s=float(last["t"]))
    for o in OUTCOMES:
        m[o] = outcome == o
    if rewards is not None:
        m["return"] = float(np.sum(rewards))
        m["reward_version"] = REWARD_VERSION
    m["distance_m"] = float(np.sum(np.linalg.norm(np.diff(p_all, axis=0), axis=1)))


def _counters(m: dict, step_ms, policy_stats: dict | None, filter_stats: dict | None) -> None:
    """The policy's step times, the filter's interventions and the expert's NMPC counters."""
    if step_ms is not None and len(step_ms):
        ms = np.asarray(step_ms, dtype=float)
        m.update(policy_ms_mean=_mean(ms), policy_ms_p95=_p95(ms), policy_ms_max=_max(ms))
    m["filter_intervention_rate"], m["filter_mean_action_change"] = _filter_figures(filter_stats)
    if filter_stats and all(s in filter_stats for s in FILTER_STATUSES):
        for status in FILTER_STATUSES:
            m[f"filter_{status}"] = int(filter_stats[status])
        steps = sum(m[f"filter_{s}"] for s in FILTER_STATUSES)
        m["filter_infeasible_rate"] = m["filter_infeasible"] / steps if steps else None
    if policy_stats is not None and "nmpc_failed" in policy_stats:
        m["nmpc_failed"] = int(policy_stats.get("nmpc_failed", 0))
        m["nmpc_fallbacks"] = int(policy_stats.get("fallback_shift", 0) + policy_stats.get("fallback_brake", 0))
        m["nmpc_fallback_brake"] = int(policy_stats.get("fallback_brake", 0))


def _tracking(m: dict, steps: list[dict], t: np.ndarray, p: np.ndarray, phase: np.ndarray, task: Any) -> None:
    """Acquisition and tracking errors: ``time_to_acquire_s``, ``tracking_error_*``, ``lateral_error_*``."""
    track = phase == "track"
    if not track.any():
        return
    t_acq = float(t[track][0])
    m["time_to_acquire_s"] = t_acq
    p_T = _vectors(steps, "target_p_W")
    v_T = _vectors(steps, "target_v_W")
    window = track & (t >= t_acq + SETTLE_S - _TIME_TOLERANCE_S) & np.isfinite(p_T[:, 0])
    d = p[window] - p_T[window]
    e_xy = np.hypot(d[:, 0], d[:, 1]) - float(task.standoff_xy)
    e_z = d[:, 2] - float(task.standoff_z)
    err = np.hypot(e_xy, e_z)
    m.update(tracking_error_mean_m=_mean(err), tracking_error_p95_m=_p95(err))
    vt = v_T[window]
    vt = np.where(np.isfinite(vt), vt, 0.0)
    speed_T = np.hypot(vt[:, 0], vt[:, 1])
    moving = speed_T > MOVING_SPEED
    if moving.any():
        u = vt[moving, :2] / speed_T[moving, None]
        lateral = np.abs(d[moving, 0] * u[:, 1] - d[moving, 1] * u[:, 0])
        m.update(lateral_error_mean_m=_mean(lateral), lateral_error_p95_m=_p95(lateral))
        known = np.isfinite(p_T[:, 0])
        path, upto = p_T[known, :2], np.cumsum(known) - 1  # the target's positions so far
        scored = np.flatnonzero(window)[moving]
        offset = path_offsets(p[scored, :2], path, upto[scored])
        m.update(
            lateral_path_error_mean_m=_mean(offset),
            lateral_path_error_p95_m=_p95(offset),
            lateral_in_corridor_share=float(np.mean(offset <= CORRIDOR_HALF_WIDTH_M)),
        )


def path_offsets(points: np.ndarray, path: np.ndarray, upto: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (N, 2) to the polyline ``path[: upto[i] + 1]``
    (M, 2): the nearest of its segments, or its single point."""
    points, path, upto = np.asarray(points, float), np.asarray(path, float), np.asarray(upto, int)
    out = np.empty(len(points))
    if len(path) == 1:
        return np.hypot(*(points - path[0]).T)
    a, ab = path[:-1], np.diff(path, axis=0)
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    for lo in range(0, len(points), _PATH_BLOCK):
        q = points[lo : lo + _PATH_BLOCK, None, :]  # (B, 1, 2)
        s = np.clip(np.einsum("bmj,mj->bm", q - a, ab) / ab2, 0.0, 1.0)
        dist = np.hypot(*(q - (a + s[..., None] * ab)).transpose(2, 0, 1))
        segment = np.arange(len(a))[None, :]
        dist = np.where(segment < np.maximum(upto[lo : lo + _PATH_BLOCK, None], 1), dist, np.inf)
        out[lo : lo + _PATH_BLOCK] = dist.min(axis=1)
    return out


def _flight(m: dict, steps: list[dict], phase: np.ndarray, start_yaw: float, gravity: float) -> None:
    """Clearance, velocity, effort, pitch, heading and course errors."""
    v = np.array([i["v_W"] for i in steps], dtype=float).reshape(-1, 3)
    a = np.array([i["a_W"] for i in steps], dtype=float).reshape(-1, 3)
    clearance = np.array([i["nearest_obstacle"] for i in steps], dtype=float)
    m["min_clearance_m"] = float(np.min(clearance))
    speed = np.linalg.norm(v, axis=1)
    m.update(velocity_mean=_mean(speed), velocity_max=_max(speed))
    specific_force = np.linalg.norm(a + np.array([0.0, 0.0, gravity]), axis=1)
    m.update(effort_mean=_mean(specific_force), effort_max=_max(specific_force))

    euler = np.array([quat_to_euler(np.asarray(i["q_W"], dtype=float)) for i in steps]).reshape(-1, 3)
    pitch = np.degrees(np.abs(euler[:, 1]))
    m.update(pitch_mean_deg=_mean(pitch), pitch_max_deg=_max(pitch))
    speed_xy = np.hypot(v[:, 0], v[:, 1])
    moving = np.flatnonzero(speed_xy > MOVING_SPEED)
    if moving.size:
        f = slice(int(moving[0]), None)
        m.update(
            flight_velocity_mean=_mean(speed[f]),
            flight_velocity_max=_max(speed[f]),
            flight_effort_mean=_mean(specific_force[f]),
            flight_effort_max=_max(specific_force[f]),
            flight_pitch_mean_deg=_mean(pitch[f]),
            flight_pitch_max_deg=_max(pitch[f]),
        )
    search = phase == "search"
    heading = np.degrees(np.abs(wrap_angle(euler[search, 2] - start_yaw)))
    m.update(heading_error_mean_deg=_mean(heading), heading_error_max_deg=_max(heading))
    flying = search & (speed_xy > MOVING_SPEED)
    course = np.degrees(np.abs(wrap_angle(np.arctan2(v[flying, 1], v[flying, 0]) - start_yaw)))
    m.update(course_error_mean_deg=_mean(course), course_error_max_deg=_max(course))
    q = np.array([i["q_W"] for i in steps], dtype=float).reshape(-1, 4)
    blind = course_outside_view(v, q, DEPTH_FOV_H, MOVING_SPEED)  # False where not moving
    m["blind_course_share"] = float(blind.sum() / moving.size) if moving.size else None

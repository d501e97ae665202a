"""Per-episode metrics against hand-computed values on synthetic info sequences."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from eval.metrics import METRIC_KEYS, episode_metrics
from hunt_env.camera import course_outside_view
from hunt_env.frames import quat_from_euler
from hunt_env.tasks import REWARD_VERSION

TASK = SimpleNamespace(standoff_xy=3.0, standoff_z=1.0)
G = 9.81


def info(
    t,
    p,
    v=(0, 0, 0),
    a=(0, 0, 0),
    yaw_deg=0.0,
    pitch_deg=0.0,
    phase="search",
    termination=None,
    clearance=3.0,
    target=None,
    target_v=None,
):
    return {
        "t": float(t),
        "p_W": np.array(p, float),
        "v_W": np.array(v, float),
        "a_W": np.array(a, float),
        "q_W": quat_from_euler(0.0, math.radians(pitch_deg), math.radians(yaw_deg)),
        "phase": phase,
        "termination": termination,
        "nearest_obstacle": float(clearance),
        "target_p_W": None if target is None else np.array(target, float),
        "target_v_W": None if target_v is None else np.array(target_v, float),
        "start_yaw": 0.0,
    }


def test_search_episode_that_crashes():
    infos = [
        info(0, (0, 0, 2)),
        info(1, (3, 4, 2), v=(3, 4, 0), yaw_deg=30, clearance=2.0),
        info(2, (3, 4, 0), a=(0, 0, -G), pitch_deg=10, clearance=0.5, termination="floor"),
    ]
    m = episode_metrics(infos, TASK, rewards=[1.0, -50.0], step_ms=[1.0, 3.0])
    assert set(m) == set(METRIC_KEYS)
    assert (m["outcome"], m["success"], m["crash"], m["timeout"], m["termination"]) == (
        "crash",
        False,
        True,
        False,
        "floor",
    )
    assert m["return"] == -49.0 and m["steps"] == 2 and m["duration_s"] == 2.0
    assert m["reward_version"] == REWARD_VERSION
    assert m["distance_m"] == pytest.approx(5.0 + 2.0)
    assert m["velocity_mean"] == pytest.approx(2.5) and m["velocity_max"] == pytest.approx(5.0)
    assert m["effort_mean"] == pytest.approx(G / 2) and m["effort_max"] == pytest.approx(G)  # |a + g e_z|
    assert m["pitch_mean_deg"] == pytest.approx(5.0) and m["pitch_max_deg"] == pytest.approx(10.0)
    assert m["heading_error_mean_deg"] == pytest.approx(15.0) and m["heading_error_max_deg"] == pytest.approx(30.0)
    # Course only where moving (> 0.5 m/s): the first step, atan2(4, 3).
    assert m["course_error_mean_deg"] == pytest.approx(math.degrees(math.atan2(4, 3)))
    assert m["blind_course_share"] == 0.0  # 53 deg course, 30 deg heading: 23 deg off, inside 87 / 2
    assert m["min_clearance_m"] == 0.5
    assert m["policy_ms_mean"] == 2.0 and m["policy_ms_max"] == 3.0 and m["policy_ms_p95"] == pytest.approx(2.9)
    for k in (
        "time_to_acquire_s",
        "tracking_error_mean_m",
        "lateral_error_mean_m",
        "filter_intervention_rate",
        "nmpc_failed",
    ):
        assert m[k] is None


def test_blind_course_share_counts_flight_outside_the_cameras_view():
    infos = [info(0, (0, 0, 2))]
    for k, (course_deg, yaw_deg, speed) in enumerate([(0, 0, 2), (60, 0, 2), (-50, 0, 2), (40, 0, 2), (90, 0, 0.3),
                                                      (200, 170, 2)]):  # fmt: skip
        c = math.radians(course_deg)
        infos.append(info(k + 1, (k, 0, 2), v=(speed * math.cos(c), speed * math.sin(c), 0), yaw_deg=yaw_deg))
    m = episode_metrics(infos, TASK, rewards=[0.0] * 6)
    # moving: five steps (0.3 m/s is not); outside 43.5 deg: 60 and -50 (200 - 170 = 30 is inside)
    assert m["blind_course_share"] == pytest.approx(2 / 5)
    v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    q_back = [0.0, 0.0, 0.0, 1.0]  # yaw 180 deg
    np.testing.assert_array_equal(course_outside_view(v, q_back, math.radians(87), 0.5), [True, True, False])
    np.testing.assert_array_equal(course_outside_view(v, q_back, math.radians(190), 0.5), [True, False, False])
    np.testing.assert_array_equal(course_outside_view(v, q_back, math.radians(87), 1.0), [False, False, False])


def test_table_i_columns_are_over_the_flight_phase():
    # Two steps of hover (vertical climb only: no horizontal speed), then two of flight.
    infos = [
        info(0, (0, 0, 0)),
        info(1, (0, 0, 1), v=(0, 0, 0.4), pitch_deg=1),
        info(2, (0, 0, 2), v=(0.3, 0, 0.2), pitch_deg=2),
        info(3, (4, 0, 2), v=(4, 0, 0), a=(3, 0, 0), pitch_deg=20),
        info(4, (10, 0, 2), v=(6, 0, 0), pitch_deg=10, termination="success"),
    ]
    m = episode_metrics(infos, TASK)
    assert m["velocity_mean"] == pytest.approx((0.4 + math.hypot(0.3, 0.2) + 4 + 6) / 4)
    assert m["flight_velocity_mean"] == pytest.approx(5.0) and m["flight_velocity_max"] == pytest.approx(6.0)
    assert m["flight_effort_mean"] == pytest.approx((math.hypot(3, G) + G) / 2)
    assert m["flight_effort_max"] == pytest.approx(math.hypot(3, G))
    assert m["flight_pitch_mean_deg"] == pytest.approx(15.0) and m["flight_pitch_max_deg"] == pytest.approx(20.0)
    assert m["pitch_mean_deg"] == pytest.approx(33 / 4)
    # Never moving horizontally: no flight phase.
    hover = episode_metrics([info(0, (0, 0, 0)), info(1, (0, 0, 1), v=(0, 0, 1), termination="timeout")], TASK)
    assert hover["flight_velocity_mean"] is None and hover["velocity_mean"] == pytest.approx(1.0)


def test_tracking_errors_after_the_settling_time():
    T, vT = (10, 0, 0), (1, 0, 0)
    infos = [
        info(0, (0, 0, 2)),
        info(1, (1, 0, 2), yaw_deg=10, target=T, target_v=vT),
        info(2, (2, 0, 2), yaw_deg=90, phase="track", target=T, target_v=vT),  # acquired at t = 2
        info(3, (-10, 0, 5), yaw_deg=90, phase="track", target=T, target_v=vT),  # settling: not scored
        # Scored from t = 4: d = p - target.
        info(4, (7, 4, 1), phase="track", target=T, target_v=vT),  # d=(-3,4,1): |e| = |[5-3, 0]| = 2; lateral 4
        info(5, (7, 0, 1), phase="track", target=T, target_v=(0, 0, 0)),  # |e| = 0; target still: no lateral
        info(6, (6, 0, 1), phase="track", target=T, target_v=vT, termination="success"),  # |e| = 1; lateral 0
    ]
    m = episode_metrics(infos, TASK)
    assert m["outcome"] == "success" and m["success"] and not m["crash"] and not m["timeout"]
    assert m["time_to_acquire_s"] == 2.0
    assert m["tracking_error_mean_m"] == pytest.approx(1.0)
    assert m["tracking_error_p95_m"] == pytest.approx(1.9)  # percentile of [0, 1, 2]
    assert m["lateral_error_mean_m"] == pytest.approx(2.0)
    assert m["lateral_error_p95_m"] == pytest.approx(3.8)  # percentile of [0, 4]
    # Heading error only while searching (the t = 1 step).
    assert m["heading_error_mean_deg"] == pytest.approx(10.0) and m["heading_error_max_deg"] == pytest.approx(10.0)
    assert m["course_error_mean_deg"] is None  # v = 0 throughout


def test_vertical_standoff_and_lateral_geometry():
    T = (0, 0, 0)
    infos = [info(0, (0, 0, 5))] + [
        info(1, (0, 5, 5), phase="track", target=T, target_v=(0, 2, 0)),  # along the target's travel
        info(3, (4, 0, 2), phase="track", target=T, target_v=(0, 2, 0), termination="timeout"),
    ]
    m = episode_metrics(infos, TASK)
    assert m["outcome"] == "timeout" and m["timeout"]
    assert m["time_to_acquire_s"] == 1.0
    # Only t = 3 is past the settle: e = [4 - 3, 2 - 1] -> |e| = sqrt(2); lateral |d_x| = 4.
    assert m["tracking_error_mean_m"] == pytest.approx(math.sqrt(2.0))
    assert m["lateral_error_mean_m"] == pytest.approx(4.0)


def test_policy_and_filter_counters_and_unfinished_episode():
    infos = [info(0, (0, 0, 2)), info(1, (0, 0, 2))]  # no termination: the episode did not finish
    m = episode_metrics(
        infos,
        TASK,
        policy_stats={"nmpc_failed": 4, "fallback_shift": 3, "fallback_brake": 1, "switches": 2},
        filter_stats={"steps": 10, "interventions": 4, "mean_action_change": 0.05},
    )
    assert m["outcome"] is None and not (m["success"] or m["crash"] or m["timeout"])
    assert (m["nmpc_failed"], m["nmpc_fallbacks"], m["nmpc_fallback_brake"]) == (4, 4, 1)
    assert m["filter_intervention_rate"] == pytest.approx(0.4) and m["filter_mean_action_change"] == 0.05
    m = episode_metrics(infos, TASK, filter_stats={"intervention_rate": 0.25, "steps": 8, "action_change_sum": 0.8})
    assert m["filter_intervention_rate"] == 0.25 and m["filter_mean_action_change"] == pytest.approx(0.1)
    only_reset = episode_metrics(infos[:1], TASK)
    assert only_reset["steps"] == 0 and only_reset["distance_m"] == 0.0 and only_reset["velocity_mean"] is None
    with pytest.raises(ValueError, match="infos is empty"):
        episode_metrics([], TASK)


def test_filter_status_counts_and_infeasible_rate():
    infos = [info(0, (0, 0, 2)), info(1, (0, 0, 2))]
    stats = {"steps": 20, "interventions": 9, "mean_action_change": 0.1}
    stats.update({"pass": 11, "filtered": 6, "infeasible": 2, "solver_failed": 1})
    m = episode_metrics(infos, TASK, filter_stats=stats)
    assert (m["filter_pass"], m["filter_filtered"], m["filter_infeasible"], m["filter_solver_failed"]) == (11, 6, 2, 1)
    assert m["filter_infeasible_rate"] == pytest.approx(0.1)
    # Without per-status counts (an older or third-party filter) the figures are absent, not zero.
    m = episode_metrics(infos, TASK, filter_stats={"steps": 20, "interventions": 9})
    assert m["filter_infeasible_rate"] is None and m["filter_infeasible"] is None
    assert episode_metrics(infos, TASK)["filter_pass"] is None


def test_returns_of_an_older_reward_are_not_summarised():
    from eval.summary import summarize

    def rec(seed, ret, version):
        m = {"outcome": "timeout", "timeout": True, "termination": "timeout", "return": ret}
        if version is not None:
            m["reward_version"] = version
        return {"seed": seed, "status": "ok", "wall_s": 1.0, "metrics": m}

    today = [rec(k, 1.0 + k, REWARD_VERSION) for k in range(4)]
    older = [rec(10, 500.0, None), rec(11, 400.0, REWARD_VERSION - 1)]
    s = summarize(today + older)
    assert s["episodes"] == 6 and s["return_iqm"]["n"] == 4
    assert s["return_iqm"]["value"] == pytest.approx(2.5)  # IQM of 1, 2, 3, 4
    assert summarize(older)["return_iqm"]["value"] is None


def test_path_offset_follows_the_target_round_a_corner():
    """The target drives east then turns north; a vehicle on its path behind the corner
    reads 0 from the path where the perpendicular-to-velocity error reads its distance."""
    from eval.metrics import path_offsets

    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    pts = np.array([[5.0, 0.3], [8.0, 0.0], [5.0, 2.0], [10.5, 5.0]])
    np.testing.assert_allclose(path_offsets(pts, path, np.array([1, 2, 2, 2])), [0.3, 0.0, 2.0, 0.5])
    # Only the path driven so far counts: with one segment, (10.5, 5) is 5.02 m from it.
    assert path_offsets(pts[3:], path, np.array([1]))[0] == pytest.approx(math.hypot(0.5, 5.0))
    assert path_offsets(pts[:1], path[:1], np.array([0]))[0] == pytest.approx(math.hypot(5.0, 0.3))

    def target_at(t):  # 2 m/s east for 6 s, then north
        return np.array([2.0 * t, 0.0, 0.0]) if t <= 6 else np.array([12.0, 2.0 * (t - 6), 0.0])

    infos = [info(0, (0, 0, 1))]
    for k in range(1, 13):  # the vehicle where the target was 2 s ago, 0.4 m off on odd steps
        tv = (2.0, 0, 0) if k <= 6 else (0, 2.0, 0)
        p = target_at(max(k - 2, 1)) + np.array([0.0, 0.4 if k % 2 else 0.0, 1.0])
        infos.append(info(k, tuple(p), phase="track", target=tuple(target_at(k)), target_v=tv))
    infos[-1]["termination"] = "timeout"
    m = episode_metrics(infos, TASK)
    # Scored from t = 3 (acquired at 1, settled 2 s later): 10 steps; t = 3, 5, 7 are 0.4 m
    # off the path, t = 9 and 11 on its north leg 0.4 m along it (0 off).
    assert m["lateral_path_error_mean_m"] == pytest.approx(0.4 * 3 / 10)
    assert m["lateral_in_corridor_share"] == 1.0
    # The perpendicular error reads 2 m at t = 7 (the target turned, the vehicle not yet).
    assert m["lateral_error_p95_m"] > 1.0 > m["lateral_path_error_p95_m"]


def _cruise_episode(speeds, dt=0.1, phase_at=None, termination="success"):
    """A traverse-like episode along x with the given horizontal speeds per step (the
    search phase throughout, or until step ``phase_at``)."""
    infos, x = [info(0, (0, 0, 2))], 0.0
    for k, s in enumerate(speeds, start=1):
        x += s * dt
        last = k == len(speeds)
        phase = "track" if phase_at is not None and k >= phase_at else "search"
        infos.append(info(k * dt, (x, 0, 2), v=(s, 0, 0), phase=phase, termination=termination if last else None))
    return infos


def test_cruise_phase_starts_after_the_ramp_and_counts_the_speed_flown():
    """Commanded 6 m/s: take-off at t = 0.1 s (the first step above 0.5 m/s), the cruise
    phase from 0.1 + 6 / 3 = 2.1 s on; 20 steps before it ramp up (not counted), then 30
    steps at 6.0, 10 at 5.0 (outside the 10 % band, below 0.9 S) and 10 at 6.5 (in the band)."""
    from eval.metrics import AT_SPEED_FRACTION, CRUISE_RAMP_ACCEL

    assert (CRUISE_RAMP_ACCEL, AT_SPEED_FRACTION) == (3.0, 0.9)
    ramp = list(np.linspace(1.0, 6.0, 20))
    cruise = [6.0] * 30 + [5.0] * 10 + [6.5] * 10
    m = episode_metrics(_cruise_episode(ramp + cruise), SimpleNamespace(standoff_xy=3.0, standoff_z=1.0, speed=6.0))
    # Steps at t = 2.1 ... 7.0 s: the 20 ramp steps end at t = 2.0 s.
    assert m["cruise_s"] == pytest.approx(5.0)
    assert m["cruise_speed_mean"] == pytest.approx((30 * 6.0 + 10 * 5.0 + 10 * 6.5) / 50)
    assert m["cruise_speed_p90"] == pytest.approx(np.percentile(cruise, 90))
    assert m["cruise_in_band_share"] == pytest.approx(40 / 50)
    assert m["cruise_at_speed_share"] == pytest.approx(40 / 50)
    assert m["success_at_speed"] is True


def test_a_slow_success_or_one_without_cruise_is_not_a_success_at_speed():
    task = SimpleNamespace(standoff_xy=3.0, standoff_z=1.0, speed=8.0)
    slow = episode_metrics(_cruise_episode([5.5] * 80), task)  # 0.69 S throughout
    assert slow["success"] and slow["cruise_at_speed_share"] == 0.0 and slow["success_at_speed"] is False
    assert slow["cruise_speed_p90"] == pytest.approx(5.5)
    # The target found 2.5 s after take-off: 8 / 3 = 2.67 s of ramp leave no cruise.
    early = episode_metrics(_cruise_episode([8.0] * 80, phase_at=25), task)
    assert early["cruise_s"] == 0.0 and early["cruise_speed_mean"] is None and early["success_at_speed"] is False
    crashed = episode_metrics(_cruise_episode([8.0] * 80, termination="collision"), task)
    assert crashed["cruise_at_speed_share"] == 1.0 and crashed["success_at_speed"] is False
    hovering = episode_metrics(_cruise_episode([0.0] * 20), task)
    assert hovering["cruise_s"] is None and hovering["success_at_speed"] is None
    assert episode_metrics(_cruise_episode([8.0] * 80), TASK)["cruise_s"] is None  # no commanded speed: not defined

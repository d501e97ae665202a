"""The CBF safety filter: unchanged safe actions, feasible rows respected, infeasible
problems brake, one state/action pair each row kind rejects and one it admits (points,
ground, tilt, rate, speed, unseen space), the brake's own invariance on a grid of
states, the look-ahead model against the onboard rate loop, and in closed loop a
controller that ignores obstacles kept off a wall and random policies kept from crashing.

The filters here evaluate the look-ahead on CasADi's virtual machine (``codegen=False``:
no compile in the fast suite); one slow test checks the compiled rows against it."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

import hunt_env
from controllers.cascade import CascadeController
from controllers.hunt.model import NX, OMEGA_B, Q_RB, V_RB
from hunt_env.actions import ACTIONS
from hunt_env.env import HuntEnv
from hunt_env.frames import quat_to_rotmat
from hunt_env.vehicle import VehicleParams, allocation_matrix, rate_controller
from policies.base import Policy
from policies.bench import benchmark_filter
from policies.safety_filter import (
    OnboardEstimate,
    SafePolicy,
    SafetyFilter,
    SafetyFilterConfig,
    SafetyFilterWrapper,
    brake_function,
    onboard_rate_loop,
)
from policies.safety_filter.model import BRAKE_MIN_LIFT, brake_ctbr, brake_motor_thrusts
from tests.conftest import open_scene, wall

VEH = VehicleParams()
HOVER_CTBR = np.array([-0.5, 0.0, 0.0, 0.0])
CFG = SafetyFilterConfig(codegen=False)


@pytest.fixture(scope="module")
def filters():
    return {at: SafetyFilter(VEH, at, CFG) for at in ("ctbr", "thrusts")}


def state(v=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)):
    x = np.zeros(NX)
    x[V_RB] = v
    x[Q_RB] = q
    x[OMEGA_B] = omega
    return x


def tilted(axis: int, deg: float) -> tuple[float, float, float, float]:
    """``q_RB`` of a rotation by ``deg`` about body axis ``axis`` (0 roll, 1 pitch: + is nose down)."""
    q = [math.cos(math.radians(deg) / 2), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(math.radians(deg) / 2)
    return tuple(q)


def hover(action_type):
    if action_type == "ctbr":
        return HOVER_CTBR.copy()
    return ACTIONS["thrusts"].from_command(VEH, np.full(4, VEH.hover_thrust))


def points(filt, pts):
    pts = np.atleast_2d(np.asarray(pts, dtype=float))
    out = np.tile([0.0, 0.0, -1e3], (filt.n_points, 1))
    real = np.zeros(filt.n_points, bool)
    out[: len(pts)] = pts
    real[: len(pts)] = True
    return out, real


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_safe_action_is_returned_unchanged(filters, action_type):
    f = filters[action_type]
    proposal = hover(action_type) + np.array([0.01, 0.02, -0.03, 0.01])
    # No obstacle at all, and an obstacle 8 m behind while flying forward.
    for pts in ([], [[-8.0, 0.0, 0.0]]):
        O, real = points(f, pts) if pts else points(f, np.zeros((0, 3)))
        r = f.filter(proposal, state(v=(2.0, 0, 0)), O, real)
        assert r.status == "pass"
        assert r.change == 0.0
        np.testing.assert_array_equal(r.action, proposal.astype(np.float32))


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_filtered_action_satisfies_every_feasible_row(filters, action_type):
    f = filters[action_type]
    rng = np.random.default_rng(3)
    statuses = {}
    for _ in range(80):
        x0 = state(v=(rng.uniform(1.0, 3.0), rng.normal(0, 0.3), rng.normal(0, 0.2)), omega=rng.normal(0, 0.2, 3))
        # Points where braking after the proposal is marginal: about where the brake
        # stops (r_safe + 0.15 s of reaction + v^2 / 2a with a = g tan 35 deg).
        stop = 0.6 + 0.15 * x0[3] + x0[3] ** 2 / (2 * 6.9)
        centre = np.array([stop * rng.uniform(1.0, 1.3), rng.normal(0, 0.4), rng.normal(0, 0.2)])
        O, real = points(f, centre + rng.normal(0, 0.15, (f.n_points - f.config.n_unseen, 3)))
        # Proposals that push toward the points: nose down (ctbr pitch rate > 0, or the
        # rear motors above the front ones).
        push = np.array([0, 0, 0.3, 0]) if action_type == "ctbr" else np.array([-0.05, 0.05, 0.05, -0.05])
        proposal = np.clip(hover(action_type) + push + rng.normal(0, 0.05, 4), -1, 1)
        r = f.filter(proposal, x0, O, real)
        statuses[r.status] = statuses.get(r.status, 0) + 1
        assert r.action.shape == (4,) and np.all(np.abs(r.action) <= 1.0)
        if r.status in ("pass", "filtered"):
            G, b = f.last_rows
            act = np.isfinite(b)
            residual = G[act] @ r.action.astype(float) - b[act]
            assert residual.min() >= -1e-5, residual.min()  # float32 rounding of the action
            assert r.residual >= 0.0
        if r.status == "filtered":
            assert r.change > 0.0
    assert statuses.get("filtered", 0) >= 10, statuses  # the test exercised the QP


def test_filter_slows_an_approach_it_would_not_survive(filters):
    """A point 1.4 m ahead at 2.5 m/s: pitching on toward it (0.4 of 6 rad/s) is turned
    into pitching back (-0.27); 1.6 m ahead, braking after the same push still stops
    short of r_safe: it passes."""
    f = filters["ctbr"]
    push = np.array([-0.5, 0.0, 0.4, 0.0])  # pitch forward (nose down) toward the tree
    O, real = points(f, [[1.4, 0.0, 0.0]])
    r = f.filter(push, state(v=(2.5, 0.0, 0.0)), O, real)
    assert r.status == "filtered"
    assert r.action[2] < 0.0  # nose up
    assert r.change > 0.5
    O, real = points(f, [[1.6, 0.0, 0.0]])
    assert f.filter(push, state(v=(2.5, 0.0, 0.0)), O, real).status == "pass"


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_infeasible_problem_brakes_and_says_so(action_type):
    env = HuntEnv(task="HuntForest-v0", action_type=action_type, depth=False)
    try:
        pol = SafePolicy(lambda_policy(hover(action_type)), env, CFG)
        f = pol.filter
        # 3 m/s toward a point 1 m ahead: braking cannot keep 0.6 m, nothing can fix it.
        O, real = points(f, [[1.0, 0.0, 0.0]])
        x0 = state(v=(3.0, 0.0, 0.0))
        r = f.filter(hover(action_type), x0, O, real)
        assert r.status == "infeasible"
        np.testing.assert_allclose(r.action, f.brake_action(x0))
        # The brake pitches back (nose up) against the velocity.
        if action_type == "ctbr":
            assert r.action[2] < -0.1
        else:
            assert r.action[0] + r.action[3] > r.action[1] + r.action[2]  # front motors up
        pol.observation_filter.stats.add(r, pol.config.change_tol)
        assert pol.filter_stats["infeasible"] == 1 and pol.filter_stats["brakes"] == 1
    finally:
        env.close()


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_ground_row_stops_a_descent_the_camera_cannot_see(filters, action_type):
    """Forward camera, nothing in view, sinking at 1.5 m/s 0.9 m above the ground: the
    barometric ground row adds thrust; without an altitude the proposal passes."""
    f = filters[action_type]
    O, real = points(f, np.zeros((0, 3)))
    x0 = state(v=(0.0, 0.0, -1.5))
    low = hover(action_type) - 0.1  # less than hover thrust
    assert f.filter(low, x0, O, real).status == "pass"
    r = f.filter(low, x0, O, real, altitude=0.9)
    assert r.status in ("filtered", "infeasible")
    assert np.mean(r.action) > np.mean(low) if action_type == "thrusts" else r.action[0] > low[0]
    assert f.filter(low, x0, O, real, altitude=8.0).status == "pass"


def test_brake_at_rest_is_hover_level_zero_rates(filters):
    np.testing.assert_allclose(filters["ctbr"].brake_action(state()), HOVER_CTBR, atol=1e-6)
    np.testing.assert_allclose(filters["thrusts"].brake_action(state()), hover("thrusts"), atol=1e-6)


def test_instant_cbf_reaches_only_collective_thrust():
    """The paper's instantaneous 2nd-order CBF on motor thrusts: every motor has the same
    coefficient (collective along body z), and none for a level vehicle and a point ahead."""
    f = SafetyFilter(VEH, "thrusts", SafetyFilterConfig(formulation="instant"))
    O, real = points(f, [[1.0, 0.0, 0.0], [1.0, 0.0, -0.5]])
    G, b = f.constraint_rows(state(v=(2.0, 0, 0)), hover("thrusts"), O, real)
    assert np.allclose(G[0], 0.0)  # straight ahead: no authority
    assert np.allclose(G[1], G[1][0]) and abs(G[1][0]) > 0  # below-ahead: collective only
    with pytest.raises(ValueError, match="no authority"):
        SafetyFilter(VEH, "ctbr", SafetyFilterConfig(formulation="instant"))


def test_lookahead_rate_loop_matches_the_onboard_controller():
    rng = np.random.default_rng(0)
    x = ca.SX.sym("x", NX)
    a = ca.SX.sym("a", 4)
    fn = ca.Function("f", [x, a], [onboard_rate_loop(VEH, x, a)])
    for _ in range(5):
        xs = state(omega=rng.normal(0, 0.5, 3))
        act = np.array([-0.5, *rng.normal(0, 0.05, 3)])
        collective, omega_cmd = ACTIONS["ctbr"].to_command(VEH, act)
        ref = rate_controller(VEH, collective, omega_cmd, xs[OMEGA_B])
        np.testing.assert_allclose(np.asarray(fn(xs, act)).ravel(), ref, rtol=1e-9, atol=1e-9)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="r_safe"):
        SafetyFilterConfig(r_safe=-1.0)
    with pytest.raises(ValueError, match="formulation"):
        SafetyFilterConfig(formulation="magic")
    with pytest.raises(ValueError, match="weights"):
        SafetyFilterConfig(weights=(1.0, 0.0, 1.0, 1.0))


def test_estimate_rotates_and_holds_velocity():
    est = OnboardEstimate(HuntEnv(task="HuntForest-v0", depth=False).published.camera, 0.02, SafetyFilterConfig())
    yaw90 = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    obs = {"attitude": yaw90, "velocity": np.array([1.0, 0, 0]), "velocity_valid": np.ones(1), "gyro": np.zeros(3)}
    x0, pts, real, alt = est.update(obs)
    np.testing.assert_allclose(x0[V_RB], [0.0, 1.0, 0.0], atol=1e-9)  # body x = R's y
    assert real.sum() == 4 and alt is None  # only the unseen-space points
    np.testing.assert_allclose(pts[real][0], [-1.5, 0.0, 0.0], atol=1e-9)  # left of a heading along +y
    obs = dict(obs, velocity=np.array([5.0, 5, 5]), velocity_valid=np.zeros(1), altitude=np.array([2.0]))
    x0, _, _, alt = est.update(obs)
    assert alt == 2.0
    np.testing.assert_allclose(x0[V_RB], [0.0, 1.0, 0.0], atol=1e-9)  # held (no accelerometer)


def test_estimate_carries_the_velocity_on_the_accelerometer_through_a_dropout():
    """Odometry lost while climbing at full thrust (2 g specific force along body z,
    tilted 30 deg in pitch): 1 s later the estimate is the integral, 1 s x (R f - g),
    not the stale 1 m/s; a valid frame then resets it to the odometry."""
    est = OnboardEstimate(HuntEnv(task="HuntForest-v0", depth=False).published.camera, 0.02, SafetyFilterConfig())
    q = np.asarray(tilted(1, 30.0))
    f_B = np.array([0.0, 0.0, 2.0 * VEH.gravity])
    obs = {"attitude": q, "velocity": np.array([1.0, 0, 0]), "velocity_valid": np.ones(1), "accel": f_B}
    est.update(obs)
    v_start = quat_to_rotmat(q) @ np.array([1.0, 0, 0])
    for _ in range(50):
        x0, _, _, _ = est.update(dict(obs, velocity_valid=np.zeros(1)))
    a_R = quat_to_rotmat(q) @ f_B - np.array([0.0, 0.0, VEH.gravity])
    np.testing.assert_allclose(x0[V_RB], v_start + 1.0 * a_R, atol=1e-9)
    assert np.linalg.norm(x0[V_RB]) > 10.0
    x0, _, _, _ = est.update(dict(obs, velocity=np.array([2.0, 0, 0])))
    np.testing.assert_allclose(x0[V_RB], quat_to_rotmat(q) @ np.array([2.0, 0, 0]), atol=1e-9)
    # The velocity type's look-ahead flies the onboard velocity controller, which flies on
    # the held odometry velocity: its estimate holds it too.
    held = OnboardEstimate(est.camera, 0.02, SafetyFilterConfig(), action_type="velocity")
    held.update(obs)
    for _ in range(50):
        x0, _, _, _ = held.update(dict(obs, velocity_valid=np.zeros(1)))
    np.testing.assert_allclose(x0[V_RB], v_start, atol=1e-9)


class lambda_policy:
    def __init__(self, a):
        self.a = np.asarray(a, np.float32)

    def act(self, obs):
        return self.a


def test_safe_policy_interface_and_stats():
    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        pol = SafePolicy(lambda_policy(HOVER_CTBR), env, CFG)
        assert isinstance(pol, Policy)
        obs, _ = env.reset(seed=0)
        pol.reset(0)
        for _ in range(5):
            a = pol.act(obs)
            obs, *_ = env.step(a)
        batched = {k: np.asarray(v)[None] for k, v in obs.items()}
        a, state_ = pol.predict(batched)
        assert a.shape == (1, 4) and state_ is None
        st = pol.filter_stats
        for key in ("steps", "interventions", "intervention_rate", "mean_action_change", "infeasible", "brakes"):
            assert key in st
        assert st["steps"] == 6
        assert pol.last_change >= 0.0
    finally:
        env.close()


def test_action_wrapper_reports_in_info():
    env = SafetyFilterWrapper(gym.make("HuntForest-v0", action_type="ctbr"), CFG)
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(HOVER_CTBR.astype(np.float32))
        assert info["safety_filter"]["status"] in ("pass", "filtered", "infeasible", "solver_failed")
        assert env.filter_stats["steps"] == 1
        flat = hunt_env.FlattenHuntObservation(env)
        obs, _ = flat.reset(seed=1)
        assert obs.ndim == 1
    finally:
        env.close()


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_closed_loop_keeps_an_obstacle_blind_controller_off_a_wall(action_type):
    """The cascade flies 2 m/s straight at a wall 8 m ahead: it hits it alone and stops
    short of it behind the filter."""
    results = {}
    for filtered in (False, True):
        env = HuntEnv(task="HuntForest-v0", action_type=action_type)
        try:
            ctrl = CascadeController.for_env(env)
            pol = SafePolicy(ctrl, env, CFG) if filtered else ctrl
            obs, info = env.reset(seed=1, options={"scene": open_scene(obstacles=[wall(8.0)])})
            pol.reset(1)
            for _ in range(500):
                obs, _, term, trunc, info = env.step(pol.act(obs))
                if term or trunc:
                    break
            results[filtered] = info
        finally:
            env.close()
    assert results[False]["termination"] == "collision"
    assert results[True]["termination"] is None
    assert not results[True]["collision"]
    assert results[True]["p_W"][0] < 7.75  # stopped short of the wall face (x = 8)


def test_benchmark_reports_solve_times():
    out = benchmark_filter("ctbr", n=40, config=CFG)
    assert math.isfinite(out["filter_median_ms"]) and out["filter_median_ms"] > 0
    assert sum(out["statuses"].values()) == 40


# ----------------------------------------------------------------- the rows, one kind each
def no_points(f):
    return points(f, np.zeros((0, 3)))


def test_tilt_row_stops_a_roll_toward_the_flip(filters):
    """Rolled 60 deg and rolling on at 3 rad/s: a full roll-rate command (6 rad/s) would
    carry the tilt past 70 deg before the brake levels it, and is cut back (to 0.56);
    rolling back (command 0) is admitted, and so is the full command from level."""
    f = filters["ctbr"]
    O, real = no_points(f)
    x0 = state(omega=(3.0, 0.0, 0.0), q=tilted(0, 60.0))
    r = f.filter(np.array([-0.5, 1.0, 0.0, 0.0]), x0, O, real)
    assert r.status == "filtered"
    assert r.action[1] < 0.7
    assert f.filter(np.array([-0.5, 0.0, 0.0, 0.0]), x0, O, real).status == "pass"
    assert f.filter(np.array([-0.5, 1.0, 0.0, 0.0]), state(), O, real).status == "pass"


def test_rate_row_bounds_the_roll_and_pitch_rate(filters):
    """At (4, 4) rad/s, commanding (6, 6) rad/s takes |omega_xy| past 6 rad/s within the
    period and is cut back; (3, 3) rad/s is admitted."""
    f = filters["ctbr"]
    O, real = no_points(f)
    x0 = state(omega=(4.0, 4.0, 0.0))
    r = f.filter(np.array([-0.5, 1.0, 1.0, 0.0]), x0, O, real)
    assert r.status == "filtered"
    assert r.action[1] < 0.99 and r.action[2] < 0.99
    assert f.filter(np.array([-0.5, 0.5, 0.5, 0.0]), x0, O, real).status == "pass"


def test_speed_row_bounds_the_speed(filters):
    """With the speed bound at 5 m/s: pitched 30 deg forward at 4.7 m/s, 1.5 x hover
    thrust would pass it: the filter pitches back and cuts thrust; at 4.0 m/s the same
    action is admitted, and at 4.7 m/s under the default bound (12 m/s) too."""
    f = filters["ctbr"]
    O, real = no_points(f)
    push = np.array([0.0, 0.0, 0.0, 0.0])
    fast = state(v=(4.7, 0.0, 0.0), q=tilted(1, 30.0))
    r = f.filter(push, fast, O, real, speed_limit=5.0)
    assert r.status == "filtered"
    assert r.action[2] < -0.5 and r.action[0] < -0.1
    assert f.filter(push, state(v=(4.0, 0.0, 0.0), q=tilted(1, 30.0)), O, real, speed_limit=5.0).status == "pass"
    assert f.filter(push, fast, O, real).status == "pass"


def test_speed_bound_follows_the_range_the_camera_sees():
    """A quarter of the frame nearer than 2.6 m: sqrt(2 * 3 * (2.6 - 0.6)) = 3.46 m/s; an
    open view (no returns: the 20 m far range) 10.8 m/s; a wall at 0.7 m the 1 m/s floor."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    obs = {"attitude": np.array([1.0, 0, 0, 0]), "velocity": np.zeros(3), "velocity_valid": np.ones(1)}
    est.update(obs)
    assert est.speed_limit() is None  # no depth frame yet
    for depth_m, expected in ((2.6, math.sqrt(12.0)), (np.inf, math.sqrt(6.0 * 19.4)), (0.7, 1.0)):
        depth = np.full((camera.height, camera.width), depth_m, dtype=np.float32)
        est.update(dict(obs, depth=depth))
        assert est.speed_limit() == pytest.approx(expected, rel=1e-6)


def test_unseen_space_is_a_plane_climbing_does_not_get_round(filters):
    """The virtual point 1.5 m to the left bounds the sideways speed to what the brake
    stops within 0.9 m: 3 m/s is refused (the brake), 2 m/s admitted, and climbing at
    3 m/s does not get round it (a half-space, not a sphere)."""
    f = filters["ctbr"]
    O, real = no_points(f)
    slot = f.n_points - f.config.n_unseen  # the left virtual point
    O[slot], real[slot] = (0.0, 1.5, 0.0), True
    for v_z in (0.0, 3.0):
        assert f.filter(hover("ctbr"), state(v=(0.0, 3.0, v_z)), O, real).status == "infeasible"
        assert f.filter(hover("ctbr"), state(v=(0.0, 2.0, v_z)), O, real).status == "pass"


def _level_obs(v_body):
    return {
        "attitude": np.array([1.0, 0, 0, 0]),
        "velocity": np.asarray(v_body, float),
        "velocity_valid": np.ones(1),
        "gyro": np.zeros(3),
    }


def test_unseen_side_plane_stays_put_a_slide_cannot_go_on_for_ever(filters):
    """A roll-rate proposal the filter turns into a sideways slide at 2 m/s (admitted
    toward the plane 1.5 m right) crashed into trees the forward camera never saw: the
    plane rode along.  Anchored, 0.3 s of the slide brings it to 0.9 m, and the same
    2 m/s is then refused (the brake); flying forward at 2 m/s for 0.5 s brings it back
    (0.95 m of seen space alongside per metre flown)."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    f = filters["ctbr"]
    right = f.n_points - f.config.n_unseen + 1
    x0, pts, real, _ = est.update(_level_obs((0.0, -2.0, 0.0)))
    np.testing.assert_allclose(pts[right], [0.0, -1.46, 0.0], atol=1e-9)  # one period at 2 m/s
    assert f.filter(hover("ctbr"), x0, pts, real).status == "pass"
    for _ in range(14):
        x0, pts, real, _ = est.update(_level_obs((0.0, -2.0, 0.0)))
    np.testing.assert_allclose(pts[right], [0.0, -0.9, 0.0], atol=1e-9)
    assert f.filter(hover("ctbr"), x0, pts, real).status == "infeasible"
    for _ in range(25):
        x0, pts, real, _ = est.update(_level_obs((2.0, 0.0, 0.0)))
    np.testing.assert_allclose(pts[right], [0.0, -1.5, 0.0], atol=1e-9)
    # Riding with the body (the former rows), the plane stays at 1.5 m however far it slides.
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig(unseen_anchored=False))
    for _ in range(15):
        _, pts, _, _ = est.update(_level_obs((0.0, -2.0, 0.0)))
    np.testing.assert_allclose(pts[right], [0.0, -1.5, 0.0], atol=1e-9)


def test_down_looking_mount_has_unseen_space_below_and_a_sink_stops(filters):
    """Above the canopy (camera 45 deg down, lower edge 74 deg) straight below is never in
    the frame: the ground row stands at the unseen space 1.5 m below (the altitude the
    estimate returns is 1.5 - r_safe + clearance, below the barometer's 9 m).  Zero thrust
    sank into treetops there; sinking at 1.5 m/s under hover thrust is admitted at first;
    after 0.4 s of it (0.9 m left) hover is raised to a collective of 0.57 (the nearest
    action that stops in time) and zero thrust has no safe neighbour (the brake)."""
    camera = HuntEnv(task="HuntCanopy-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    f = filters["ctbr"]
    obs = dict(_level_obs((0.0, 0.0, -1.5)), altitude=np.array([9.0]))
    x0, pts, real, alt = est.update(obs)
    assert alt == pytest.approx(1.47 - 0.6 + 0.9)
    assert f.filter(hover("ctbr"), x0, pts, real, alt).status == "pass"
    for _ in range(19):
        x0, pts, real, alt = est.update(obs)
    assert alt == pytest.approx(0.9 - 0.6 + 0.9)
    r = f.filter(hover("ctbr"), x0, pts, real, alt)
    assert r.status == "filtered" and r.action[0] == pytest.approx(0.57, abs=0.01)
    assert f.filter(np.array([-1.0, 0.0, 0.0, 0.0]), x0, pts, real, alt).status == "infeasible"
    assert f.filter(np.array([-1.0, 0.0, 0.0, 0.0]), x0, pts, real, 9.0).status == "pass"  # the ground only


def test_down_looking_plane_below_comes_back_no_further_than_the_returns_below():
    """Flying forward, the plane below a down-looking mount comes back (the lower edge saw
    the space ahead-below): in the open to its 1.5 m; over a crown seen 0.8 m below and
    0.85 m ahead only to 0.8 - 0.5 x 0.85 = 0.37 m (below_slope: its top, under the body
    and out of view, may be higher).  Drifting forward at 0.2 m/s while sinking used to refill it, and
    zero thrust sank 4.7 m into the canopy."""
    camera = HuntEnv(task="HuntCanopy-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    for _ in range(20):
        est.update(_level_obs((0.0, 0.0, -1.0)))
    assert est.unseen_m[3] == pytest.approx(1.1)
    est.update(_level_obs((1.0, 0.0, 0.0)))
    assert est.unseen_m[3] == pytest.approx(1.1 + 0.02 * math.tan(math.radians(45.0) + 0.5 * camera.fov_v))
    for _ in range(5):
        est.update(_level_obs((1.0, 0.0, 0.0)))
    assert est.unseen_m[3] == pytest.approx(1.5)
    d = np.zeros((camera.height, camera.width), np.float32)
    d[camera.height // 2, camera.width // 2] = 0.8 * math.sqrt(2.0)
    est.update(dict(_level_obs((1.0, 0.0, 0.0)), depth=d))
    _, _, _, alt = est.update(_level_obs((1.0, 0.0, 0.0)))  # the next step moves the plane
    assert est.unseen_m[3] == pytest.approx(0.37, abs=0.02)
    assert alt == pytest.approx(est.unseen_m[3] - 0.6 + 0.9)
    flat = OnboardEstimate(camera, 0.02, SafetyFilterConfig(below_slope=0.0))
    flat.update(dict(_level_obs((1.0, 0.0, 0.0)), depth=d))
    flat.update(_level_obs((1.0, 0.0, 0.0)))
    assert flat.unseen_m[3] == pytest.approx(0.8, abs=0.02)  # the return's own depth


def test_down_looking_mount_lifts_a_crown_to_a_column(filters):
    """The 45-deg-down camera sees a crown 1 m ahead and 1 m below, never its side at body
    height (RamNearest flew into it level at 0.35 m/s): the point is lifted to body height
    (1 m ahead), and 2 m/s toward it is refused; a crown 2 m below stays where it is."""
    camera = HuntEnv(task="HuntCanopy-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    f = filters["ctbr"]
    for below_m, lifted in ((1.0, True), (2.0, False)):
        d = np.zeros((camera.height, camera.width), np.float32)
        # One return along the ray 45 deg down (the optical axis), at that depth.
        d[camera.height // 2, camera.width // 2] = below_m * math.sqrt(2.0)
        est.reset()
        x0, pts, real, _ = est.update(dict(_level_obs((2.0, 0.0, 0.0)), depth=d))
        z = pts[0, 2]
        assert real[0] and pts[0, 0] == pytest.approx(below_m + 0.08 - 0.04, abs=0.1)
        assert (z == 0.0) if lifted else (z == pytest.approx(-below_m, abs=0.1))
        status = f.filter(hover("ctbr"), x0, pts, real).status
        assert status == ("infeasible" if lifted else "pass")


def test_ground_clearance_covers_the_barometer_bias(filters):
    """Zero thrust from 2 m: the fall used to be arrested 5 cm above the floor under a
    +0.3 m barometer bias.  Sinking at 2 m/s with the barometer reading 1.4 m (1.1 m true),
    zero thrust is refused now (0.9 m clearance), and was admitted with the former 0.5 m."""
    f = filters["thrusts"]
    O, real = no_points(f)
    zero = -np.ones(4)
    x0 = state(v=(0.0, 0.0, -2.0))
    assert f.filter(zero, x0, O, real, altitude=1.4).status != "pass"
    loose = SafetyFilter(VEH, "thrusts", SafetyFilterConfig(codegen=False, ground_clearance=0.5))
    assert loose.filter(zero, x0, O, real, altitude=1.4).status == "pass"


def test_estimate_adds_a_point_ahead_when_the_camera_looks_away():
    """Level, the heading is in the camera's view: left, right, behind and above; pitched
    40 deg nose down (beyond the 29 deg half field of view) the space ahead is unseen too."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    obs = {"attitude": np.array([1.0, 0, 0, 0]), "velocity": np.zeros(3), "velocity_valid": np.ones(1)}
    _, pts, real, _ = est.update(obs)
    assert real.sum() == 4
    np.testing.assert_allclose(pts[-1], [0.0, 0.0, 2.0], atol=1e-9)  # above
    _, pts, real, _ = est.update(dict(obs, attitude=np.array(tilted(1, 40.0))))
    assert real.sum() == 5
    np.testing.assert_allclose(pts[-2], [3.0, 0.0, 0.0], atol=1e-9)


def test_estimate_follows_the_motor_lag_of_its_own_commands():
    est = OnboardEstimate(None, 0.02, SafetyFilterConfig(), vehicle=VEH, action_type="thrusts")
    np.testing.assert_allclose(est.motor_thrusts, VEH.hover_thrust)
    est.applied(np.ones(4), state())  # full thrust
    alpha = 1.0 - math.exp(-0.02 / VEH.motor_time_constant)
    expected = VEH.hover_thrust + alpha * (VEH.max_motor_thrust - VEH.hover_thrust)
    np.testing.assert_allclose(est.motor_thrusts, expected)


def test_qp_falls_back_to_daqp_where_osqp_stops_short():
    """With OSQP held to 2 iterations it stops short on a marginal approach; DAQP solves
    the same problem exactly: filtered, every row held, no solver failure."""
    f = SafetyFilter(VEH, "ctbr", SafetyFilterConfig(codegen=False, max_iter=2))
    O, real = points(f, [[1.4, 0.0, 0.0]])
    r = f.filter(np.array([-0.5, 0.0, 0.4, 0.0]), state(v=(2.5, 0.0, 0.0)), O, real)
    assert r.status == "filtered"
    G, b = f.last_rows
    act = np.isfinite(b)
    assert np.min(G[act] @ r.action.astype(float) - b[act]) >= -1e-5


# ----------------------------------------------------------------- the brake itself
def _brake_rollout(cfg, x0, duration_s=3.0, dt=0.005):
    """The brake (ctbr, the onboard rate loop, motor lag) from ``x0`` through the nominal
    model; the states (n, 13)."""
    from controllers.hunt.model import quadrotor_dynamics
    from policies.safety_filter.model import brake_ctbr

    x = ca.SX.sym("x", NX)
    m = ca.SX.sym("m", 4)
    f = quadrotor_dynamics(VEH)

    def xdot(xm):
        xs, ms = xm[:NX], xm[NX:]
        cmd = onboard_rate_loop(VEH, xs, brake_ctbr(VEH, cfg, xs))
        return ca.vertcat(f(xs, ms), (cmd - ms) / VEH.motor_time_constant)

    xm = ca.vertcat(x, m)
    k1 = xdot(xm)
    k2 = xdot(xm + 0.5 * dt * k1)
    k3 = xdot(xm + 0.5 * dt * k2)
    k4 = xdot(xm + dt * k3)
    step = ca.Function("step", [x, m], [xm + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    xs, ms, out = np.asarray(x0, float), np.full(4, VEH.hover_thrust), []
    for _ in range(int(round(duration_s / dt))):
        nxt = np.asarray(step(xs, ms)).ravel()
        xs, ms = nxt[:NX], nxt[NX:]
        xs[Q_RB] /= np.linalg.norm(xs[Q_RB])
        out.append(xs)
    return np.array(out)


def test_ground_returns_do_not_shorten_the_seen_range():
    """Pitched 40 deg nose down over open ground 3 m below, the frame is all grass a few
    metres away: counted as obstacles they hold the speed to 4.1 m/s; as the ground's
    they leave the open view's 10.8 m/s; a wall 2.6 m ahead still gives 3.46 m/s, and
    without an altitude every return counts as before."""
    env = HuntEnv(task="HuntForest-v0", depth=False)
    camera = env.published.camera
    cfg = SafetyFilterConfig()
    q = tilted(1, 40.0)
    R = quat_to_rotmat(np.asarray(q))
    # z-depth of each pixel's ray to the plane 3 m below the body (no return above the horizon).
    rays_R = camera.pixel_rays() @ (R @ camera.R_BC).T
    p_z = (R @ np.asarray(camera.p_BC))[2]
    t = np.where(rays_R[..., 2] < -1e-6, (-3.0 - p_z) / np.minimum(rays_R[..., 2], -1e-6), 0.0)
    grass = np.where((t > 0) & (t < camera.far), t, 0.0).astype(np.float32)
    assert (grass > 0).mean() > 0.5  # the ground fills most of the frame
    obs = {"attitude": np.asarray(q), "velocity": np.zeros(3), "velocity_valid": np.ones(1)}
    for altitude, expected in ((3.0, math.sqrt(6.0 * 19.4)), (None, None)):
        est = OnboardEstimate(camera, 0.02, cfg)
        est.update(dict(obs, depth=grass, **({} if altitude is None else {"altitude": np.array([altitude])})))
        if expected is None:
            assert est.speed_limit() < 5.0  # 4.1 m/s
        else:
            assert est.speed_limit() == pytest.approx(expected, rel=1e-6)
    est = OnboardEstimate(camera, 0.02, cfg)
    wall_ahead = np.full((camera.height, camera.width), 2.6, dtype=np.float32)
    est.update(dict(obs, attitude=np.array([1.0, 0, 0, 0]), depth=wall_ahead, altitude=np.array([3.0])))
    assert est.speed_limit() == pytest.approx(math.sqrt(12.0), rel=1e-6)


def test_thrusts_brake_keeps_its_torque_when_the_collective_is_low():
    """Braking a 3.9 m/s climb at 57 deg roll and 8 rad/s roll rate asks for little
    collective: the published rate loop's clip zeroes two motors and loses most of the
    counter-torque; the thrusts brake shifts all four up instead, keeping the allocated
    torque exactly, with every motor inside [0, f_max]."""
    cfg = SafetyFilterConfig(codegen=False)
    x = ca.SX.sym("x", NX)
    shifted = ca.Function("b", [x], [brake_motor_thrusts(VEH, cfg, x)])
    clipped = ca.Function("c", [x], [onboard_rate_loop(VEH, x, brake_ctbr(VEH, cfg, x))])
    x0 = state(v=(0.0, 0.0, 3.9), omega=(8.0, 4.0, 0.0), q=tilted(0, 57.3))
    f_shift = np.asarray(shifted(x0)).ravel()
    f_clip = np.asarray(clipped(x0)).ravel()
    A = allocation_matrix(VEH)
    ctbr_brake = np.asarray(brake_function(VEH, "ctbr", cfg)(x0, 1.0)).ravel()
    collective, omega_cmd = ACTIONS["ctbr"].to_command(VEH, ctbr_brake)
    J = VEH.inertia_matrix
    w = x0[OMEGA_B]
    tau = J @ (np.asarray(VEH.rate_gain) * (omega_cmd - w)) + np.cross(w, J @ w)
    assert np.all(f_shift >= -1e-12) and np.all(f_shift <= VEH.max_motor_thrust + 1e-12)
    np.testing.assert_allclose((A @ f_shift)[1:], tau, rtol=1e-9, atol=1e-9)
    assert (f_clip == 0.0).sum() >= 1
    assert np.linalg.norm((A @ f_clip)[1:] - tau) > 0.3 * np.linalg.norm(tau)
    thrusts_brake = np.asarray(brake_function(VEH, "thrusts", cfg)(x0, 1.0)).ravel()
    np.testing.assert_allclose(thrusts_brake, ACTIONS["thrusts"].from_command(VEH, f_shift), atol=1e-12)


def test_brake_keeps_tilt_and_rates_from_every_state_it_admits(filters):
    """On a grid of tilts (0, 30, 50 deg about roll, pitch), rates (0, 3 rad/s toward more
    tilt) and velocities (rest, 4 m/s forward, 3 m/s up or down, 3 m/s diagonal): from
    every state where the brake satisfies its own rows, 3 s of braking keep the tilt
    under tilt_max, |omega_xy| under rate_max, and end level and at rest."""
    f = filters["ctbr"]
    cfg = f.config
    O, real = no_points(f)
    admitted = 0
    for axis in (0, 1):
        for deg in (0.0, 30.0, 50.0):
            for rate in (0.0, 3.0):
                for v in ((0, 0, 0), (4, 0, 0), (0, 0, 3), (0, 0, -3), (3, 3, 0)):
                    omega = [0.0, 0.0, 0.0]
                    omega[axis] = rate
                    x0 = state(v=v, omega=omega, q=tilted(axis, deg))
                    brake = f.brake_action(x0)
                    if f.filter(brake, x0, O, real).status != "pass":
                        continue
                    admitted += 1
                    xs = _brake_rollout(cfg, x0)
                    z_Bz = 1.0 - 2.0 * (xs[:, Q_RB][:, 1] ** 2 + xs[:, Q_RB][:, 2] ** 2)
                    assert np.degrees(np.arccos(z_Bz.min())) < math.degrees(cfg.tilt_max), (axis, deg, rate, v)
                    assert np.linalg.norm(xs[:, OMEGA_B][:, :2], axis=1).max() < cfg.rate_max, (axis, deg, rate, v)
                    assert np.linalg.norm(xs[-1, V_RB]) < 0.05 and z_Bz[-1] > math.cos(math.radians(1.0))
    assert admitted >= 40, admitted


def test_brake_rate_command_stays_below_the_rate_bound():
    """The brake's roll/pitch rate command saturates at brake_max_rate (< rate_max) from
    any attitude and velocity, upside down included; near level its thrust stays well
    positive whatever the climb rate (it does not turn over to brake a climb)."""
    cfg = SafetyFilterConfig(codegen=False)
    brake = brake_function(VEH, "ctbr", cfg)
    rng = np.random.default_rng(0)
    for _ in range(300):
        q = rng.normal(size=4)
        x0 = state(v=rng.normal(0, 4, 3), omega=rng.normal(0, 3, 3), q=q / np.linalg.norm(q))
        a = np.asarray(brake(x0, 1.0)).ravel()
        collective, omega_cmd = ACTIONS["ctbr"].to_command(VEH, a)
        assert np.linalg.norm(omega_cmd[:2]) <= cfg.brake_max_rate + 1e-9
        z_Bz = 1.0 - 2.0 * (x0[Q_RB][1] ** 2 + x0[Q_RB][2] ** 2)
        if z_Bz > math.cos(math.radians(25.0)):
            assert collective >= 0.6 * BRAKE_MIN_LIFT * VEH.mass * VEH.gravity  # 3.5 N


# ----------------------------------------------------------------- closed loop
@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_random_policy_behind_the_filter_does_not_crash(action_type):
    """Uniform random actions on HuntForest-v0 (3 s, two validation seeds): without the
    filter thrusts flip within a second; with it no collision, floor strike or flip (the
    episode may end leaving the area: random collective climbs)."""
    import policies

    for seed in (1_000_000, 1_000_001):
        env = gym.make("HuntForest-v0", action_type=action_type, time_limit=3.0)
        try:
            pol = SafePolicy(policies.load("random", env), env, CFG)
            obs, info = env.reset(seed=seed)
            pol.reset(seed)
            for _ in range(200):
                obs, _, term, trunc, info = env.step(pol.act(obs))
                if term or trunc:
                    break
            assert info["termination"] in (None, "timeout", "out_of_bounds"), (seed, info["termination"])
            assert pol.filter_stats["solver_failed"] == 0
        finally:
            env.close()


@pytest.mark.slow
def test_compiled_rows_match_the_virtual_machine():
    """The look-ahead compiled to C (the default, codegen=True) gives the rows of the
    CasADi virtual machine (compiles once into the cache: slow on a fresh cache)."""
    compiled = SafetyFilter(VEH, "ctbr", SafetyFilterConfig())
    vm = SafetyFilter(VEH, "ctbr", CFG)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x0 = state(v=rng.normal(0, 2, 3), omega=rng.normal(0, 1, 3))
        O, real = points(vm, rng.normal(0, 2, (vm.n_points, 3)))
        u = np.clip(hover("ctbr") + rng.normal(0, 0.2, 4), -1, 1)
        G1, b1 = compiled.constraint_rows(x0, u, O, real, altitude=1.5)
        G2, b2 = vm.constraint_rows(x0, u, O, real, altitude=1.5)
        np.testing.assert_allclose(G1, G2, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b1, b2, rtol=1e-9, atol=1e-9)


def _near_points(pts, real, within, n_offsets):
    """The real obstacle points (not the unseen-space ones) nearer than ``within``."""
    return [p for p, r in zip(pts[:n_offsets], real[:n_offsets]) if r and np.linalg.norm(p) < within]


def test_a_trunk_inside_the_near_range_is_remembered_while_the_brake_holds_the_vehicle():
    """A trunk 0.5 m ahead, then nothing (the camera's near range: 0.3 m from the lens):
    held beside it for 10 s the trunk stays a point (at 3 s it was forgotten and a velocity
    student crept into it, twice in 100 board episodes); flown 3.2 m back and forth to the
    same place (a sway in place) it is still held; flown 3.2 m away it is forgotten
    (dead-reckoned offsets drift with the distance flown)."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    n = est.config.n_rows - est.config.n_unseen
    h, w = camera.height, camera.width
    trunk = np.zeros((h, w), np.float32)
    trunk[h // 2 - 2 : h // 2 + 2, w // 2 - 2 : w // 2 + 2] = 0.5

    def blind(k):  # frames without returns, each a new one (a far pixel flickers)
        d = np.zeros((h, w), np.float32)
        d[0, 0] = 19.0 + 0.1 * (k % 2)
        return d

    _, pts, real, _ = est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=trunk))
    assert _near_points(pts, real, 0.8, n)
    for k in range(500):
        _, pts, real, _ = est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=blind(k)))
    assert _near_points(pts, real, 0.8, n), "the trunk beside the held vehicle was forgotten"
    for k in range(160):
        _, pts, real, _ = est.update(dict(_level_obs((0.0, 1.0 if k < 80 else -1.0, 0.0)), depth=blind(k)))
    assert _near_points(pts, real, 0.8, n), "swaying in place forgot the trunk"
    assert np.abs(est.map_moved_R).max() < 1e-9
    for k in range(160):
        _, pts, real, _ = est.update(dict(_level_obs((0.0, -1.0, 0.0)), depth=blind(k)))
    assert est.map_moved_R.size == 0 or np.linalg.norm(est.map_moved_R, axis=1).max() < 3.0
    assert not _near_points(pts, real, 0.8, n)


def test_recovery_velocity_points_away_from_what_lies_inside_r_safe(filters):
    """0.3 m ahead (half inside the 0.6 m radius): 0.3 m/s straight back; a point above it
    pushes only horizontally; two points either side balance; outside r_safe: hold."""
    f = filters["ctbr"]
    speed = f.config.recovery_speed
    np.testing.assert_allclose(f.recovery_velocity(*points(f, [[0.3, 0.0, 0.0]])), [-speed, 0.0, 0.0], atol=1e-12)
    v = f.recovery_velocity(*points(f, [[0.2, 0.2, 0.3]]))
    np.testing.assert_allclose(v, [-speed / math.sqrt(2), -speed / math.sqrt(2), 0.0], atol=1e-12)
    np.testing.assert_allclose(f.recovery_velocity(*points(f, [[0.0, 0.3, 0.0], [0.0, -0.3, 0.0]])), 0.0)
    np.testing.assert_allclose(f.recovery_velocity(*points(f, [[0.7, 0.0, 0.0]])), 0.0)
    # The nearer of two points on one side dominates.
    v = f.recovery_velocity(*points(f, [[0.25, 0.0, 0.0], [0.0, 0.5, 0.0]]))
    assert v[0] < -0.25 and -0.1 < v[1] < 0.0


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts", "velocity"])
def test_infeasible_beside_a_trunk_the_brake_backs_away(action_type):
    """Drifting at 0.2 m/s onto a point 0.25 m ahead (inside r_safe; no action keeps the
    rows): the brake flies 0.3 m/s back instead of holding still, yawed 90 deg too.
    Through the thrust and rate brakes that is the brake of the velocity offset by the
    target (pitch back at rest); through the velocity controller, the command itself."""
    f = SafetyFilter(VEH, action_type, CFG)
    O, real = points(f, [[0.0, 0.25, 0.0]])
    yawed = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # body x along R's y
    x0 = state(v=(0.0, 0.2, 0.0), q=yawed)
    proposal = np.zeros(4, np.float32) if action_type == "velocity" else hover(action_type)
    r = f.filter(proposal, x0, O, real)
    assert r.status == "infeasible"
    v_target = f.recovery_velocity(O, real)
    np.testing.assert_allclose(v_target, [0.0, -CFG.recovery_speed, 0.0], atol=1e-12)
    np.testing.assert_allclose(r.action, f.brake_action(x0, v_target))
    if action_type == "velocity":
        v_cmd_H, yaw_rate = ACTIONS["velocity"].to_command(VEH, r.action)
        np.testing.assert_allclose(v_cmd_H, [-CFG.recovery_speed, 0.0, 0.0], atol=1e-6)  # back along the heading
        assert yaw_rate == 0.0
    else:
        shifted = x0.copy()
        shifted[V_RB] = x0[V_RB] - v_target
        np.testing.assert_allclose(r.action, f.brake_action(shifted))
        assert not np.allclose(r.action, f.brake_action(x0), atol=1e-3)  # not the plain brake
    hold = SafetyFilter(VEH, action_type, dataclasses.replace(CFG, recovery_speed=0.0))
    np.testing.assert_allclose(hold.filter(proposal, x0, O, real).action, hold.brake_action(x0))


def _depth_of(camera, points_B, background=0.0):
    """A z-depth image whose returns are ``points_B`` (body axes, level and at rest: R = B),
    each on a 3x3 patch of pixels; elsewhere ``background`` (0: no return)."""
    depth = np.full((camera.height, camera.width), background, np.float32)
    for p in np.atleast_2d(points_B):
        p_C = (np.asarray(p, float) - np.asarray(camera.p_BC, float)) @ camera.R_BC
        u, v = np.floor(camera.project(p_C)).astype(int)
        depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2] = p_C[2]
    return depth


def test_a_bush_seen_beyond_a_nearer_trunk_becomes_a_row_when_the_body_reaches_it():
    """A trunk 0.8 m ahead-left and a bush 1.2 m ahead, 0.4 m below; then nothing in view
    while the body flies 1.2 m forward: the bush, under the body now, is a point row
    within r_safe (only the 4 nearest of each frame were remembered before: the trunk's)."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    n = est.config.n_rows - est.config.n_unseen
    frame = _depth_of(camera, [[0.8, 0.25, 0.0], [0.8, 0.3, 0.05], [1.2, 0.0, -0.4]])
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=frame))
    empty = np.zeros_like(frame)
    for k in range(60):
        empty[0, 0] = 19.0 + 0.1 * (k % 2)  # a new frame each step
        _, pts, real, _ = est.update(dict(_level_obs((1.0, 0.0, 0.0)), depth=empty.copy()))
    below = [p for p in _near_points(pts, real, est.config.r_safe, n) if p[2] < -0.2]
    assert below, "the bush under the body is not a point row"
    np.testing.assert_allclose(below[0], [0.0, 0.0, -0.4], atol=0.15)


def test_a_remembered_point_the_frame_sees_through_is_dropped():
    """A return 1.5 m ahead (a target that moves on): the next frame sees 4 m at its
    pixel, and it is gone; one whose pixel has no return (sky, near range) stays."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig(n_obstacles=1))
    here = [[1.5, 0.0, 0.0]]
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=_depth_of(camera, here)))
    assert np.min(np.linalg.norm(est.map_R - here[0], axis=1)) < 0.15
    blank = _depth_of(camera, np.zeros((0, 3)))
    blank[0, 0] = 19.0
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=blank))  # no return at its pixel: kept
    assert np.min(np.linalg.norm(est.map_R - here[0], axis=1)) < 0.15
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=_depth_of(camera, [[4.0, 0.0, 0.0]])))
    assert not len(est.map_R) or np.min(np.linalg.norm(est.map_R - here[0], axis=1)) > 0.5


@pytest.mark.parametrize("spacing, second_trunk_rowed", [(0.5, True), (0.0, False)])
def test_nearest_rows_are_spread_over_trunks_not_stacked_on_one(spacing, second_trunk_rowed):
    """Voxels of a trunk 1.0 m ahead-left and a second trunk 1.3 m ahead-right: with the
    rows ``nearest_spacing`` apart the second trunk is a nearest row (and the spare rows
    go to the first trunk's other voxels); four rows on the first trunk's voxels (spacing
    0) left it without one while a PPO policy closed in on it at 3 m/s (filter version 5)."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    cfg = SafetyFilterConfig(n_obstacles=1, nearest_spacing=spacing)
    est = OnboardEstimate(camera, 0.02, cfg)
    column = [[0.8, 0.6, z] for z in (-0.4, -0.2, 0.0, 0.2, 0.4)]
    second = [1.1, -0.7, 0.0]
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), depth=_depth_of(camera, [*column, second])))
    nearest = est.offsets_R[len(est._ttc_R) :]
    assert len(nearest) == cfg.n_nearest
    rowed = np.min(np.linalg.norm(nearest - np.asarray(second), axis=1)) < 0.2
    assert rowed == second_trunk_rowed
    if spacing:  # the first two rows one per trunk, the spare ones the nearest of the rest
        assert np.linalg.norm(nearest[0] - nearest[1]) >= spacing
        assert np.linalg.norm(nearest[2:] - np.asarray(second), axis=1).min() > 1.0
    assert np.linalg.norm(nearest[0]) == pytest.approx(np.min(np.linalg.norm(est.map_R, axis=1)))


def test_ground_ahead_takes_no_point_row_from_a_trunk_ahead():
    """Level at 5 m/s, 1.5 m above the ground (barometer): ground returns 3-6 m ahead
    have a shorter time to contact than a trunk 7 m ahead.  The trunk is a TTC point and
    no point row lies on the ground (the ground row's); before, the ten TTC points and the
    four nearest went to the ground and the trunk took a row at 3 m, too late to stop."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    ground = [[x, y, -1.5] for x in np.arange(3.0, 6.01, 0.25) for y in np.arange(-1.0, 1.01, 0.25)]
    trunk = [[7.0, 0.0, z] for z in (-0.6, -0.3, 0.0, 0.3)]
    obs = dict(_level_obs((5.0, 0.0, 0.0)), altitude=np.array([1.5]), depth=_depth_of(camera, [*ground, *trunk]))
    _, pts, real, _ = est.update(obs)
    rows = est.offsets_R
    assert len(rows) and np.all(rows[:, 2] > -1.0), "a point row on the ground"
    assert np.min(np.linalg.norm(est._ttc_R - [7.0, 0.0, 0.0], axis=1)) < 0.4, "the trunk ahead is not a TTC point"


def _braking_min_h(D: float, v: float) -> float:
    """The least ``h = d^2 - r_safe^2`` to a point ``D`` m ahead while the brake stops the
    level vehicle from ``v`` m/s after one hover period (the filter's own model, 2.5 s)."""
    from policies.safety_filter.model import N_EXTRA_ROWS, lookahead_function

    cfg = SafetyFilterConfig(codegen=False, lookahead_s=2.5, lookahead_steps=50, check_points=50)
    fn = _braking_min_h.fn = getattr(_braking_min_h, "fn", None) or lookahead_function(VEH, "ctbr", 0.02, cfg)
    O = np.tile([0.0, 0.0, -1e3], (cfg.n_rows, 1)).T.copy()
    O[:, 0] = [D, 0.0, 0.0]
    out = fn(state(v=(v, 0, 0)), np.full(4, VEH.hover_thrust), HOVER_CTBR, O, CFG.r_safe, CFG.cbf_rate,
             [1e3, 0.0], [0.0, 6.0, 1.5, 12.0], [1.0, 0.0, 0.5, 0.5], np.zeros(fn.n_blocks), 1.0)  # fmt: skip
    return float(np.asarray(out[0]).reshape(-1, cfg.n_rows + N_EXTRA_ROWS)[: -fn.n_terminal, 0].min())


def test_terminal_braking_distance_admits_only_what_the_brake_stops(filters):
    """Hover (keep flying) toward a point at 5.4 and 7 m/s from 2.5 to 7 m: every distance
    the filter passes is one the brake then stops short of r_safe (checked over 2.5 s of
    the filter's own model).  The first-order terminal row alone passed 5.4 m/s at
    2.75 m, where braking enters r_safe."""
    old = SafetyFilter(VEH, "ctbr", dataclasses.replace(CFG, terminal_deceleration=None))
    passed, old_unsafe = 0, 0
    for v in (5.4, 7.0):
        for D in np.arange(2.5, 7.01, 0.5):
            O, real = points(filters["ctbr"], [[D, 0.0, 0.0]])
            x = state(v=(v, 0.0, 0.0))
            stops = _braking_min_h(D, v) >= 0.0
            if filters["ctbr"].filter(HOVER_CTBR, x, O, real).status == "pass":
                passed += 1
                assert stops, f"passed {v} m/s at {D} m, which the brake does not stop"
            old_unsafe += old.filter(HOVER_CTBR, x, O, real).status == "pass" and not stops
    assert passed >= 4
    assert old_unsafe >= 1


def test_linear_quantile_is_numpys_quantile():
    """The seen range's quantile from one partition equals np.quantile's default (linear)
    method exactly, on ties, constant runs, both ends and non-finite input."""
    from policies.safety_filter.estimate import linear_quantile

    rng = np.random.default_rng(5)
    for i in range(500):
        n = int(rng.integers(1, 4000))
        v = rng.exponential(5.0, n) if i % 2 else np.round(rng.uniform(0, 10, n), 1)
        if i % 5 == 0:
            v[: n // 2] = 20.0
        for q in (0.0, 0.25, 0.5, float(rng.uniform()), 1.0):
            assert linear_quantile(v, q) == float(np.quantile(v, q))
    v = rng.uniform(0, 10, (48, 64))
    v[3, 4] = np.inf
    assert linear_quantile(v, 0.25) == float(np.quantile(v, 0.25))
    assert linear_quantile(np.array([7.0]), 0.25) == 7.0


def test_column_point_is_the_nearest_point_of_the_vertical_column():
    """From the ground up to column_above over the point, or only up to the point for one
    less than column_base above the ground."""
    import casadi as ca

    from policies.safety_filter.model import column_point

    x, o, g = ca.SX.sym("x", NX), ca.SX.sym("o", 3), ca.SX.sym("g", 2)
    fn = ca.Function("col", [x, o, g], [column_point(x, o, g, 2.0, 1.5)])

    def nearest(p_z, o_z, altitude):
        xv = np.zeros(NX)
        xv[2] = p_z
        return np.asarray(fn(xv, [0.7, 0.2, o_z], [altitude, 0.9])).ravel()

    assert np.allclose(nearest(0.0, -1.0, 3.0), [0.7, 0.2, 0.0])  # beside the column: level with the body
    assert np.allclose(nearest(0.0, -3.0, 5.0), [0.7, 0.2, -1.0])  # above its top (2 m over the point)
    assert np.allclose(nearest(-5.0, 1.0, 3.0), [0.7, 0.2, -3.0])  # never below the ground
    assert np.allclose(nearest(0.0, -1.5, 2.0), [0.7, 0.2, -1.5])  # 0.5 m above the ground: not extended up


def test_column_rows_hold_a_climb_beside_a_trunk_seen_below():
    """A vehicle climbing at 1.5 m/s while drifting at 1.5 m/s toward a trunk point seen
    1.5 m below it, 0.75 m off horizontally (the climb of version 7's board collisions):
    as a point (1.68 m away and receding) it passes; as the trunk's column it is held.
    A ground return as near, 0.5 m above the ground, is not extended and passes."""
    plain = SafetyFilter(VEH, "ctbr", dataclasses.replace(CFG, column_above=None))
    column = SafetyFilter(VEH, "ctbr", CFG)
    x = state(v=(1.5, 0.0, 1.5))
    O, real = points(column, [[0.75, 0.0, -1.5]])
    assert plain.filter(HOVER_CTBR, x, O, real, altitude=3.5).status == "pass"
    held = column.filter(HOVER_CTBR, x, O, real, altitude=3.5)
    assert held.status in ("filtered", "infeasible") and held.change > 0.05
    assert column.filter(HOVER_CTBR, x, O, real, altitude=2.0).status == "pass"


def test_down_looking_camera_columns_end_at_the_points():
    """Above the canopy the camera sees crowns from above: the observation filter's
    columns there run from the ground up to the points (lifted to body height when seen),
    not 2 m beyond them as under a forward camera."""
    from policies.safety_filter.policy import ObservationFilter

    for env_id, above in (("HuntForest-v0", 2.0), ("HuntCanopy-v0", 0.0)):
        env = gym.make(env_id)
        try:
            of = ObservationFilter(env.unwrapped.published, SafetyFilterConfig(codegen=False))
            assert of.safety_filter.config.column_above == above
            assert of.estimate.column_above() == above
        finally:
            env.close()


def test_sinking_beside_a_crown_seen_from_above_is_held():
    """A crown's return lifted to body height, 0.8 m off horizontally, and the body now
    1.2 m below it and drifting toward it at 1.5 m/s (ZeroThrust's episode of version
    8's stress suite sank beside the crown it had seen from above, and hit its side):
    as a point (1.44 m away) the drift passes; as the column from the ground up to the
    point it is held."""
    plain = SafetyFilter(VEH, "ctbr", dataclasses.replace(CFG, column_above=None))
    column = SafetyFilter(VEH, "ctbr", dataclasses.replace(CFG, column_above=0.0))
    x = state(v=(1.5, 0.0, 0.0))
    O, real = points(column, [[0.8, 0.0, 1.2]])
    assert plain.filter(HOVER_CTBR, x, O, real, altitude=6.0).status == "pass"
    held = column.filter(HOVER_CTBR, x, O, real, altitude=6.0)
    assert held.status in ("filtered", "infeasible") and held.change > 0.05


def test_a_forgotten_return_becomes_unseen_space():
    """The map forgets a return 3 m from where it was seen; the space it stood in is then unseen,
    and the plane along its larger horizontal offset comes in to it.  A student dithered
    3 m beside a bush until its returns were forgotten, then slid into it (version 8's
    board): here a return 0.5 m behind and 0.9 m left is remembered, and once the body is
    3 m from where it saw it, it is gone from the map and the left plane stands at 0.9 m; one
    0.3 m ahead-right is the camera's and moves no plane; a return 2.5 m below (a bush's
    top, its column not reaching the body) moves none either."""
    camera = HuntEnv(task="HuntForest-v0", depth=False).published.camera
    est = OnboardEstimate(camera, 0.02, SafetyFilterConfig())
    est.update(dict(_level_obs((0.0, 0.0, 0.0)), altitude=np.array([3.0])))
    est.map_R = np.array([[-0.5, 0.9, 0.0], [0.3, -0.2, 0.0], [0.2, -0.3, -2.5]])
    est.map_age_s, est.map_moved_R = np.zeros(3), np.tile([0.0, 2.99, 0.0], (3, 1))
    obs = dict(_level_obs((0.0, 0.0, 0.0)), altitude=np.array([3.0]))
    est.update(obs)
    assert len(est.map_R) == 3 and np.allclose(est.unseen_m[:3], 1.5)
    est.map_moved_R[:, 1] = 3.0
    _, pts, real, _ = est.update(obs)
    assert len(est.map_R) == 0
    np.testing.assert_allclose(est.unseen_m[:3], [0.9, 1.5, 1.5])
    left = len(pts) - SafetyFilterConfig().n_unseen
    np.testing.assert_allclose(pts[left], [0.0, 0.9, 0.0], atol=1e-9)
    assert real[left]
    # Forgotten while the body flies forward it is behind: the behind plane, capped at 1.5 m.
    est.map_R = np.array([[-1.2, 0.4, 0.0], [-0.7, -0.5, 0.0]])
    est.map_age_s, est.map_moved_R = np.zeros(2), np.tile([3.0, 0.0, 0.0], (2, 1))
    est.update(obs)
    np.testing.assert_allclose(est.unseen_m[:3], [0.9, 1.5, 0.7])


def test_first_of_each_voxel_key_is_uniques_first_index():
    """The local map's one point per cube: the first occurrence of each key, in key order,
    as ``np.unique(keys, return_index=True)`` gives it."""
    from policies.safety_filter.estimate import _first_of_each

    rng = np.random.default_rng(2)
    for n in (1, 2, 50, 900):
        keys = rng.integers(0, max(2, n // 3), n).astype(np.int64) << 21
        np.testing.assert_array_equal(_first_of_each(keys), np.unique(keys, return_index=True)[1])

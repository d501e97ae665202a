"""The OSQP CBF safety filter: unchanged safe actions, feasible rows respected,
infeasible problems brake, the look-ahead model agrees with the onboard rate loop, and
it keeps a controller that ignores obstacles off a wall in closed loop."""

from __future__ import annotations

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
from hunt_env.vehicle import VehicleParams, rate_controller
from policies.base import Policy
from policies.bench import benchmark_filter
from policies.safety_filter import (
    OnboardEstimate,
    SafePolicy,
    SafetyFilter,
    SafetyFilterConfig,
    SafetyFilterWrapper,
    onboard_rate_loop,
)
from tests.conftest import open_scene, wall

VEH = VehicleParams()
HOVER_CTBR = np.array([-0.5, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def filters():
    return {at: SafetyFilter(VEH, at) for at in ("ctbr", "thrusts")}


def state(v=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    x = np.zeros(NX)
    x[V_RB] = v
    x[Q_RB] = (1.0, 0.0, 0.0, 0.0)
    x[OMEGA_B] = omega
    return x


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
        # Points where braking after the proposal is marginal (x0[3] metres ahead at
        # x0[3] m/s lies between "brake now" and "anything goes").
        centre = np.array([x0[3] * rng.uniform(0.8, 1.6), rng.normal(0, 0.4), rng.normal(0, 0.2)])
        O, real = points(f, centre + rng.normal(0, 0.15, (f.n_points, 3)))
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
    f = filters["ctbr"]
    O, real = points(f, [[2.3, 0.0, 0.0]])
    push = np.array([-0.5, 0.0, 0.4, 0.0])  # pitch forward (nose down) toward the tree
    r = f.filter(push, state(v=(2.0, 0.0, 0.0)), O, real)
    assert r.status == "filtered"
    assert r.action[2] < push[2] - 0.1  # less nose-down pitch rate
    assert r.change > 0.1


@pytest.mark.parametrize("action_type", ["ctbr", "thrusts"])
def test_infeasible_problem_brakes_and_says_so(action_type):
    env = HuntEnv(task="HuntForest-v0", action_type=action_type, depth=False)
    try:
        pol = SafePolicy(lambda_policy(hover(action_type)), env)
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
    assert real.sum() == 3 and alt is None  # only the unseen-space points
    np.testing.assert_allclose(pts[real][0], [-1.5, 0.0, 0.0], atol=1e-9)  # left of a heading along +y
    obs = dict(obs, velocity=np.array([5.0, 5, 5]), velocity_valid=np.zeros(1), altitude=np.array([2.0]))
    x0, _, _, alt = est.update(obs)
    assert alt == 2.0
    np.testing.assert_allclose(x0[V_RB], [0.0, 1.0, 0.0], atol=1e-9)  # held


class lambda_policy:
    def __init__(self, a):
        self.a = np.asarray(a, np.float32)

    def act(self, obs):
        return self.a


def test_safe_policy_interface_and_stats():
    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        pol = SafePolicy(lambda_policy(HOVER_CTBR), env)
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
    env = SafetyFilterWrapper(gym.make("HuntForest-v0", action_type="ctbr"))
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
            pol = SafePolicy(ctrl, env) if filtered else ctrl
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
    out = benchmark_filter("ctbr", n=40)
    assert math.isfinite(out["filter_median_ms"]) and out["filter_median_ms"] > 0
    assert sum(out["statuses"].values()) == 40

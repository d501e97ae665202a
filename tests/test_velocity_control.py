"""The velocity action type: its controller, its environment interface, its tracking."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hunt_env  # noqa: F401
from hunt_env.actions import ACTIONS
from hunt_env.frames import quat_from_euler, quat_to_rotmat
from hunt_env.vehicle import VehicleParams
from hunt_env.velocity_control import (
    VELOCITY_CONTROL,
    VelocityControlParams,
    heading_rotation,
    velocity_command_for,
    velocity_controller,
)
from tests.conftest import open_scene

VEH = VehicleParams()
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def test_heading_frame_removes_yaw_only():
    q = quat_from_euler(0.1, -0.2, 2.5)
    R_HB = heading_rotation(q)
    R_RB = quat_to_rotmat(q)
    np.testing.assert_allclose(R_HB[2], R_RB[2], atol=1e-12)  # gravity axis untouched
    x_B_in_H = R_HB[:, 0]
    assert abs(x_B_in_H[1]) < 1e-12 and x_B_in_H[0] > 0  # the body's x lies in the H x-z plane


def test_level_hover_needs_weight_and_no_rate():
    collective, omega = velocity_controller(VEH, np.zeros(3), 0.0, {"attitude": LEVEL, "velocity": np.zeros(3)})
    assert collective == pytest.approx(VEH.mass * VEH.gravity)
    np.testing.assert_allclose(omega, 0.0, atol=1e-12)


def test_forward_command_pitches_nose_down_and_tilt_is_limited():
    # Positive pitch (rotation about +y) is nose down in this z-up convention.
    full = {"attitude": LEVEL, "velocity": np.zeros(3)}
    _, omega = velocity_controller(VEH, np.array([10.0, 0.0, 0.0]), 0.0, full)
    assert omega[1] > 0 and abs(omega[0]) < 1e-12
    # At the tilt limit the controller asks for no more tilt.
    at_limit = {"attitude": quat_from_euler(0.0, VELOCITY_CONTROL.max_tilt, 0.0), "velocity": np.zeros(3)}
    _, omega = velocity_controller(VEH, np.array([10.0, 0.0, 0.0]), 0.0, at_limit)
    assert abs(omega[1]) < 0.05


def test_the_inverse_gives_back_the_commanded_velocity():
    """velocity_command_for undoes the law wherever no limit binds: 200 random attitudes,
    velocities, commands and yaw rates round-trip to 1e-9; where the tilt limit binds, the
    inverse is the (smaller) command that asks for the same tilt."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        obs = {
            "attitude": quat_from_euler(*rng.uniform(-0.3, 0.3, 2), rng.uniform(-math.pi, math.pi)),
            "velocity": rng.uniform(-3.0, 3.0, 3),
        }
        v_cmd, yaw_rate = obs["velocity"] + rng.uniform(-1.0, 1.0, 3), rng.uniform(-1.0, 1.0)
        collective, omega = velocity_controller(VEH, v_cmd, yaw_rate, obs)
        v_back, r_back = velocity_command_for(VEH, collective, omega, obs)
        np.testing.assert_allclose(v_back, v_cmd, atol=1e-9)
        assert r_back == pytest.approx(yaw_rate)
    level = {"attitude": LEVEL, "velocity": np.zeros(3)}
    collective, omega = velocity_controller(VEH, np.array([10.0, 0.0, 0.0]), 0.0, level)  # tilt-limited
    v_back, _ = velocity_command_for(VEH, collective, omega, level)
    assert 0.0 < v_back[0] < 10.0
    np.testing.assert_allclose(velocity_controller(VEH, v_back, 0.0, level)[1], omega, atol=1e-9)


def test_params_validate_themselves():
    with pytest.raises(ValueError, match="max_velocity"):
        VelocityControlParams(max_velocity=(1.0, 2.0))
    with pytest.raises(ValueError, match="max_vertical_accel"):
        VelocityControlParams(min_vertical_accel=5.0, max_vertical_accel=4.0)


def test_motor_commands_need_the_observation():
    with pytest.raises(ValueError, match="onboard observation"):
        ACTIONS["velocity"].motor_commands(VEH, np.zeros(4))


def test_velocity_env_passes_the_gymnasium_checker():
    env = gym.make("HuntForest-v0", action_type="velocity", depth_resolution=(32, 24))
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.published.action_type == "velocity"


@pytest.mark.parametrize(
    "a, want",
    [
        ((0.4, 0.0, 0.0, 0.0), (4.0, 0.0, 0.0)),
        ((0.2, -0.4, 0.2, 0.0), (2.0, -2.0, 0.6)),
    ],
)
def test_the_vehicle_tracks_a_commanded_velocity(a, want):
    """In open space, with sensor noise, the heading-frame velocity settles within 0.1 m/s
    of the command in 3 s, and the heading holds."""
    env = gym.make("HuntForest-v0", action_type="velocity", depth=False)
    env.reset(seed=3, options={"scene": open_scene(altitude=5.0)})
    v_H = []
    for _ in range(150):
        _, _, terminated, _, info = env.step(np.asarray(a, np.float32))
        assert not terminated
        R_WB = quat_to_rotmat(info["q_W"])
        psi = math.atan2(R_WB[1, 0], R_WB[0, 0])
        c, s = math.cos(psi), math.sin(psi)
        v_H.append(np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ info["v_W"])
    np.testing.assert_allclose(np.mean(v_H[-25:], axis=0), want, atol=0.1)
    assert abs(psi) < 0.05


def test_commanded_yaw_rate_is_flown():
    env = gym.make("HuntForest-v0", action_type="velocity", depth=False)
    env.reset(seed=3, options={"scene": open_scene(altitude=5.0)})
    yaw_rate = []
    for _ in range(100):
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, 0.5], np.float32))
        yaw_rate.append((quat_to_rotmat(info["q_W"]) @ info["omega_B"])[2])
    assert np.mean(yaw_rate[-25:]) == pytest.approx(0.5 * VELOCITY_CONTROL.max_yaw_rate, abs=0.05)


def test_the_filter_models_the_published_velocity_controller():
    """The safety filter's CasADi twin (the same law on CasADi operations) gives the
    environment's ctbr command to rounding, over random attitudes, velocities, actions."""
    import casadi as ca

    from policies.safety_filter.model import onboard_velocity_loop

    x, a = ca.SX.sym("x", 13), ca.SX.sym("a", 4)
    twin = ca.Function("twin", [x, a], [onboard_velocity_loop(VEH, x, a)])
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = quat_from_euler(*rng.uniform(-0.6, 0.6, 2), rng.uniform(-3.0, 3.0))
        v_R, act = rng.uniform(-6.0, 6.0, 3), rng.uniform(-1.0, 1.0, 4)
        state = np.concatenate([np.zeros(3), v_R, q, np.zeros(3)])
        v_cmd, yaw_rate = ACTIONS["velocity"].to_command(VEH, act)
        obs = {"attitude": q, "velocity": quat_to_rotmat(q).T @ v_R}
        want = ACTIONS["ctbr"].from_command(VEH, velocity_controller(VEH, v_cmd, yaw_rate, obs))
        np.testing.assert_allclose(np.asarray(twin(state, act)).ravel(), want, atol=1e-12)


@pytest.mark.slow
def test_the_filter_stops_a_velocity_policy_ramming_the_forest():
    """Full forward (10 m/s) into the forest: a collision within 15 s without the filter,
    none with it (the filter's C rows compile on first use: a minute or two)."""
    import policies

    env = gym.make("HuntForest-v0", action_type="velocity", time_limit=15.0)

    class Ram:
        def reset(self, seed=None):
            pass

        def act(self, observation):
            return np.array([1.0, 0.0, 0.0, 0.0], np.float32)

    for filtered in (False, True):
        policy = policies.as_policy(Ram())
        if filtered:
            policy = policies.with_safety_filter(policy, env)
        obs, _ = env.reset(seed=0)
        policy.reset(0)
        while True:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            if terminated or truncated:
                break
        assert info["termination"] == ("timeout" if filtered else "collision")


def _fly_expert_forest(seed: int, steps: int, **config):
    """The expert through the velocity interface on HuntForest-v0 for ``steps`` steps
    without a termination: ``(expert, its last action, the last info)``."""
    from controllers.hunt import HuntExpert

    env = gym.make("HuntForest-v0", action_type="velocity")
    expert = HuntExpert.for_env(env, **config)
    obs, _ = env.reset(seed=seed)
    expert.reset(seed)
    for _ in range(steps):
        a = expert.act(obs)
        obs, _, terminated, _, info = env.step(a)
        assert not terminated
    return expert, a, info


def test_the_expert_flies_velocity_from_its_plan():
    expert, a, info = _fly_expert_forest(1_000_000, 100)
    # After 2 s the loiter speed ramp (2 m/s^2) reaches the 2 m/s command and flies it.
    assert np.linalg.norm(info["v_W"][:2]) > 1.5
    # The inverse label: the published loop turns the action into the expert's own ctbr command.
    ctbr, seen = expert._last_ctbr
    v_cmd, yaw_rate = ACTIONS["velocity"].to_command(VEH, a)
    collective, omega = velocity_controller(VEH, v_cmd, yaw_rate, seen)
    want_collective, want_omega = ACTIONS["ctbr"].to_command(VEH, ctbr)
    assert collective == pytest.approx(want_collective, rel=1e-5)
    np.testing.assert_allclose(omega, want_omega, atol=1e-4)


@pytest.mark.parametrize("label", ["lead", "inverse"])
def test_each_velocity_label_flies_the_forest(label):
    """Both labels fly 3 s of HuntForest-v0 at its 2 m/s through the velocity interface
    without a crash, and the lead label asks for about the commanded speed ahead."""
    _, a, info = _fly_expert_forest(1_000_001, 150, velocity_label=label)
    assert np.linalg.norm(info["v_W"][:2]) > 1.5
    if label == "lead":
        assert 0.15 <= a[0] <= 0.4  # 1.5-4 m/s of the 10 m/s full scale


def test_the_velocity_label_is_over_the_ground_while_tracking():
    """While tracking, the plan is relative to the target: the lead label adds the target's
    estimated velocity (in the heading frame, in units of max_velocity)."""
    from controllers.hunt import HuntExpert
    from controllers.hunt.switching import Mode
    from hunt_env.frames import quat_yaw, rotz

    env = gym.make("HuntPursuit-v0", action_type="velocity")
    expert = HuntExpert.for_env(env, velocity_label="lead")
    obs, _ = env.reset(seed=1_000_000)
    expert.reset(1_000_000)
    for _ in range(5):
        obs, *_ = env.step(expert.act(obs))
    expert.tracking.q_RB = expert.loiter.q_RB.copy()  # the same heading in both modes
    loiter = expert.plan_velocity_action()
    expert.mode = Mode.TRACK
    expert._v_target_R = np.array([3.0, -1.0, 0.0])
    tracking = expert.plan_velocity_action()
    v_T_H = rotz(-quat_yaw(expert.loiter.q_RB)) @ expert._v_target_R
    np.testing.assert_allclose(tracking[:3] - loiter[:3], v_T_H / np.array(VELOCITY_CONTROL.max_velocity), atol=1e-6)

"""Rigid-body physics of the simulated vehicle (noise off, hand-made empty scene)."""

import math

import numpy as np
from conftest import open_scene

from hunt_env.actions import hover_action


def _run(env, action, seconds):
    out = []
    for _ in range(int(round(seconds * env.ctrl_freq))):
        _, _, term, _, info = env.step(action)
        out.append(info)
        assert not term, info["termination"]
    return out


def test_hover_thrust_holds_altitude(clean_env):
    env = clean_env()
    env.reset(seed=0, options={"scene": open_scene(altitude=3.0)})
    infos = _run(env, hover_action(env.action_type, env.vehicle), 3.0)
    z = np.array([i["p_W"][2] for i in infos])
    assert np.max(np.abs(z - 3.0)) < 1e-3
    assert np.linalg.norm(infos[-1]["v_W"]) < 1e-3


def test_full_thrust_gives_about_three_g_up(clean_env):
    env = clean_env(ctrl_freq=100)
    env.reset(seed=0, options={"scene": open_scene(altitude=3.0)})
    # 0.15 s after the motors (tau = 30 ms) spin up: net (T/W - 1) g minus the body drag
    infos = _run(env, np.ones(4, np.float32), 0.25)
    a_z = infos[-1]["a_W"][2]
    v_z = infos[-1]["v_W"][2]
    drag = env.vehicle.body_drag[2] * v_z / env.vehicle.mass
    assert math.isclose(a_z + drag, 3 * env.vehicle.gravity, rel_tol=0.03)


def test_free_fall(clean_env):
    env = clean_env(ctrl_freq=100)
    env.reset(seed=0, options={"scene": open_scene(altitude=10.0)})
    infos = _run(env, -np.ones(4, np.float32), 0.4)
    a_z = infos[-1]["a_W"][2]
    v_z = infos[-1]["v_W"][2]
    drag = env.vehicle.body_drag[2] * v_z / env.vehicle.mass
    assert math.isclose(a_z + drag, -env.vehicle.gravity, rel_tol=0.02)


def test_yaw_torque_sign(clean_env):
    env = clean_env()
    env.reset(seed=0, options={"scene": open_scene(altitude=3.0)})
    a = hover_action(env.action_type, env.vehicle) + np.array([0.05, -0.05, 0.05, -0.05], np.float32)
    infos = _run(env, a, 0.5)
    # spin-sign +1 motors (0, 2) above hover: positive yaw rate, no tilt, no climb
    assert infos[-1]["omega_B"][2] > 0.3
    assert np.max(np.abs(infos[-1]["omega_B"][:2])) < 1e-6
    assert abs(infos[-1]["p_W"][2] - 3.0) < 1e-3


def test_ctbr_rate_tracking(clean_env):
    env = clean_env(action_type="ctbr")
    env.reset(seed=0, options={"scene": open_scene(altitude=5.0)})
    veh = env.vehicle
    collective = veh.weight / (4 * veh.max_motor_thrust) * 2 - 1
    infos = _run(env, np.array([collective, 0.0, 0.0, 0.5], np.float32), 0.5)
    assert math.isclose(infos[-1]["omega_B"][2], 0.5 * veh.max_body_rate[2], rel_tol=0.05)

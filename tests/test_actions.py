"""The action module: spaces, both mappings, hover, and the motors it drives."""

import casadi as ca
import numpy as np
import pytest

from hunt_env.actions import ACTION_TYPES, ACTIONS, action_space, action_type, hover_action
from hunt_env.vehicle import VehicleParams, mix, rate_controller

VEH = VehicleParams()


@pytest.mark.parametrize("name", ACTION_TYPES)
def test_round_trip_and_space(name):
    t = action_type(name)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 4)
        np.testing.assert_allclose(t.from_command(VEH, t.to_command(VEH, a)), a, atol=1e-12)
    space = action_space(name)
    assert space.shape == (4,) and space.dtype == np.float32
    assert float(space.low.min()) == -1.0 and float(space.high.max()) == 1.0


def test_thrust_mapping_numbers():
    f = ACTIONS["thrusts"].to_command(VEH, np.array([-1.0, 0.0, 1.0, 0.5]))
    np.testing.assert_allclose(f, np.array([0.0, 0.5, 1.0, 0.75]) * VEH.max_motor_thrust)


def test_ctbr_mapping_numbers():
    collective, omega = ACTIONS["ctbr"].to_command(VEH, np.array([0.0, 1.0, -0.5, 1.0]))
    assert collective == pytest.approx(2.0 * VEH.max_motor_thrust)  # half of 4 f_max
    np.testing.assert_allclose(omega, [6.0, -3.0, 3.0])  # max_body_rate (6, 6, 3) rad/s


@pytest.mark.parametrize("name", ACTION_TYPES)
def test_hover_action_holds_weight(name):
    a = hover_action(name, VEH)
    assert a.dtype == np.float32
    level_at_rest = {"attitude": np.array([1.0, 0.0, 0.0, 0.0]), "velocity": np.zeros(3)}
    f_cmd, loop = ACTIONS[name].motor_commands(VEH, a.astype(float), level_at_rest)
    f = f_cmd if loop is None else loop(np.zeros(3))
    collective, tau = mix(VEH, f)
    assert collective == pytest.approx(VEH.mass * VEH.gravity, rel=1e-6)
    np.testing.assert_allclose(tau, 0.0, atol=1e-9)


def test_ctbr_motor_loop_is_the_published_rate_controller():
    a = np.array([0.2, 0.3, -0.1, 0.4])
    _, loop = ACTIONS["ctbr"].motor_commands(VEH, a)
    omega_B = np.array([0.5, -0.2, 0.1])
    collective, omega_cmd = ACTIONS["ctbr"].to_command(VEH, a)
    np.testing.assert_array_equal(loop(omega_B), rate_controller(VEH, collective, omega_cmd, omega_B))


def test_thrusts_are_clipped_to_the_motor_range():
    f_cmd, _ = ACTIONS["thrusts"].motor_commands(VEH, np.array([-2.0, 2.0, 0.0, 0.0]))
    assert f_cmd[0] == 0.0 and f_cmd[1] == pytest.approx(VEH.max_motor_thrust)


def test_casadi_symbols_map_like_numpy():
    a_sym = ca.SX.sym("a", 4)
    t = ACTIONS["ctbr"]
    collective, omega = t.to_command(VEH, a_sym)
    fn = ca.Function("m", [a_sym], [collective, omega, t.from_command(VEH, (collective, omega))])
    a = np.array([0.3, -0.7, 0.2, 0.9])
    c_num, w_num = t.to_command(VEH, a)
    c, w, back = (np.asarray(v, dtype=float).ravel() for v in fn(a))
    assert c[0] == pytest.approx(c_num)
    np.testing.assert_allclose(w, w_num)
    np.testing.assert_allclose(back, a, atol=1e-12)


def test_thrusts_map_casadi_symbols_both_ways():
    f_sym = ca.SX.sym("f", 4)
    t = ACTIONS["thrusts"]
    fn = ca.Function("m", [f_sym], [t.from_command(VEH, f_sym)])
    f = np.array([1.0, 2.5, 4.0, 7.25])
    np.testing.assert_array_equal(np.asarray(fn(f), dtype=float).ravel(), t.from_command(VEH, f))
    np.testing.assert_allclose(t.to_command(VEH, t.from_command(VEH, f)), f, rtol=1e-12)


def test_unknown_action_type_names_the_choices():
    with pytest.raises(
        ValueError, match=r"action_type must be one of \('thrusts', 'ctbr', 'velocity'\), got 'velocityx'"
    ):
        action_type("velocityx")

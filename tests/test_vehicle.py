import math

import numpy as np
import pytest

from hunt_env.actions import ACTIONS
from hunt_env.vehicle import (
    STANDARD_GRAVITY,
    VehicleParams,
    allocation_matrix,
    mix,
    motor_lag_step,
    motor_positions,
    rate_controller,
)


def test_paper_platform_numbers():
    p = VehicleParams()
    assert p.mass == 1.2 and p.thrust_to_weight == 4.0
    # 25 cm motor span across the diagonal
    pos = motor_positions(p)
    assert math.isclose(np.linalg.norm(pos[0] - pos[2]), 0.25, rel_tol=1e-12)
    assert math.isclose(4 * p.max_motor_thrust, 4 * 1.2 * 9.81, rel_tol=1e-12)
    assert p.gravity == STANDARD_GRAVITY == 9.81
    thrusts = ACTIONS["thrusts"]
    assert math.isclose(thrusts.to_command(p, np.zeros(4))[0], p.max_motor_thrust / 2)
    assert np.allclose(thrusts.from_command(p, thrusts.to_command(p, np.full(4, 0.3))), 0.3)


def test_inertia_consistent_with_frame():
    ixx, iyy, izz = VehicleParams().inertia
    # A flat frame: Izz close to Ixx + Iyy (perpendicular axis theorem) and of the
    # order of m * arm^2 / 2 for a 1.2 kg, 12.5 cm arm quadrotor.
    assert 0.9 * (ixx + iyy) < izz < 1.1 * (ixx + iyy)
    assert 0.002 < ixx < 0.01 and 0.004 < izz < 0.015


def test_mixing_signs():
    p = VehicleParams()
    F, tau = mix(p, np.full(4, p.hover_thrust))
    assert math.isclose(F, p.weight) and np.allclose(tau, 0)
    # more thrust on the left motors rolls right-side down: +tau_x (about +x, y left)
    _, tau = mix(p, np.array([1.0, 1.0, 0.0, 0.0]) + p.hover_thrust)
    assert tau[0] > 0 and abs(tau[1]) < 1e-12
    # front motors up -> nose up -> negative pitch torque about +y
    _, tau = mix(p, np.array([1.0, 0.0, 0.0, 1.0]) + p.hover_thrust)
    assert tau[1] < 0
    assert np.linalg.matrix_rank(allocation_matrix(p)) == 4


def test_motor_lag_and_rate_controller():
    p = VehicleParams()
    f = motor_lag_step(np.zeros(4), np.ones(4), p.motor_time_constant, p.motor_time_constant)
    assert np.allclose(f, 1 - math.exp(-1))
    f = rate_controller(p, p.weight, np.array([0, 0, 1.0]), np.zeros(3))
    assert f[0] > f[1] and f[2] > f[3]  # positive yaw from the +spin motors
    assert math.isclose(f.sum(), p.weight, rel_tol=1e-9)


def test_bad_vehicle_params():
    with pytest.raises(ValueError, match="mass"):
        VehicleParams(mass=-1)
    with pytest.raises(ValueError, match="thrust_to_weight"):
        VehicleParams(thrust_to_weight=0.9)


def test_rate_controller_is_the_documented_law_bit_for_bit():
    """The cached constants and the scalar cross product give exactly
    ``solve(A, [F, J K (w_cmd - w) + w x J w])`` clipped, on random commands."""
    p = VehicleParams()
    J, K, A = p.inertia_matrix, np.asarray(p.rate_gain), allocation_matrix(p)
    rng = np.random.default_rng(3)
    for _ in range(200):
        collective, w_cmd, w = rng.uniform(0, 40), rng.normal(0, 3, 3), rng.normal(0, 3, 3)
        tau = J @ (K * (w_cmd - w)) + np.cross(w, J @ w)
        expected = np.clip(np.linalg.solve(A, np.concatenate([[collective], tau])), 0.0, p.max_motor_thrust)
        assert np.array_equal(rate_controller(p, collective, w_cmd, w), expected)
    # another vehicle gets its own constants, not the first one's
    heavy = VehicleParams(mass=2.4)
    assert not np.array_equal(
        rate_controller(heavy, 10.0, np.ones(3), np.zeros(3)), rate_controller(p, 10.0, np.ones(3), np.zeros(3))
    )

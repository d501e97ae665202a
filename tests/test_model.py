"""Tests of the nominal quadrotor model (controllers/hunt/model.py)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from controllers.hunt import model as qm
from controllers.hunt.model import OMEGA_B, P_RB, Q_RB, V_RB, QuadrotorModel, hover_state
from hunt_env.frames import quat_from_euler, quat_to_rotmat
from hunt_env.vehicle import VehicleParams, allocation_matrix

PARAMS = VehicleParams()


@pytest.fixture(scope="module")
def model() -> QuadrotorModel:
    return QuadrotorModel(PARAMS)


def random_state(rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(qm.NX)
    x[P_RB] = rng.uniform(-3, 3, 3)
    x[V_RB] = rng.uniform(-4, 4, 3)
    x[Q_RB] = quat_from_euler(*rng.uniform(-0.6, 0.6, 3))
    x[OMEGA_B] = rng.uniform(-2, 2, 3)
    return x


def test_hover_is_an_equilibrium(model):
    for yaw in (0.0, 1.0, -2.5):
        xdot = model.xdot(hover_state([1.0, -2.0, 3.0], yaw), model.hover_input)
        np.testing.assert_allclose(xdot, 0.0, atol=1e-12)
    assert model.hover_input == pytest.approx([PARAMS.mass * PARAMS.gravity / 4] * 4)


def test_free_fall_and_body_drag(model):
    x = hover_state([0.0, 0.0, 5.0])
    xdot = model.xdot(x, np.zeros(4))
    np.testing.assert_allclose(xdot[V_RB], [0.0, 0.0, -9.81], atol=1e-12)
    np.testing.assert_allclose(np.delete(xdot, [5]), 0.0, atol=1e-12)
    # Level and moving: drag -diag(d)/m v, d = (0.25, 0.25, 0.35) N s/m, m = 1.2 kg.
    x[V_RB] = [3.0, -2.0, 1.0]
    a = model.xdot(x, np.zeros(4))[V_RB]
    np.testing.assert_allclose(a, [-0.625, 0.41666666666666667, -9.81 - 0.35 / 1.2], atol=1e-12)
    # Falling from rest for 0.5 s with linear drag k = d_z / m: the closed-form drop is
    # g / k (t - (1 - exp(-k t)) / k).
    k, t = 0.35 / 1.2, 0.5
    x1 = model.step(hover_state([0.0, 0.0, 5.0]), np.zeros(4), t, substeps=50)
    assert x1[2] == pytest.approx(5.0 - 9.81 / k * (t - (1 - math.exp(-k * t)) / k), abs=1e-9)
    assert x1[5] == pytest.approx(-9.81 / k * (1 - math.exp(-k * t)), abs=1e-9)


def test_acceleration_matches_frames_rotation(model):
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = random_state(rng)
        u = rng.uniform(0.0, PARAMS.max_motor_thrust, 4)
        R = quat_to_rotmat(x[Q_RB])
        drag = np.diag(PARAMS.body_drag) / PARAMS.mass
        expected = R[:, 2] * u.sum() / PARAMS.mass - [0, 0, PARAMS.gravity] - R @ drag @ R.T @ x[V_RB]
        np.testing.assert_allclose(model.acceleration(x, u), expected, atol=1e-12)


def test_yaw_torque_sign_follows_allocation(model):
    """Spin-sign pattern [+1, -1, +1, -1] makes +tau_z (allocation row 3) and +yaw accel."""
    delta = 0.2 * np.array([1.0, -1.0, 1.0, -1.0])
    u = model.hover_input + delta
    wrench = allocation_matrix(PARAMS) @ u
    assert wrench[3] > 0
    omega_dot = model.xdot(hover_state(), u)[OMEGA_B]
    assert omega_dot[2] == pytest.approx(wrench[3] / PARAMS.inertia[2], rel=1e-12)
    assert omega_dot[2] == pytest.approx(4 * 0.2 * PARAMS.rotor_drag_coefficient / PARAMS.inertia[2])
    np.testing.assert_allclose(omega_dot[:2], 0.0, atol=1e-12)
    # Rear motors (1, 2) stronger than front (0, 3): positive pitch (nose down, z up), and
    # the tilted thrust then accelerates the vehicle forward.
    u = model.hover_input + 0.05 * np.array([-1.0, 1.0, 1.0, -1.0])
    assert model.xdot(hover_state(), u)[11] > 0
    x = model.step(hover_state(), u, 0.1, substeps=20)
    assert model.xdot(x, model.hover_input)[3] > 0.1


def test_torque_free_rotation_conserves_energy_and_momentum(model):
    J = np.asarray(PARAMS.inertia)
    x = hover_state()
    x[OMEGA_B] = [3.0, -2.0, 5.0]
    energy0 = 0.5 * np.sum(J * x[OMEGA_B] ** 2)
    L0 = quat_to_rotmat(x[Q_RB]) @ (J * x[OMEGA_B])
    u = model.hover_input  # zero torque
    for _ in range(400):
        x = model.step(x, u, 1.0 / 400)
    energy = 0.5 * np.sum(J * x[OMEGA_B] ** 2)
    L = quat_to_rotmat(x[Q_RB]) @ (J * x[OMEGA_B])
    assert energy == pytest.approx(energy0, rel=1e-6)
    np.testing.assert_allclose(L, L0, rtol=1e-5, atol=1e-9)
    assert np.linalg.norm(x[Q_RB]) == pytest.approx(1.0, abs=1e-12)


def test_quaternion_kinematics_preserve_norm(model):
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = random_state(rng)
        qdot = model.xdot(x, rng.uniform(0, 5, 4))[Q_RB]
        assert float(np.dot(x[Q_RB], qdot)) == pytest.approx(0.0, abs=1e-12)


def test_rk4_sensitivities_equal_ad_of_rk4():
    rng = np.random.default_rng(7)
    x_sym, u_sym = ca.SX.sym("x", qm.NX), ca.SX.sym("u", qm.NU)
    for substeps in (1, 3):
        step = qm.discrete_dynamics(PARAMS, 0.13, substeps)
        jac = ca.Function(
            "j", [x_sym, u_sym], [ca.jacobian(step(x_sym, u_sym), x_sym), ca.jacobian(step(x_sym, u_sym), u_sym)]
        )
        sens = qm.discrete_dynamics_sensitivities(PARAMS, substeps)
        x = random_state(rng)
        u = rng.uniform(0, 8, 4)
        x_next, A, B = (np.asarray(v) for v in sens(x, u, 0.13))
        A_ad, B_ad = (np.asarray(v) for v in jac(x, u))
        np.testing.assert_allclose(x_next.ravel(), np.asarray(step(x, u)).ravel(), atol=1e-12)
        np.testing.assert_allclose(A, A_ad, atol=1e-10)
        np.testing.assert_allclose(B, B_ad, atol=1e-10)


def test_rk4_matches_fine_integration(model):
    rng = np.random.default_rng(2)
    x = random_state(rng)
    u = rng.uniform(1.0, 5.0, 4)
    coarse = np.asarray(qm.discrete_dynamics(PARAMS, 0.1, 1)(x, u)).ravel()
    fine = model.step(x, u, 0.1, substeps=200)
    coarse[Q_RB] /= np.linalg.norm(coarse[Q_RB])
    np.testing.assert_allclose(coarse, fine, atol=2e-4)


def test_cbf_terms_against_central_differences_along_the_dynamics(model):
    """h_dot and h_ddot are time derivatives of h along x' = f(x, u)."""
    rng = np.random.default_rng(5)
    r_safe, lam = 0.6, 3.0
    eps = 1e-6
    for _ in range(5):
        x = random_state(rng)
        u = rng.uniform(0.0, PARAMS.max_motor_thrust, 4)
        o = x[P_RB] + rng.uniform(-2, 2, 3)
        f = model.xdot(x, u)
        t = model.cbf(x, u, o, r_safe, lam)
        t_plus = model.cbf(x + eps * f, u, o, r_safe, lam)
        t_minus = model.cbf(x - eps * f, u, o, r_safe, lam)
        assert t["h"][0] == pytest.approx(np.sum((x[P_RB] - o) ** 2) - r_safe**2, rel=1e-12)
        assert t["h_dot"][0] == pytest.approx((t_plus["h"][0] - t_minus["h"][0]) / (2 * eps), rel=1e-6, abs=1e-6)
        assert t["h_ddot"][0] == pytest.approx(
            (t_plus["h_dot"][0] - t_minus["h_dot"][0]) / (2 * eps), rel=1e-6, abs=1e-5
        )
        psi = t["h_ddot"][0] + 2 * lam * t["h_dot"][0] + lam**2 * t["h"][0]
        assert t["psi"][0] == pytest.approx(psi, rel=1e-12)


def test_cbf_affine_and_linearization_agree_with_cbf_terms(model):
    rng = np.random.default_rng(11)
    K, r_safe, lam = 6, 0.6, 8.0
    lin = qm.cbf_linearization(PARAMS, K)
    terms = qm.cbf_terms(PARAMS)
    x_sym, u_sym, o_sym = ca.SX.sym("x", qm.NX), ca.SX.sym("u", qm.NU), ca.SX.sym("o", 3)
    psi_sym = terms(x_sym, u_sym, o_sym, r_safe, lam)[3]
    ad = ca.Function("ad", [x_sym, u_sym, o_sym], [ca.jacobian(psi_sym, x_sym), ca.jacobian(psi_sym, u_sym)])
    x = random_state(rng)
    u = rng.uniform(0.0, PARAMS.max_motor_thrust, 4)
    O = x[P_RB] + rng.uniform(-3, 3, (K, 3))
    psi, dx, du = (np.asarray(v) for v in lin(x, u, O.T, r_safe, lam))
    c, G = model.cbf_affine(x, O, r_safe, lam)
    direct = model.cbf(x, u, O, r_safe, lam)["psi"]
    np.testing.assert_allclose(psi.ravel(), direct, rtol=1e-12)
    np.testing.assert_allclose(c + G @ u, direct, rtol=1e-12, atol=1e-9)
    for k in range(K):
        jx, ju = (np.asarray(v).ravel() for v in ad(x, u, O[k]))
        np.testing.assert_allclose(dx[k], jx, atol=1e-9)
        np.testing.assert_allclose(du[k], ju, atol=1e-9)
        np.testing.assert_allclose(G[k], ju, atol=1e-9)


def test_casadi_function_signatures():
    f = qm.quadrotor_dynamics(PARAMS)
    assert (f.name(), f.n_in(), f.n_out()) == ("quadrotor_dynamics", 2, 1)
    assert [f.name_in(i) for i in range(2)] == ["x", "u"]
    g = qm.cbf_terms(PARAMS)
    assert [g.name_out(i) for i in range(4)] == ["h", "h_dot", "h_ddot", "psi"]
    step = qm.discrete_dynamics(PARAMS, None)
    assert [step.name_in(i) for i in range(3)] == ["x", "u", "dt"]
    with pytest.raises(ValueError, match="substeps"):
        qm.discrete_dynamics(PARAMS, 0.1, 0)
    with pytest.raises(ValueError, match="dt"):
        qm.discrete_dynamics(PARAMS, -0.1)
    with pytest.raises(ValueError, match="n_points"):
        qm.cbf_linearization(PARAMS, 0)
    assert math.isclose(QuadrotorModel(PARAMS).input_bounds[1][0], PARAMS.max_motor_thrust)

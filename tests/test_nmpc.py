"""Tests of the NMPC-CBF controller (controllers/hunt/nmpc.py) and its parts: code
generation (codegen.py), the linearisation (linearization.py), the QP back ends (qp.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.hunt.model import OMEGA_B, P_RB, Q_RB, V_RB, QuadrotorModel, hover_state
from controllers.hunt.nmpc import NmpcCbf, NmpcConfig, NmpcStatus, geometric_time_grid
from hunt_env.frames import quat_from_yaw
from hunt_env.vehicle import VehicleParams, allocation_matrix

PARAMS = VehicleParams()


@pytest.fixture(scope="module", autouse=True)
def private_compile_cache(tmp_path_factory):
    """Compile into a throw-away cache so the suite never depends on ~/.cache state."""
    mp = pytest.MonkeyPatch()
    mp.setenv("HUNT_GYM_CACHE", str(tmp_path_factory.mktemp("hunt_gym_cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def nmpc() -> NmpcCbf:
    return NmpcCbf(PARAMS, NmpcConfig())


@pytest.fixture(scope="module")
def model() -> QuadrotorModel:
    return QuadrotorModel(PARAMS)


def forward_reference(
    nmpc: NmpcCbf, x: np.ndarray, speed: float, yaw: float = 0.0, altitude: float = 1.0
) -> np.ndarray:
    """Constant-velocity reference from the current position at the NMPC's node times."""
    t = nmpc.node_times_s
    xr = np.zeros((nmpc.N + 1, 13))
    xr[:, 0] = x[0] + speed * math.cos(yaw) * t
    xr[:, 1] = x[1] + speed * math.sin(yaw) * t
    xr[:, 2] = altitude
    xr[:, 3] = speed * math.cos(yaw)
    xr[:, 4] = speed * math.sin(yaw)
    xr[:, Q_RB] = quat_from_yaw(yaw)
    return xr


def wall_points(x_wall: float = 3.0) -> np.ndarray:
    return np.array([[x_wall, y, z] for y in np.linspace(-1.0, 1.0, 5) for z in (0.8, 1.2)])


def simulate(nmpc, model, x, seconds, reference, obstacles=None, on_step=None):
    """Integrate the model itself at 400 Hz, re-solving at 50 Hz."""
    nmpc.reset()
    results = []
    for _ in range(int(round(seconds * 50))):
        res = nmpc.solve(x, reference(x), obstacles)
        results.append(res)
        if on_step is not None:
            on_step(x, res)
        for _ in range(8):
            x = model.step(x, res.u0, 1.0 / 400)
    return x, results


# ------------------------------------------------------------------ configuration


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"horizon_s": -1.0}, "horizon_s"),
        ({"n_intervals": 0}, "n_intervals"),
        ({"n_obstacles": 2.5}, "n_obstacles"),
        ({"r_safe": 0.0}, "r_safe"),
        ({"cbf_rate": float("nan")}, "cbf_rate"),
        ({"q_attitude": (1.0, 1.0, 1.0, 1.0)}, "q_attitude"),
        ({"q_position": (1.0, -1.0, 1.0)}, "q_position"),
        ({"slack_l2": 0.0}, "slack_l2"),
        ({"first_interval_s": 0.5}, "first_interval_s"),
        ({"solver": "gurobi"}, "solver"),
        ({"body_rate_limit": (6.0, 0.0, 3.0)}, "body_rate_limit"),
        ({"codegen": "yes"}, "codegen"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        NmpcConfig(**kwargs)


def test_time_grid():
    cfg = NmpcConfig()
    dt = cfg.time_grid_s
    assert dt.shape == (10,)
    assert dt.sum() == pytest.approx(2.0, abs=1e-12)
    assert dt[0] == pytest.approx(0.05, rel=1e-9)
    assert np.all(np.diff(dt) > 0)
    np.testing.assert_allclose(geometric_time_grid(2.0, 10, 0.2), 0.2)


# ------------------------------------------------------------------ behaviour


def test_forward_reference_pitches_forward(nmpc):
    nmpc.reset()
    x = hover_state([0.0, 0.0, 1.0])
    res = nmpc.solve(x, forward_reference(nmpc, x, 2.0))
    assert res.status is not NmpcStatus.FAILED
    u = res.u0
    rear, front = u[1] + u[2], u[0] + u[3]
    assert rear - front > 0.1  # [N] rear motors push the nose down
    tau_y = (allocation_matrix(PARAMS) @ u)[2]
    assert tau_y > 0
    assert np.all(u >= 0) and np.all(u <= PARAMS.max_motor_thrust)
    assert res.states.shape == (11, 13) and res.inputs.shape == (10, 4)
    # The plan ends near the reference speed.
    assert res.states[-1, 3] == pytest.approx(2.0, abs=0.3)


def test_closed_loop_reaches_two_metres_per_second(nmpc, model):
    x, results = simulate(nmpc, model, hover_state([0.0, 0.0, 1.0]), 3.0, lambda x: forward_reference(nmpc, x, 2.0))
    assert np.all(np.isfinite(x))
    assert all(r.status is not NmpcStatus.FAILED for r in results)
    assert x[3] == pytest.approx(2.0, abs=0.3)
    assert abs(x[4]) < 0.1 and abs(x[2] - 1.0) < 0.1
    assert np.abs(x[OMEGA_B]).max() < 0.5


def test_keeps_out_of_r_safe_when_driving_at_a_wall(nmpc, model):
    wall = wall_points(3.0)
    r_safe = nmpc.config.r_safe
    h_min = []

    def check(x, res):
        d = np.linalg.norm(res.states[:, None, P_RB] - wall[None], axis=2)
        h_min.append(float((d**2 - r_safe**2).min()))

    x0 = hover_state([0.0, 0.0, 1.0])
    x0[V_RB] = [2.0, 0.0, 0.0]
    x, results = simulate(nmpc, model, x0, 3.0, lambda x: forward_reference(nmpc, x, 2.0), wall, on_step=check)
    assert all(r.status is not NmpcStatus.FAILED for r in results)
    # The predicted trajectory stays outside r_safe (h >= 0 up to the QP's tolerance) ...
    assert min(h_min) > -1e-3
    # ... and so does the vehicle: it stops in front of the wall.
    assert np.linalg.norm(wall - x[P_RB], axis=1).min() >= r_safe - 0.01
    assert x[0] < 3.0 - 0.4  # did not slip through the 0.4 m gaps of the wall
    assert abs(x[3]) < 0.2


def test_infeasible_problem_returns_with_slack(nmpc):
    nmpc.reset()
    x = hover_state([0.0, 0.0, 1.0])
    x[V_RB] = [3.0, 0.0, 0.0]
    obstacles = np.array([[0.2, 0.0, 1.0], [0.3, 0.1, 1.0]])  # already inside r_safe
    res = nmpc.solve(x, forward_reference(nmpc, x, 3.0), obstacles)
    assert res.status is not NmpcStatus.FAILED
    assert res.max_slack > 1.0
    assert np.all(np.isfinite(res.u0))
    assert np.all(res.u0 >= 0) and np.all(res.u0 <= PARAMS.max_motor_thrust)
    # Non-finite obstacle rows are inactive, not an error.
    res = nmpc.solve(x, forward_reference(nmpc, x, 3.0), np.full((3, 3), np.nan))
    assert res.status is not NmpcStatus.FAILED and res.max_slack == pytest.approx(0.0, abs=1e-9)


def test_padding_slots_do_not_change_the_solution(nmpc):
    x = hover_state([0.0, 0.0, 1.0])
    x[V_RB] = [2.0, 0.0, 0.0]
    xr = forward_reference(nmpc, x, 2.0)
    few = np.array([[2.0, 0.5, 1.0], [2.5, -0.6, 1.1], [3.0, 0.0, 0.9]])
    far = np.vstack([few, x[P_RB] + [0.0, 0.0, 500.0] + np.zeros((7, 3))])
    nmpc.reset()
    u_few = nmpc.solve(x, xr, few).u0
    nmpc.reset()
    u_far = nmpc.solve(x, xr, far).u0
    np.testing.assert_allclose(u_few, u_far, atol=1e-6)
    with pytest.raises(ValueError, match="K=10"):
        nmpc.solve(x, xr, np.zeros((11, 3)))


def test_warm_start_reduces_qp_iterations(nmpc, model):
    """Along a closed loop, each warm-started QP takes far fewer active-set iterations
    than the same problem solved from a cold start."""
    wall = wall_points(3.0)
    x0 = hover_state([0.0, 0.0, 1.0])
    x0[V_RB] = [2.0, 0.0, 0.0]
    warm, cold = [], []

    def compare(x, res):
        # Same state, same problem, once with and once without the shifted warm start.
        warm.append((res.qp_iterations, res.cost))
        cold_solver.reset()
        r = cold_solver.solve(x, forward_reference(nmpc, x, 2.0), wall)
        cold.append((r.qp_iterations, r.cost))

    cold_solver = NmpcCbf(PARAMS, NmpcConfig())
    simulate(nmpc, model, x0, 1.0, lambda x: forward_reference(nmpc, x, 2.0), wall, on_step=compare)
    warm_it = np.array([w[0] for w in warm[1:]])
    cold_it = np.array([c[0] for c in cold[1:]])
    assert warm_it.sum() < 0.5 * cold_it.sum()
    assert np.median(warm_it) <= 2 < np.median(cold_it)


def test_shift_interpolates_on_the_grid(nmpc):
    nmpc.reset()
    x = hover_state([0.0, 0.0, 1.0])
    nmpc.solve(x, forward_reference(nmpc, x, 2.0))
    X, U = nmpc.warm_start
    nmpc.shift(0.0)
    np.testing.assert_array_equal(nmpc.warm_start[0], X)
    dt = 0.02
    nmpc.shift(dt)
    Xs, Us = nmpc.warm_start
    a = dt / nmpc.dt_s[0]
    expected = (1 - a) * X[0] + a * X[1]
    expected[Q_RB] /= np.linalg.norm(expected[Q_RB])
    np.testing.assert_allclose(Xs[0], expected, atol=1e-12)
    np.testing.assert_allclose(Us[0], U[0])  # 20 ms still inside the first 50 ms interval
    # Past the horizon the last node coasts at its velocity.
    np.testing.assert_allclose(Xs[-1, P_RB], X[-1, P_RB] + dt * X[-1, V_RB], atol=1e-12)
    nmpc.reset()
    assert nmpc.warm_start is None


def test_quaternion_sign_does_not_matter(nmpc):
    x = hover_state([0.0, 0.0, 1.0], yaw=0.4)
    xr = forward_reference(nmpc, x, 1.0, yaw=0.4)
    nmpc.reset()
    u_plus = nmpc.solve(x, xr).u0
    x_neg, xr_neg = x.copy(), xr.copy()
    x_neg[Q_RB] *= -1
    xr_neg[::2, Q_RB] *= -1  # mixed signs along the reference
    nmpc.reset()
    u_minus = nmpc.solve(x_neg, xr_neg).u0
    np.testing.assert_allclose(u_plus, u_minus, atol=1e-8)


def test_yaw_takes_the_short_way_across_pi(nmpc):
    """Heading 170 deg, reference -170 deg: 20 deg the positive way, not 340 back."""
    x = hover_state([0.0, 0.0, 1.0], yaw=math.radians(170))
    xr = forward_reference(nmpc, x, 0.0, yaw=math.radians(-170))
    nmpc.reset()
    res = nmpc.solve(x, xr)
    tau_z = (allocation_matrix(PARAMS) @ res.u0)[3]
    assert tau_z > 0
    assert res.states[3, 12] > 0  # planned yaw rate is positive


def test_failed_qp_returns_failed_and_recovers(nmpc, monkeypatch):
    x = hover_state([0.0, 0.0, 1.0])
    xr = forward_reference(nmpc, x, 1.0)
    nmpc.reset()
    nmpc.solve(x, xr)
    monkeypatch.setattr(nmpc._qp, "solve", lambda *args: (None, 7, False))
    res = nmpc.solve(x, xr)
    assert res.status is NmpcStatus.FAILED
    assert res.qp_iterations == 7
    assert np.all(np.isfinite(res.u0)) and np.all(res.u0 >= 0)
    assert nmpc.warm_start is None  # the next solve starts cold
    monkeypatch.undo()
    assert nmpc.solve(x, xr).status is not NmpcStatus.FAILED
    bad = x.copy()
    bad[0] = np.nan
    assert nmpc.solve(bad, xr).status is NmpcStatus.FAILED
    with pytest.raises(ValueError, match="xref"):
        nmpc.solve(x, xr[:-1])


def test_virtual_machine_fallback_matches_compiled_code(nmpc):
    vm = NmpcCbf(PARAMS, NmpcConfig(codegen=False))
    assert nmpc.compiled and not vm.compiled
    rng = np.random.default_rng(0)
    X = np.repeat(hover_state([0.0, 0.0, 1.0])[None], 11, axis=0)
    X[:, V_RB] = rng.uniform(-2, 2, (11, 3))
    X[:, OMEGA_B] = rng.uniform(-1, 1, (11, 3))
    U = rng.uniform(1, 6, (10, 4))
    O = rng.uniform(-4, 4, (10, 3))
    a = {k: v.copy() for k, v in nmpc.linearize(X, U, O).items()}
    b = vm.linearize(X, U, O)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-10, atol=1e-9)


def test_no_compiler_falls_back_to_the_virtual_machine(monkeypatch):
    import controllers.hunt.codegen as codegen_module

    monkeypatch.setattr(codegen_module.shutil, "which", lambda name: None)
    vm = NmpcCbf(PARAMS, NmpcConfig())
    assert not vm.compiled
    x = hover_state([0.0, 0.0, 1.0])
    res = vm.solve(x, forward_reference(vm, x, 2.0))
    assert res.status is not NmpcStatus.FAILED and res.u0[1] + res.u0[2] > res.u0[0] + res.u0[3]


def test_slow_status_and_result_fields(nmpc):
    slow = NmpcCbf(PARAMS, NmpcConfig(slow_solve_s=1e-9))
    x = hover_state([0.0, 0.0, 1.0])
    xr = forward_reference(slow, x, 1.0)
    res = slow.solve(x, xr)
    assert res.status is NmpcStatus.SLOW and res.status == "slow"
    # The reported cost is the objective of the returned plan (QP model, before the
    # quaternions are re-normalised).
    assert res.cost == pytest.approx(slow.objective(res.states, res.inputs, xr, np.zeros(slow.n_slack)), rel=1e-3)
    assert res.solve_time_s > 0 and np.isfinite(res.cost) and res.cost >= 0
    assert res.max_slack == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(res.u0, res.inputs[0])
    np.testing.assert_allclose(res.states[0, P_RB], x[P_RB], atol=1e-12)


def test_bench_nmpc_smoke():
    from controllers.bench_nmpc import bench_nmpc, representative_problems

    problem = representative_problems()[1]  # forward 2 m/s past 10 points
    out = bench_nmpc([problem], n=20, warmup_steps=10, gap_samples=1)
    assert out["failed"] == 0 and out["compiled"]
    assert 0 < out["median_ms"] <= out["p99_ms"]
    assert np.isfinite(out["ipopt_median_ms"])
    assert abs(out["cost_gap"]) < 0.05
    assert set(out["per_problem"]) == {"forward_2ms"}


# ------------------------------------------------------------------ parts


def _small_qp():
    """``min 0.5 z'Pz + q'z`` s.t. ``-1 <= z <= 1``, ``C z >= lbc``, one row inactive."""
    rng = np.random.default_rng(3)
    M = rng.normal(size=(4, 4))
    P = M @ M.T + np.eye(4)
    q = rng.normal(size=4) * 3.0
    C = rng.normal(size=(3, 4))
    C[2] = 0.0
    from controllers.hunt.qp import QP_INF

    lbc = np.array([0.5, -0.2, -QP_INF])
    return P, q, C, lbc, -np.ones(4), np.ones(4)


@pytest.mark.parametrize("name", ["daqp", "osqp", "casadi:qrqp"])
def test_qp_backends_agree_and_warm_start(name):
    from controllers.hunt.qp import make_qp_backend

    P, q, C, lbc, lbz, ubz = _small_qp()
    reference, _, ok_ref = make_qp_backend("daqp", 4, 3, 100).solve(P, q, C, lbc, lbz, ubz)
    backend = make_qp_backend(name, 4, 3, 100)
    for _ in range(2):  # the second call runs from the first one's warm start
        z, iters, ok = backend.solve(P, q, C, lbc, lbz, ubz)
        assert ok_ref and ok and isinstance(iters, int)
        np.testing.assert_allclose(z, reference, atol=1e-4)
    assert np.all(C[:2] @ z >= lbc[:2] - 1e-5) and np.all(np.abs(z) <= 1 + 1e-6)
    backend.reset()


def test_load_function_compiled_and_virtual_machine_agree(tmp_path, monkeypatch):
    import casadi as ca

    from controllers.hunt.codegen import CompiledFunction, VmFunction, cache_dir, load_function

    monkeypatch.setenv("HUNT_GYM_CACHE", str(tmp_path / "cache"))
    z = ca.SX.sym("z", 3)
    fn = ca.Function("hunt_test_fn", [z], [ca.vertcat(ca.sin(z[0]) * z[1], z[2] ** 2)])
    compiled, vm = load_function(fn), load_function(fn, codegen=False)
    assert isinstance(compiled, CompiledFunction) and isinstance(vm, VmFunction)
    assert [p.suffix for p in cache_dir().iterdir()] == [".so"]
    for f in (compiled, vm):
        f.inp[:] = [0.3, 2.0, -1.5]
    np.testing.assert_allclose(compiled(), [math.sin(0.3) * 2.0, 2.25], rtol=1e-14)
    np.testing.assert_allclose(vm(), compiled(), rtol=1e-14)
    again = load_function(fn)  # from the cache: no second library
    assert isinstance(again, CompiledFunction) and len(list(cache_dir().iterdir())) == 1


def test_tilt_limit_bounds_the_tilt_of_an_aggressive_acceleration(model):
    """From hover to an 8 m/s reference the unbounded NMPC tilts past 75 deg; with
    ``tilt_limit`` 35 deg it stays within 2 deg of the bound (soft, between nodes and
    through the motor lag) and still reaches the speed."""

    def max_tilt(config):
        nm = NmpcCbf(PARAMS, config)
        tilts = []

        def record(x, res):
            q = x[Q_RB]
            tilts.append(math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)))))

        x, results = simulate(nm, model, hover_state([0.0, 0.0, 1.0]), 3.0, lambda x: forward_reference(nm, x, 8.0),
                              on_step=record)  # fmt: skip
        assert all(r.status is not NmpcStatus.FAILED for r in results)
        return max(tilts), x

    free, _ = max_tilt(NmpcConfig())
    bounded, x = max_tilt(NmpcConfig(tilt_limit=math.radians(35.0)))
    assert free > 75.0
    assert bounded < 37.0
    assert x[3] == pytest.approx(8.0, abs=0.5)


@pytest.mark.parametrize("value", [0.0, math.pi / 2, -0.1, "45", True])
def test_tilt_limit_is_checked(value):
    with pytest.raises(ValueError, match="tilt_limit"):
        NmpcConfig(tilt_limit=value)

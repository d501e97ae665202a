"""The filter's CasADi models: the brake (backup controller), the onboard rate loop and
the look-ahead barrier rows, each built once and differentiated by CasADi.

Why a look-ahead (``formulation="lookahead"``, the default)
------------------------------------------------------------
The paper's second-order CBF ``psi = h'' + 2 lam h' + lam^2 h >= 0`` with
``h = |p_RB - o|^2 - r_safe^2`` is affine in the motor thrusts, but ``h''`` sees the
input only through the translational acceleration, and the thrusts reach that only as
the collective thrust along body z: ``dpsi/df_i = 2 (p - o) . z_B / m``, the same for
every motor (:func:`controllers.hunt.model.cbf_affine`).  For a near-level vehicle and a
tree ahead ``(p - o) . z_B ~ 0``: no authority, short of cutting or adding collective
thrust.  With ``ctbr`` actions body rates do not appear in ``a_RB`` at all (relative
degree three).

So the filter imposes the paper's condition over a short look-ahead (default 0.5 s).
Write ``psi_1 = h' + lam h``; the paper's condition is ``psi = psi_1' + lam psi_1 >= 0``,
whose integral over ``[t, t + t_j]`` is::

    psi_1,k(x(t_j; u)) >= exp(-lam t_j) psi_1,k(x_0)                 (discrete HOCBF)

checked at 8 times ``t_j`` up to ``T`` (only at ``T``, a fast prediction passes
*through* a point and is "safe" beyond it); per point the time with the least slack at
the linearisation point gives its row.

The prediction ``x_T(u)`` is what really happens next if the filter is obeyed: the
action ``u`` for one control period (it is applied for exactly that long), then the
filter's own brake (below) for the rest of ``T``, integrated (RK4) through the nominal
model :func:`controllers.hunt.model.quadrotor_dynamics` and, for ``ctbr`` actions and
the brake, the published onboard rate loop (:func:`onboard_rate_loop`, motor clipping
left out).  ``u`` moves ``x_T`` through the state after one period (attitude rate, tilt,
velocity), so all four inputs have authority for both action types.
``psi_1,k(x_T(u))`` is linearised about the proposal (CasADi AD, built once):
``G_k (u - u_l) >= exp(-lam t_j) psi_1,k(x_0) - psi_1,k(x(t_j; u_l))``; rows are scaled
to unit norm (distance in action space).

Holding the proposed action over the whole look-ahead instead (the obvious first
version) gives the proposal credit for a correction it never makes: a plan "pitch back
at 1 rad/s for 0.25 s" is replaced by another plan 20 ms later, the vehicle creeps
into walls under a policy that keeps pushing.  Predicting with the brake after one
period is the backup-controller CBF construction (Gurriet et al. 2018; Chen, Singletary
and Ames 2021): an action is admissible if braking right after it still satisfies the
barrier condition, and if no action is, the brake is applied, so the prediction and what
the filter does agree.

``formulation="instant"`` is the paper's condition at the instant (``cbf_affine``,
exact, no linearisation) for ``thrusts``; kept for comparison, it shows the limited
authority above (it raises for ``ctbr``, where it has none over the rates).

The brake (backup controller)
-----------------------------
Velocity to zero with the attitude it needs, the vertical at hover thrust::

    a_des   = [sat(-k_v v_xy), g - k_vz v_z]           (sat: tilt limit, smooth)
    F       = m a_des . z_B,   omega_cmd = k_att R^T (z_B x a_des/|a_des|),  yaw rate 0

(the cascade controller's loops with ``speed_scale = 0``, written in CasADi so the
look-ahead can differentiate through it; at rest it is hover thrust, level attitude,
zero rates).  For ``thrusts`` its rate command goes through the rate loop on the gyro.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from controllers.hunt.model import (
    NU,
    NX,
    OMEGA_B,
    P_RB,
    Q_RB,
    V_RB,
    _quat_to_rotmat,  # the model's own R(q), so the look-ahead has no second formula
    cbf_terms,
    quadrotor_dynamics,
)
from hunt_env import actions
from hunt_env.vehicle import VehicleParams, allocation_matrix
from policies.safety_filter.config import SafetyFilterConfig

__all__ = ["N_FOV_ROWS", "N_EXTRA_ROWS", "onboard_rate_loop", "brake_ctbr", "brake_function", "lookahead_function"]

#: Field-of-view rows on the horizontal velocity (left edge, right edge, backward).
N_FOV_ROWS = 3
#: Rows per check time after the K point rows: the ground, then the field-of-view rows.
N_EXTRA_ROWS = 1 + N_FOV_ROWS


def _dm(values) -> ca.DM:
    return ca.DM(np.asarray(values, dtype=float))


def onboard_rate_loop(params: VehicleParams, x, a):
    """Motor thrusts [N] of the published onboard rate loop for a normalised ctbr action
    ``a`` at state ``x`` (:func:`hunt_env.vehicle.rate_controller` without the motor
    clipping), as CasADi: ``tau = J K (omega_cmd - omega) + omega x J omega``, allocated
    with the published allocation matrix."""
    collective, omega_cmd = actions.ACTIONS["ctbr"].to_command(params, a)
    J = _dm(params.inertia)
    w = x[OMEGA_B]
    tau = J * (_dm(params.rate_gain) * (omega_cmd - w)) + ca.cross(w, J * w)
    return _dm(np.linalg.inv(allocation_matrix(params))) @ ca.vertcat(collective, tau)


def brake_ctbr(params: VehicleParams, cfg: SafetyFilterConfig, x):
    """The brake's normalised ctbr action (unclipped) at state ``x`` (module docstring)."""
    v = x[V_RB]
    R = _quat_to_rotmat(x[Q_RB])
    z_B = R[:, 2]
    a_xy = -cfg.brake_k_v * v[0:2]
    a_max = params.gravity * math.tan(cfg.brake_max_tilt)
    a_xy = a_xy * (a_max / ca.sqrt(a_max**2 + ca.dot(a_xy, a_xy)))  # smooth tilt limit
    a_des = ca.vertcat(a_xy, params.gravity - cfg.brake_k_vz * v[2])
    collective = params.mass * ca.dot(a_des, z_B)
    omega_cmd = cfg.brake_k_att * (R.T @ ca.cross(z_B, a_des / ca.norm_2(a_des)))
    omega_cmd = ca.vertcat(omega_cmd[0], omega_cmd[1], 0.0)
    return actions.ACTIONS["ctbr"].from_command(params, (collective, omega_cmd))


def brake_function(params: VehicleParams, action_type: str, config: SafetyFilterConfig | None = None) -> ca.Function:
    """The brake as the environment's normalised action: ``brake(x[13]) -> a[4]``
    (unclipped; for ``thrusts`` the rate loop on ``omega_B`` gives the motor thrusts)."""
    cfg = config or SafetyFilterConfig()
    x = ca.SX.sym("x", NX)
    a = brake_ctbr(params, cfg, x)
    if action_type == "thrusts":
        a = actions.ACTIONS["thrusts"].from_command(params, onboard_rate_loop(params, x, a))
    return ca.Function("brake", [x], [a], ["x"], ["a"])


def _rk4(x, xdot, duration: float, n: int):
    """``n`` RK4 steps of ``xdot`` over ``duration`` [s] from ``x``."""
    h = float(duration) / n
    for _ in range(n):
        k1 = xdot(x)
        k2 = xdot(x + 0.5 * h * k1)
        k3 = xdot(x + 0.5 * h * k2)
        k4 = xdot(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _predicted_states(params: VehicleParams, action_type: str, cfg: SafetyFilterConfig, period_s: float, x0, u):
    """The look-ahead prediction: ``u`` for one period, then the brake up to
    ``lookahead_s``; the states at the check times and the times [s]."""
    f = quadrotor_dynamics(params)

    def xdot_action(x):
        if action_type == "thrusts":
            return f(x, actions.ACTIONS["thrusts"].to_command(params, u))
        return f(x, onboard_rate_loop(params, x, u))

    def xdot_brake(x):
        return f(x, onboard_rate_loop(params, x, brake_ctbr(params, cfg, x)))

    n = int(cfg.lookahead_steps)
    J = min(int(cfg.check_points), n)
    h = (float(cfg.lookahead_s) - period_s) / n
    ends = sorted({int(round((j + 1) * n / J)) for j in range(J)})
    x = _rk4(x0, xdot_action, period_s, 1)
    states, times, done = [], [], 0
    for end in ends:
        x = _rk4(x, xdot_brake, h * (end - done), end - done)
        done = end
        states.append(x)
        times.append(period_s + h * end)
    return states, times


def _ground_psi(x, lam, ground):
    """``psi_1 = h_g' + lam h_g`` of ``h_g`` = height above the ground - clearance [m]."""
    return x[V_RB][2] + lam * (ground[0] + x[P_RB][2] - ground[1])


def _fov_rows(x, fov):
    """Three rows ``>= 0`` inside the cone ``|v_left| <= c v_fwd + v0``, ``v_fwd >= -v0``
    (``fov = [forward x, forward y, c = tan(half angle), v0 [m/s]]``)."""
    v = x[V_RB]
    v_f = fov[0] * v[0] + fov[1] * v[1]
    v_l = -fov[1] * v[0] + fov[0] * v[1]
    return [fov[3] + fov[2] * v_f - v_l, fov[3] + fov[2] * v_f + v_l, fov[3] + v_f]


def _barrier_rows(terms, x, O, r, lam, ground, fov) -> list:
    """``psi_1`` at state ``x``: the ``K`` points, then the ground, then the 3 FOV rows."""
    zero_u = ca.SX.zeros(NU)  # h and h_dot do not depend on the input
    rows = []
    for k in range(O.shape[1]):
        h_k, hd_k, _, _ = terms(x, zero_u, O[:, k], r, lam)
        rows.append(hd_k + lam * h_k)
    rows.append(_ground_psi(x, lam, ground))
    rows.extend(_fov_rows(x, fov))
    return rows


def lookahead_function(
    params: VehicleParams,
    action_type: str,
    period_s: float,
    config: SafetyFilterConfig | None = None,
) -> ca.Function:
    """The discrete HOCBF rows of K points over the look-ahead, linearised in the action.

    ``x_T(u)``: one RK4 step of :func:`controllers.hunt.model.quadrotor_dynamics` over
    ``period_s`` with the normalised action ``u`` (motor thrusts for ``thrusts``, the
    onboard rate loop for ``ctbr``), then ``lookahead_steps`` RK4 steps under the brake
    up to ``lookahead_s``.  ``psi_1 = h_dot + lam h`` from
    :func:`controllers.hunt.model.cbf_terms`.

    The condition is checked at ``check_points`` times ``t_j`` along the prediction, the
    last at ``T``: only checking at ``T`` lets a fast prediction pass *through* a point
    and be "safe" beyond it.

    After the points, each time has a ground row, ``h_g = z_ground + p_z - clearance``
    [m] (the barometric height above the take-off ground), ``psi_1 = h_g' + lam h_g``,
    and three field-of-view rows on the horizontal velocity.

    :return: ``lookahead_cbf(x0[13], u[4], O_RO[3xK], r_safe, lam, ground[2], fov[4]) ->
        (psi1_t[J*(K+4)], dpsi1_t_du[J*(K+4) x 4], psi1_0[K+4], x_T[13])`` (``psi_1`` in
        m^2/s for points, m/s for the ground and the field of view; row ``j (K+4) + k``
        is row ``k`` at ``t_j``); the times are ``fn.check_times_s`` (J,) [s].
    """
    actions.action_type(action_type)
    cfg = config or SafetyFilterConfig()
    T = float(cfg.lookahead_s)
    if not 0 < period_s < T:
        raise ValueError(f"lookahead_s ({T} s) must exceed the control period ({period_s} s)")
    terms = cbf_terms(params)
    x0 = ca.SX.sym("x0", NX)
    u = ca.SX.sym("u", NU)
    O = ca.SX.sym("O_RO", 3, cfg.n_rows)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    ground = ca.SX.sym("ground", 2)  # [height of the body above the ground, clearance] [m]
    # Field-of-view cone of the velocity: [forward x, forward y, tan(half angle), v0 [m/s]].
    fov = ca.SX.sym("fov", 4)
    states, times = _predicted_states(params, action_type, cfg, period_s, x0, u)
    psi_0 = ca.vertcat(*_barrier_rows(terms, x0, O, r, lam, ground, fov))
    psi_t = ca.vertcat(*[row for xj in states for row in _barrier_rows(terms, xj, O, r, lam, ground, fov)])
    fn = ca.Function(
        "lookahead_cbf",
        [x0, u, O, r, lam, ground, fov],
        [psi_t, ca.densify(ca.jacobian(psi_t, u)), psi_0, states[-1]],
        ["x0", "u", "O_RO", "r_safe", "lam", "ground", "fov"],
        ["psi1_t", "dpsi1_t_du", "psi1_0", "x_T"],
    )
    fn.check_times_s = np.asarray(times)  # type: ignore[attr-defined]
    return fn

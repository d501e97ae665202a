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

So the filter checks its safe set along a short look-ahead (default 0.5 s) of what
really happens next if the filter is obeyed: the action ``u`` for one control period (it
is applied for exactly that long), then the filter's own brake (below) for the rest of
``T``, integrated (RK4) through the nominal model
:func:`controllers.hunt.model.quadrotor_dynamics`, the published motor lag (from the
motor thrusts now, which the filter integrates from its own commands) and, for ``ctbr``
actions and the brake, the published onboard rate loop with its motor clipping
(:func:`onboard_rate_loop`).  ``u`` moves the prediction through the state after one
period (attitude rate, tilt, velocity), so all four inputs have authority for both
action types.  This is the backup-controller CBF construction (Gurriet et al. 2018;
Chen, Singletary and Ames 2021): an action is admissible if braking right after it
keeps every row, and if no action is, the brake is applied, so the prediction and what
the filter does agree.

The rows (:data:`EXTRA_ROWS` after the points), each a barrier ``c(x) >= 0``:

=============  ==========================================================================
points         ``h_k = |p - o_k|^2 - r_safe^2``: the obstacle points (TTC and nearest),
               or with ``column_above`` their vertical columns (:func:`column_point`)
unseen space   ``h = D - r_safe - p . n``: a half-space beyond each virtual point ``D n``
               (left, right, behind, above; ahead while the camera looks away): climbing
               or sliding past a point does not get round unseen space
ground         ``h_g = z_ground + p_z - clearance`` from the barometric altitude
tilt           ``z_B . e_z - cos(tilt_max)`` (the board's flip is at 85 deg)
rate           ``1 - |omega_xy|^2 / rate_max^2``
speed          ``1 - |v|^2 / speed_max^2`` (a tree hidden behind a nearer one is seen late)
field of view  the horizontal velocity in a cone about the heading (off by default)
=============  ==========================================================================

checked at the end of the action's period and at ``check_points`` times ``t_j`` up to
``T`` (only at ``T``, a fast prediction passes *through* a point and is "safe" beyond
it)::

    c_k(x(t_j; u)) >= min(0, exp(-lam t_j) c_k(x_0))            (floored discrete barrier)

and at ``T`` also terminal rows, floored the same way, that ask the approach speed the
brake still has left at ``T`` to be one it stops from: the first-order HOCBF
``psi_1 = h' + lam_T h`` for the points, the unseen space and the ground, and for the
points and the unseen space also the braking distance ``d - r_safe - max(0, s)^2 /
(2 a_T)`` (``s`` the approach speed, ``a_T = terminal_deceleration``): a fast approach
from afar has ``psi_1 < 0`` now, so its floored row relaxes step after step and alone
admitted approaches the brake could not stop; the braking distance alone admitted
tumbling random flight that ``psi_1`` rejects.  The floor is what makes the set
recursively feasible: an action admitted now leaves a state from which the brake's own
prediction (the tail of the one just certified) is admitted again; the paper's
``psi_1(t_j) >= exp(-lam t_j) psi_1(x_0)`` without the floor is stricter at every step
than the last step certified, and is infeasible on some of the expert's own forest
steps.  Outside a row's set (``c_k(x_0) < 0``: a point inside ``r_safe``, too fast),
the row asks for recovery at rate ``lam``.

Each row is linearised about the proposal (CasADi AD, built once):
``G_k (u - u_l) >= bound_k - c_k(x(t_j; u_l))``, per row at the time with the least
slack; rows are scaled to unit norm (distance in action space).

Holding the proposed action over the whole look-ahead instead (the obvious first
version) gives the proposal credit for a correction it never makes: a plan "pitch back
at 1 rad/s for 0.25 s" is replaced by another plan 20 ms later, the vehicle creeps
into walls under a policy that keeps pushing.

``formulation="instant"`` is the paper's condition at the instant (``cbf_affine``,
exact, no linearisation) for ``thrusts``; kept for comparison, it shows the limited
authority above (it raises for ``ctbr``, where it has none over the rates).

The brake (backup controller)
-----------------------------
Velocity to zero with the attitude it needs::

    a_des   = [sat(-k_v v_xy), max(g - k_vz v_z, BRAKE_MIN_LIFT g)]   (sat: g tan(brake_max_tilt), smooth)
    F       = m a_des . z_B,   omega_cmd = sat(k_att R^T (z_B x a_des/|a_des|)),  yaw rate 0

(the cascade controller's loops with ``speed_scale = 0``, written in CasADi so the
look-ahead can differentiate through it; at rest it is hover thrust, level attitude,
zero rates).  The vertical demand is floored so that braking a fast climb never points
the thrust down (it turned the vehicle over), and the roll/pitch rate command saturates
smoothly at ``brake_max_rate`` below the rate row's bound.  For ``thrusts`` its rate
command goes through the rate loop on the gyro.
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
from policies.safety_filter.config import SafetyFilterConfig, hold_steps

__all__ = [
    "N_FOV_ROWS",
    "N_EXTRA_ROWS",
    "EXTRA_ROWS",
    "onboard_rate_loop",
    "brake_motor_thrusts",
    "brake_ctbr",
    "brake_function",
    "lookahead_function",
    "inflight_function",
    "packed_function",
]

#: Field-of-view rows on the horizontal velocity (left edge, right edge, backward).
N_FOV_ROWS = 3
#: The rows per check time after the K point rows, in order.
EXTRA_ROWS = ("ground", "tilt", "rate", "speed") + ("fov",) * N_FOV_ROWS
N_EXTRA_ROWS = len(EXTRA_ROWS)
#: The brake's least vertical acceleration demand, in g: its thrust always points up, and
#: with the horizontal limit ``g tan(brake_max_tilt)`` it tilts at most ~55 deg.
BRAKE_MIN_LIFT = 0.5


def _dm(values) -> ca.DM:
    return ca.DM(np.asarray(values, dtype=float))


def onboard_rate_loop(params: VehicleParams, x, a):
    """Motor thrusts [N] of the published onboard rate loop for a normalised ctbr action
    ``a`` at state ``x`` (:func:`hunt_env.vehicle.rate_controller`), as CasADi:
    ``tau = J K (omega_cmd - omega) + omega x J omega``, allocated with the published
    allocation matrix and clipped to ``[0, f_max]`` (at full or zero collective the
    motors saturate and the rates are not tracked: the look-ahead must know)."""
    collective, omega_cmd = actions.ACTIONS["ctbr"].to_command(params, a)
    J = _dm(params.inertia)
    w = x[OMEGA_B]
    tau = J * (_dm(params.rate_gain) * (omega_cmd - w)) + ca.cross(w, J * w)
    f = _dm(np.linalg.inv(allocation_matrix(params))) @ ca.vertcat(collective, tau)
    return ca.fmin(ca.fmax(f, 0.0), params.max_motor_thrust)


def brake_motor_thrusts(params: VehicleParams, cfg: SafetyFilterConfig, x, k=1.0):
    """Motor thrusts [N] of the brake for the ``thrusts`` action type: the rate loop of
    :func:`onboard_rate_loop` on :func:`brake_ctbr`, desaturated with torque priority.

    The published rate loop clips each motor to ``[0, f_max]``: braking a fast climb asks
    for little collective, the motors sit near zero and clipping removes the differential
    thrust, so the brake cannot stop a roll it inherited (a random thrusts policy can
    spin the vehicle up under it until it flips).  With ``thrusts`` the filter
    mixes its brake itself, so it shifts all four motors by the same amount (collective
    only: the torques are differences) until none is below zero, then down until none is
    above ``f_max``; only a torque demand wider than the motors' range is still clipped.

    ``k``: the thrust the motors give per commanded newton, over the published vehicle's
    per unit mass (:attr:`policies.safety_filter.estimate.OnboardEstimate.thrust_ratio`;
    1: the published vehicle): the brake commands ``1 / k`` of the nominal thrusts."""
    collective, omega_cmd = actions.ACTIONS["ctbr"].to_command(params, brake_ctbr(params, cfg, x, k))
    J = _dm(params.inertia)
    w = x[OMEGA_B]
    tau = J * (_dm(params.rate_gain) * (omega_cmd - w)) + ca.cross(w, J * w)
    f = _dm(np.linalg.inv(allocation_matrix(params))) @ ca.vertcat(collective, tau / k)
    f_max = params.max_motor_thrust
    f = f + ca.fmax(0.0, -ca.mmin(f))
    f = f - ca.fmax(0.0, ca.mmax(f) - f_max)
    return ca.fmin(ca.fmax(f, 0.0), f_max)


def onboard_velocity_loop(params: VehicleParams, x, a):
    """The normalised ctbr command (4,) the published onboard velocity controller
    (:func:`hunt_env.velocity_control.velocity_law`, CasADi operations) makes of the
    normalised velocity action ``a`` at state ``x``: the heading frame and the velocity
    from ``q_RB`` and ``v_RB``, the rates clipped to ``max_body_rate``."""
    from hunt_env.velocity_control import CASADI_OPS, VELOCITY_CONTROL, heading_of, velocity_law

    R_RB = _quat_to_rotmat(x[Q_RB])
    R_HR = heading_of(R_RB, CASADI_OPS)
    v_cmd_H, yaw_rate = actions.ACTIONS["velocity"].to_command(params, a)
    collective, omega = velocity_law(
        params, VELOCITY_CONTROL, v_cmd_H, yaw_rate, R_HR @ R_RB, R_HR @ x[V_RB], CASADI_OPS
    )
    limit = _dm(params.max_body_rate)
    omega = ca.fmin(ca.fmax(omega, -limit), limit)
    return actions.ACTIONS["ctbr"].from_command(params, (collective, omega))


def velocity_brake(params: VehicleParams, k=1.0):
    """The brake of the ``velocity`` type, a normalised action: zero velocity, the vertical
    command offset by ``g (1 / k - 1) / K_z`` (``K_z`` the onboard controller's vertical
    gain, ``k`` the thrust ratio): the controller's proportional law on a plant ``k`` times
    as strong settles at ``-g (1 / k - 1) / K_z`` (a weak plant sinks), and the offset
    holds it level.  ``k = 1``: exactly zero."""
    from hunt_env.velocity_control import VELOCITY_CONTROL as vc

    v_z = params.gravity * (1.0 / k - 1.0) / vc.velocity_gain[2]
    return ca.vertcat(0.0, 0.0, v_z / vc.max_velocity[2], 0.0)


def brake_ctbr(params: VehicleParams, cfg: SafetyFilterConfig, x, k=1.0):
    """The brake's normalised ctbr action (unclipped) at state ``x`` (module docstring),
    its collective ``1 / k`` of the nominal one (``k``: :func:`brake_motor_thrusts`)."""
    v = x[V_RB]
    R = _quat_to_rotmat(x[Q_RB])
    z_B = R[:, 2]
    # The vertical demand is floored at BRAKE_MIN_LIFT g: braking a fast climb
    # with "g - k_vz v_z < 0" would point the thrust down, i.e. turn the vehicle over.
    a_z = ca.fmax(params.gravity - cfg.brake_k_vz * v[2], BRAKE_MIN_LIFT * params.gravity)
    a_xy = -cfg.brake_k_v * v[0:2]
    a_max = params.gravity * math.tan(cfg.brake_max_tilt)  # the tilt limit at hover thrust
    a_xy = a_xy * (a_max / ca.sqrt(a_max**2 + ca.dot(a_xy, a_xy)))  # smooth tilt limit
    a_des = ca.vertcat(a_xy, a_z)
    collective = params.mass * ca.dot(a_des, z_B) / k
    omega_xy = cfg.brake_k_att * (R.T @ ca.cross(z_B, a_des / ca.norm_2(a_des)))[0:2]
    # Smooth saturation of the roll/pitch rate command at brake_max_rate (~ identity below
    # 60 % of it): the brake stays inside the rate row and the action's bounds.
    w_max = cfg.brake_max_rate
    omega_xy = omega_xy / (1.0 + (ca.dot(omega_xy, omega_xy) / w_max**2) ** 2) ** 0.25
    omega_cmd = ca.vertcat(omega_xy, 0.0)
    return actions.ACTIONS["ctbr"].from_command(params, (collective, omega_cmd))


def brake_function(params: VehicleParams, action_type: str, config: SafetyFilterConfig | None = None) -> ca.Function:
    """The brake as the environment's normalised action: ``brake(x[13], k) -> a[4]``
    (unclipped; for ``thrusts`` the rate loop on ``omega_B`` gives the motor thrusts;
    ``k`` the thrust ratio of :func:`brake_motor_thrusts`)."""
    cfg = config or SafetyFilterConfig()
    x = ca.SX.sym("x", NX)
    k = ca.SX.sym("k")
    a = _brake_action(params, action_type, cfg, x, k)
    if action_type == "velocity":  # zero velocity: the onboard controller brakes and holds
        a = a + 0 * x[0]
    return ca.Function("brake", [x, k], [a], ["x", "k"], ["a"])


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


def _lagged(params: VehicleParams, command, k=1.0):
    """``xdot`` of the state and the motors' first-order lag from their thrusts toward
    ``command(x)`` [N]: the vector ``[x (13), motors (4)]``; the motors give ``k`` times
    their nominal thrust per unit mass (the thrust ratio, 1: the published vehicle)."""
    f = quadrotor_dynamics(params)
    tau = float(params.motor_time_constant)

    def xdot(xm):
        x, motors = xm[:NX], xm[NX:]
        return ca.vertcat(f(x, k * motors), (command(x) - motors) / tau)

    return xdot


def _action_xdot(params: VehicleParams, action_type: str, x_ref, u, k=1.0):
    """``xdot`` of :func:`_lagged` under the normalised action ``u``: the motor thrusts of
    ``thrusts``, the onboard rate loop of ``ctbr``, the onboard velocity controller of
    ``velocity`` (run once per control step on the observation, the state ``x_ref``, its
    ctbr command held over the period)."""
    if action_type == "thrusts":
        f_u = actions.ACTIONS["thrusts"].to_command(params, u)
        return _lagged(params, lambda x: f_u, k)
    if action_type == "velocity":
        ctbr_u = onboard_velocity_loop(params, x_ref, u)
        return _lagged(params, lambda x: onboard_rate_loop(params, x, ctbr_u), k)
    return _lagged(params, lambda x: onboard_rate_loop(params, x, u), k)


def _predicted_states(
    params: VehicleParams, action_type: str, cfg: SafetyFilterConfig, period_s: float, x0, f0, u, k=1.0
):
    """The look-ahead prediction: ``u`` for one period, then the brake up to
    ``lookahead_s``, through the first-order motor lag from the motor thrusts ``f0`` [N];
    the states at the end of the action's period and at the check times, and the times [s]."""
    xdot_action = _action_xdot(params, action_type, x0, u, k)
    if action_type == "velocity":
        brake_u = velocity_brake(params, k)
        xdot_brake = _lagged(
            params, lambda x: onboard_rate_loop(params, x, onboard_velocity_loop(params, x, brake_u)), k
        )
    elif action_type == "thrusts":
        xdot_brake = _lagged(params, lambda x: brake_motor_thrusts(params, cfg, x, k), k)
    else:
        xdot_brake = _lagged(params, lambda x: onboard_rate_loop(params, x, brake_ctbr(params, cfg, x, k)), k)

    holds = hold_steps(period_s)
    xm = _rk4(ca.vertcat(x0, f0), xdot_action, period_s, holds)
    # The state the action itself leaves is checked too: within one period a motor
    # command can add ~4 rad/s, which the brake would undo by the next check time.
    states, times = [xm[:NX]], [period_s]
    rest = float(cfg.lookahead_s) - period_s
    if holds > 1:
        # A long period: the brake flies as the vehicle flies it, its command computed at
        # the start of each period and held (RK4 steps of SQP_HOLD_S inside), checked at
        # the end of each period.
        n_periods = max(1, round(rest / period_s))
        for p in range(n_periods):
            x_hold = xm[:NX]
            held = ca.fmin(ca.fmax(_brake_action(params, action_type, cfg, x_hold, k), -1.0), 1.0)  # as applied
            xdot_held = _action_xdot(params, action_type, x_hold, held, k)
            xm = _rk4(xm, xdot_held, rest / n_periods, holds)
            states.append(xm[:NX])
            times.append(period_s + rest * (p + 1) / n_periods)
        return states, times
    n = int(cfg.lookahead_steps)
    J = min(int(cfg.check_points), n)
    h = rest / n
    ends = sorted({int(round((j + 1) * n / J)) for j in range(J)})
    done = 0
    for end in ends:
        xm = _rk4(xm, xdot_brake, h * (end - done), end - done)
        done = end
        states.append(xm[:NX])
        times.append(period_s + h * end)
    return states, times


def _brake_action(params: VehicleParams, action_type: str, cfg: SafetyFilterConfig, x, k):
    """The brake's normalised action at ``x`` (unclipped): zero velocity for ``velocity``
    (the onboard controller brakes and holds), the mixed brake thrusts for ``thrusts``,
    :func:`brake_ctbr` for ``ctbr``."""
    if action_type == "velocity":
        return velocity_brake(params, k)
    if action_type == "thrusts":
        return actions.ACTIONS["thrusts"].from_command(params, brake_motor_thrusts(params, cfg, x, k))
    return brake_ctbr(params, cfg, x, k)


def inflight_function(params: VehicleParams, action_type: str) -> ca.Function:
    """One segment of the commands in flight (:mod:`policies.safety_filter.delay`):
    ``inflight(x[13], f[4] (motor thrusts [N]), a[4], h [s], k) -> (x_h[13], f_h[4])``, the
    state and the motors after ``h`` seconds under the normalised action ``a`` already
    sent (one RK4 step of the look-ahead's own model, :func:`_action_xdot`, at the thrust
    ratio ``k``)."""
    actions.action_type(action_type)
    x = ca.SX.sym("x", NX)
    fm = ca.SX.sym("f", NU)
    a = ca.SX.sym("a", NU)
    h = ca.SX.sym("h")
    k = ca.SX.sym("k")
    xdot = _action_xdot(params, action_type, x, a, k)
    k1 = xdot(ca.vertcat(x, fm))
    k2 = xdot(ca.vertcat(x, fm) + 0.5 * h * k1)
    k3 = xdot(ca.vertcat(x, fm) + 0.5 * h * k2)
    k4 = xdot(ca.vertcat(x, fm) + h * k3)
    xm = ca.vertcat(x, fm) + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("inflight", [x, fm, a, h, k], [xm[:NX], xm[NX:]], ["x", "f", "a", "h", "k"], ["x_h", "f_h"])


def _ground_h(x, ground):
    """``h_g`` = height above the ground - clearance [m]."""
    return ground[0] + x[P_RB][2] - ground[1]


def _state_rows(x, limits):
    """``tilt = z_B . e_z - cos(tilt_max)``, ``rate = 1 - |omega_xy|^2 / rate_max^2`` and
    ``speed = 1 - |v|^2 / speed_max^2`` (``limits = [cos(tilt_max), rate_max [rad/s],
    lam_T [1/s], speed_max [m/s]]``): the flip the board counts, the roll/pitch rates the
    brake must be able to stop, and the speed it stops within the camera's range."""
    z_Bz = 1.0 - 2.0 * (x[Q_RB][1] ** 2 + x[Q_RB][2] ** 2)  # R(q)[2, 2]
    w = x[OMEGA_B]
    v = x[V_RB]
    return [z_Bz - limits[0], 1.0 - (w[0] ** 2 + w[1] ** 2) / limits[1] ** 2, 1.0 - ca.dot(v, v) / limits[3] ** 2]


def _fov_rows(x, fov):
    """Three rows ``>= 0`` inside the cone ``|v_left| <= c v_fwd + v0``, ``v_fwd >= -v0``
    (``fov = [forward x, forward y, c = tan(half angle), v0 [m/s]]``)."""
    v = x[V_RB]
    v_f = fov[0] * v[0] + fov[1] * v[1]
    v_l = -fov[1] * v[0] + fov[0] * v[1]
    return [fov[3] + fov[2] * v_f - v_l, fov[3] + fov[2] * v_f + v_l, fov[3] + v_f]


def _unseen_plane(x, o, r):
    """``(h, h_dot)`` of the half-space beyond the virtual point ``o`` (unseen space,
    ``n = o / |o|``): ``h = |o| - r_safe - p . n`` [m].  A plane, not a sphere: climbing or
    sliding past a virtual point does not get round the unseen space behind it."""
    d = ca.norm_2(o)
    n = o / d
    return d - r - ca.dot(x[P_RB], n), -ca.dot(x[V_RB], n)


def column_point(x, o, ground, above, base):
    """The point of the vertical column through ``o`` nearest the body ``x[P_RB]``: the
    column runs from the ground (``ground[0]`` below the body now) up to ``above`` over
    ``o``, or only up to ``o`` for a point less than ``base`` above the ground (a return
    of the grass or a bush, not of a trunk seen at flight height).  Its distance is the
    column's, and so are ``h`` and ``h'`` of a point barrier at it (the nearest point
    moves only along the column, normal to ``p - o'``)."""
    top = o[2] + ca.if_else(o[2] + ground[0] >= base, above, 0.0)
    z = ca.fmin(ca.fmax(x[P_RB][2], -ground[0]), top)
    return ca.vertcat(o[0], o[1], z)


def _braking_distance_row(x, o, r, a_T, plane: bool):
    """``d - r_safe - max(0, s)^2 / (2 a_T)`` [m]: the clearance left after braking at
    ``a_T`` from the approach speed ``s`` toward the point ``o`` (toward the unseen-space
    half-space beyond ``o`` for a ``plane``)."""
    if plane:  # the half-space's own h = gap - r_safe, and s = -h'
        h, h_dot = _unseen_plane(x, o, r)
        return h - ca.fmax(-h_dot, 0.0) ** 2 / (2.0 * a_T)
    e = o - x[P_RB]
    gap = ca.sqrt(ca.dot(e, e) + 1e-9)
    s = ca.dot(x[V_RB], e) / gap
    return gap - r - ca.fmax(s, 0.0) ** 2 / (2.0 * a_T)


def _barrier_rows(
    terms, x, O, n_planes: int, r, lam, ground, limits, fov, terminal: bool, a_T=None, column_above=None
) -> list:
    """The rows at state ``x``: the ``K`` points (the last ``n_planes`` of them unseen-space
    half-spaces), then :data:`EXTRA_ROWS`; the points' and the ground's barrier is ``h``
    along the look-ahead and at its end (``terminal``) ``psi_1 = h' + lam_T h``, or for the
    points the braking distance (:func:`_braking_distance_row`) where ``a_T`` is given.
    With ``column_above`` each obstacle point stands for its vertical column
    (:func:`column_point`)."""
    zero_u = ca.SX.zeros(NU)  # h and h_dot do not depend on the input
    lam_T = limits[2]
    rows = []
    K = O.shape[1]
    for k in range(K):
        plane = k >= K - n_planes
        o = O[:, k] if plane or column_above is None else column_point(x, O[:, k], ground, *column_above)
        if terminal and a_T is not None:
            rows.append(_braking_distance_row(x, o, r, a_T, plane))
            continue
        if plane:
            h_k, hd_k = _unseen_plane(x, o, r)
        else:
            h_k, hd_k, _, _ = terms(x, zero_u, o, r, lam)
        rows.append(hd_k + lam_T * h_k if terminal else h_k)
    h_g = _ground_h(x, ground)
    rows.append(x[V_RB][2] + lam_T * h_g if terminal else h_g)
    rows.extend(_state_rows(x, limits))
    rows.extend(_fov_rows(x, fov))
    return rows


def lookahead_function(
    params: VehicleParams,
    action_type: str,
    period_s: float,
    config: SafetyFilterConfig | None = None,
) -> ca.Function:
    """The rows of the module docstring along the look-ahead, and their Jacobian in the action.

    The prediction: one RK4 step of :func:`controllers.hunt.model.quadrotor_dynamics`
    (with the motor lag) over ``period_s`` with the normalised action ``u`` (motor
    thrusts for ``thrusts``, the onboard rate loop for ``ctbr``), then
    ``lookahead_steps`` RK4 steps under the brake up to ``lookahead_s``; the point
    barriers from :func:`controllers.hunt.model.cbf_terms`.

    Blocks of ``M = K + len(EXTRA_ROWS)`` rows: the state after the period, the
    ``check_points`` times (the last at ``T``), then the terminal blocks at ``T``: with
    ``terminal_deceleration`` the braking distance for the points and the unseen space,
    then ``psi_1 = h' + lam_T h`` (the only terminal block without it; the ground's in
    both; the other rows repeated).  Each row is held to both terminal blocks: the
    braking distance alone admitted random policies' fast, tumbling approaches that
    ``psi_1`` rejects (6 stress collisions against 2), ``psi_1`` alone admitted PPO's.

    :return: ``lookahead_cbf(x0[13], f0[4] (motor thrusts [N]), u[4], O_RO[3xK],
        r_safe, lam, ground[2] ([height above the ground, clearance] [m]),
        limits[4] ([cos(tilt_max), rate_max, lam_T, speed_max]), fov[4], margins[B]
        (each block's robust margin [m], added to ``r_safe`` and to the ground clearance,
        in its rows along the look-ahead and in their value now;
        :mod:`policies.safety_filter.robust`), thrust_scale (the thrust ratio ``k`` of
        :func:`brake_motor_thrusts`; 1: the published vehicle)) ->
        (rows_t[B*M], drows_t_du[B*M x 4], rows_0[B*M], x_T[13])``: ``B = J + 1 +
        n_T`` blocks (``n_T = fn.n_terminal``, 1 or 2), row ``b M + k`` is row ``k`` of
        block ``b``; ``rows_0`` each block's rows at ``x0`` (zero-order, the terminal
        blocks' own form), with the block's margin.
        The period's end and the check times are ``fn.check_times_s`` (J + 1,) [s].
    """
    actions.action_type(action_type)
    cfg = config or SafetyFilterConfig()
    T = float(cfg.lookahead_s)
    if not 0 < period_s < T:
        raise ValueError(f"lookahead_s ({T} s) must exceed the control period ({period_s} s)")
    terms = cbf_terms(params)
    x0 = ca.SX.sym("x0", NX)
    f0 = ca.SX.sym("f0", NU)  # motor thrusts now [N] (the lag's state)
    u = ca.SX.sym("u", NU)
    O = ca.SX.sym("O_RO", 3, cfg.n_rows)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    ground = ca.SX.sym("ground", 2)  # [height of the body above the ground, clearance] [m]
    # Field-of-view cone of the velocity: [forward x, forward y, tan(half angle), v0 [m/s]].
    fov = ca.SX.sym("fov", 4)
    limits = ca.SX.sym("limits", 4)  # [cos(tilt_max), rate_max [rad/s], lam_T [1/s], speed_max [m/s]]
    k = ca.SX.sym("thrust_scale")  # the thrust ratio (OnboardEstimate.thrust_ratio; 1: nominal)
    states, times = _predicted_states(params, action_type, cfg, period_s, x0, f0, u, k)
    col = None if cfg.column_above is None else (cfg.column_above, cfg.column_base)
    # The terminal blocks: the braking distance (if on), then psi_1.
    terminal = [None] if cfg.terminal_deceleration is None else [cfg.terminal_deceleration, None]
    # The robust margin of each predicted block [m] (0: the nominal rows, value for value).
    margins = ca.SX.sym("margins", len(states) + len(terminal))

    def args(b=None):
        if b is None:
            return (O, cfg.n_unseen, r, lam, ground, limits, fov)
        m = margins[b]
        return (O, cfg.n_unseen, r + m, lam, ca.vertcat(ground[0], ground[1] + m), limits, fov)

    # Each block's value now, with the block's own margin (the robust barrier h - m, so
    # that inside the margin's band the block asks for recovery at rate lam, as inside
    # r_safe, instead of being infeasible): the zero-order rows for the period's end and
    # the check times, each terminal block's own form for it.
    rows_now = [_barrier_rows(terms, x0, *args(b), False, column_above=col) for b in range(len(states))]
    rows_now.extend(
        _barrier_rows(terms, x0, *args(len(states) + i), True, a_T, column_above=col) for i, a_T in enumerate(terminal)
    )
    psi_0 = ca.vertcat(*[row for block in rows_now for row in block])
    blocks = [_barrier_rows(terms, xj, *args(b), False, column_above=col) for b, xj in enumerate(states)]
    blocks.extend(
        _barrier_rows(terms, states[-1], *args(len(states) + i), True, a_T, column_above=col)
        for i, a_T in enumerate(terminal)
    )
    psi_t = ca.vertcat(*[row for block in blocks for row in block])
    fn = ca.Function(
        "lookahead_cbf",
        [x0, f0, u, O, r, lam, ground, limits, fov, margins, k],
        [psi_t, ca.densify(ca.jacobian(psi_t, u)), psi_0, states[-1]],
        ["x0", "f0", "u", "O_RO", "r_safe", "lam", "ground", "limits", "fov", "margins", "thrust_scale"],
        ["rows_t", "drows_t_du", "rows_0", "x_T"],
    )
    fn.check_times_s = np.asarray(times)  # type: ignore[attr-defined]
    fn.n_terminal = len(terminal)  # type: ignore[attr-defined]
    fn.n_blocks = len(states) + len(terminal)  # type: ignore[attr-defined]
    return fn


def packed_function(fn: ca.Function, n_outputs: int | None = None) -> ca.Function:
    """``fn`` with its inputs stacked into one vector and its first ``n_outputs`` outputs
    (all: ``None``) into another, each column-major (``vec``): the single-input,
    single-output form that :func:`controllers.hunt.codegen.load_function` compiles."""
    ins = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    outs = fn(*ins)
    outs = outs[: n_outputs if n_outputs is not None else len(outs)]
    return ca.Function(
        f"{fn.name()}_packed", [ca.vertcat(*[ca.vec(i) for i in ins])], [ca.vertcat(*[ca.vec(o) for o in outs])]
    )

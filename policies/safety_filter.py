"""OSQP CBF safety filter for learned actions (paper: Collision Avoidance, as a filter).

Given a proposed action ``u_l`` (normalised, ``[-1, 1]^4``), the onboard estimate and the
obstacle points of the depth image, solve::

    min_u  sum_i w_i (u_i - u_l,i)^2
    s.t.   G_k u >= b_k          for the K obstacle points   (CBF rows, below)
           -1 <= u <= 1          (actuator bounds of the normalised action)

with OSQP, set up once (fixed sparsity: K dense CBF rows plus the identity) and only
re-parameterised (``q``, ``A`` values, ``l``) and warm-started each step.  ``w = 1``
except 10 on the ``ctbr`` collective (a unit of it is 2 g of thrust: unweighted, the QP
buys safety by climbing or diving).  A step larger than 0.1 is re-linearised at the
solution and solved once more (two SQP iterations at most).

The points: the expert's own TTC selection
(:func:`controllers.hunt.obstacles.select_obstacles_by_ttc`, shared code) for K = 10
points, ranked with ``r_safe = 0`` and ``ttc_max = 2 s`` (below), plus the 4 nearest
points of the frame and of the points selected over the last 3 s within 3 m (moved
with the body: a trunk inside the camera's 0.3 m near range or turned out of view is
still there), and 3 virtual points 1.5 m left, right and behind for the space the
forward camera has not seen (unseen is occupied: it bounds the sideways and backward
speed to about 1.9 m/s): K = 17 point rows.  One more row keeps the barometric height
above ``ground_clearance`` (0.5 m; the forward camera does not see the ground under
the vehicle), and three optional rows (``fov_half_angle``, off by default) keep the
horizontal velocity inside the camera's field of view.
With the paper's ranking alone, points already inside ``r_safe`` rank by a negative
TTC (the barely approaching, tangential ones first), a slow drift toward far points
fills all ten with far points, and on a wall the ten cluster above-ahead while
climbing; each of these let the point straight ahead drop out in tests.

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
filter's own brake (the backup controller below) for the rest of ``T``, integrated
(RK4) through the nominal model :func:`controllers.hunt.model.quadrotor_dynamics` and,
for ``ctbr`` actions and the brake, the published onboard rate loop
(``tau = J K (omega_cmd - omega) + omega x J omega``, allocated with the published
allocation matrix, motor clipping left out).  ``u`` moves ``x_T`` through the state
after one period (attitude rate, tilt, velocity), so all four inputs have authority for
both action types.  ``psi_1,k(x_T(u))`` is linearised about the proposal (CasADi AD,
built once): ``G_k (u - u_l) >= exp(-lam t_j) psi_1,k(x_0) - psi_1,k(x(t_j; u_l))``;
rows are scaled to unit norm (distance in action space).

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

The brake (backup controller) and infeasible problems
-----------------------------------------------------
Velocity to zero with the attitude it needs, the vertical at hover thrust::

    a_des   = [sat(-k_v v_xy), g - k_vz v_z]           (sat: tilt limit, smooth)
    F       = m a_des . z_B,   omega_cmd = k_att R^T (z_B x a_des/|a_des|),  yaw rate 0

(the cascade controller's loops with ``speed_scale = 0``, written in CasADi so the
look-ahead can differentiate through it; at rest it is hover thrust, level attitude,
zero rates).  For ``thrusts`` its rate command goes through the rate loop on the gyro.
A violated row no input reaches, OSQP's primal-infeasible status, or a failed or
inaccurate solve (residual worse than ``residual_tol``) return the brake, counted as
``infeasible`` or ``solver_failed`` in the stats.

Onboard estimate
----------------
Only the observation is read: ``q_RB`` (``attitude``), ``v_RB = R(q_RB) v_B`` from the
visual-odometry velocity (the last valid one is held), ``omega_B`` from the gyro,
``p_RB = 0`` (the filter works in R axes centred on the body), and obstacle points from
each new depth frame (:func:`controllers.hunt.obstacles.depth_to_points_R`), kept as
body offsets between frames and moved by ``-v_RB dt`` as the expert does.  No depth key
(``depth=False``) means no obstacle rows: the filter only clips.

Usage::

    env = gym.make("HuntForest-v0", action_type="ctbr")
    safe = SafePolicy(policies.load("bc:checkpoints/bc_forest_ctbr.zip", env), env)
    safe.reset(0); a = safe.act(obs); safe.filter_stats, safe.last_change

    env = FlattenHuntObservation(SafetyFilterWrapper(gym.make("HuntForest-v0")))  # RL side
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import gymnasium as gym
import numpy as np
import scipy.sparse as sp

from controllers.hunt.model import (
    NU,
    NX,
    Q_RB,
    V_RB,
    QuadrotorModel,
    _quat_to_rotmat,  # the model's own R(q), so the look-ahead has no second formula
    cbf_terms,
    quadrotor_dynamics,
)
from controllers.hunt.obstacles import depth_to_points_R, select_obstacles_by_ttc
from hunt_env.frames import quat_rotate, quat_to_rotmat
from hunt_env.vehicle import VehicleParams, allocation_matrix
from policies.base import PolicyBase, as_policy

__all__ = [
    "FORMULATIONS",
    "SafetyFilterConfig",
    "FilterResult",
    "SafetyFilter",
    "OnboardEstimate",
    "SafePolicy",
    "SafetyFilterWrapper",
    "lookahead_function",
    "brake_function",
    "benchmark_filter",
]

FORMULATIONS = ("lookahead", "instant")
_ACTION_TYPES = ("thrusts", "ctbr")
#: QP cost weights per input.  A unit of normalised ctbr collective is 2 g of thrust, a
#: unit of rate 6 rad/s; unweighted, the QP buys safety with collective (climbs, dives).
_DEFAULT_WEIGHTS = {"ctbr": (10.0, 1.0, 1.0, 1.0), "thrusts": (1.0, 1.0, 1.0, 1.0)}


@dataclass(frozen=True)
class SafetyFilterConfig:
    """Settings of the filter (SI units; defaults from the expert's NMPC where shared).

    :param n_obstacles: points of least time to collision per step (the NMPC's 10).
    :param n_nearest: nearest points added to them: K = ``n_obstacles + n_nearest`` rows.
        The TTC ranking alone fills all ten with one cluster (on a wall, the points
        above-ahead while climbing) and can drop the point straight ahead.
    :param r_safe: safety radius [m] (the NMPC's 0.6 m: 0.19 m collision radius plus
        margin for depth noise and estimator drift).
    :param cbf_rate: barrier rate ``lam`` [1/s] (the NMPC's 3).
    :param formulation: ``lookahead`` (default) or ``instant`` (module docstring).
    :param lookahead_s: look-ahead ``T`` [s]: one control period of the action, then
        the brake.
    :param lookahead_steps: RK4 steps of the brake phase.
    :param check_points: times along the look-ahead where the condition is checked.
    :param brake_k_v: horizontal velocity gain of the brake [1/s].
    :param brake_k_vz: vertical velocity gain of the brake [1/s].
    :param brake_k_att: attitude gain of the brake [1/s].
    :param brake_max_tilt: tilt limit of the brake [rad].
    :param depth_stride: pixel stride of the point cloud.
    :param fov_half_angle: the horizontal velocity is kept in a cone of this half angle
        about the heading (the depth camera's is 43.5 deg), ``|v_left| <= tan(a) v_fwd +
        fov_speed`` and ``v_fwd >= -fov_speed``: the vehicle does not fly fast where its
        camera has not looked.  ``None`` (default): off.  On 20 validation seeds of
        HuntForest-v0, 35 deg cut the BC student's collisions from 3 to 1 but raised the
        PPO policy's from 2 to 8 (it flies sideways and spins; the extra rows conflict
        with the obstacle rows and the linearisation fails), so it is opt-in.
    :param fov_speed: speed allowed outside the cone [m/s].
    :param ground_clearance: the ground is a barrier this far below the body [m], from the
        barometric altitude (``None``: no ground row).  The forward camera does not see
        the ground under the vehicle.
    :param memory_s: how long a point stays a candidate for the nearest rows after it
        was last selected [s] (moved by ``-v dt`` meanwhile).
    :param memory_radius: only points nearer than this are remembered [m].
    :param unseen_distance: virtual points this far to the left, right and back of the
        body (horizontal, at the current heading) stand for the space the forward camera
        has not seen: unseen is treated as occupied, which bounds the speed toward it
        (about ``lam (D^2 - r_safe^2) / (2 D)``, 1.9 m/s at 1.5 m).  ``None``: off.
    :param ttc_max: TTC horizon of the point selection [s]; points further in time rank
        by distance.
    :param weights: QP cost ``sum_i w_i (u_i - u_l,i)^2``; ``None``: 10 on the ctbr
        collective (a unit is 2 g), 1 elsewhere.
    :param sqp_iterations: linearisations per step: a step larger than
        ``relinearise_change`` is re-linearised at the solution and solved again.
    :param relinearise_change: see ``sqp_iterations`` (normalised units).
    :param change_tol: an action change above this (2-norm, normalised units) counts as
        an intervention.
    :param residual_tol: largest accepted constraint violation of a returned solution,
        in normalised action units (rows are unit-norm); worse is a solver failure.
    :param margin: the QP aims this far inside each row, so that OSQP's tolerance never
        lands a solution on the wrong side.
    :param eps: OSQP's absolute and relative tolerances.
    :param max_iter: OSQP's iteration limit.
    """

    n_obstacles: int = 10
    n_nearest: int = 4
    r_safe: float = 0.6
    cbf_rate: float = 3.0
    formulation: str = "lookahead"
    lookahead_s: float = 0.5
    lookahead_steps: int = 8
    check_points: int = 8
    brake_k_v: float = 2.5
    brake_k_vz: float = 3.0
    brake_k_att: float = 8.0
    brake_max_tilt: float = math.radians(35.0)
    depth_stride: int = 1
    ttc_max: float = 2.0
    ground_clearance: float | None = 0.5
    memory_s: float = 3.0
    unseen_distance: float | None = 1.5
    fov_half_angle: float | None = None
    fov_speed: float = 0.5
    memory_radius: float = 3.0
    weights: tuple[float, float, float, float] | None = None
    sqp_iterations: int = 2
    relinearise_change: float = 0.1
    change_tol: float = 1e-6
    residual_tol: float = 1e-6
    margin: float = 1e-5
    eps: float = 1e-6
    max_iter: int = 1000

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"SafetyFilterConfig.formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if isinstance(self.n_nearest, bool) or int(self.n_nearest) != self.n_nearest or self.n_nearest < 0:
            raise ValueError(f"SafetyFilterConfig.n_nearest must be an integer >= 0, got {self.n_nearest!r}")
        if self.weights is not None and (len(self.weights) != 4 or min(self.weights) <= 0):
            raise ValueError(f"SafetyFilterConfig.weights must be 4 positive numbers, got {self.weights!r}")
        for name in ("n_obstacles", "lookahead_steps", "sqp_iterations", "check_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"SafetyFilterConfig.{name} must be an integer >= 1, got {value!r}")
        for name in (
            "r_safe",
            "cbf_rate",
            "lookahead_s",
            "eps",
            "ttc_max",
            "memory_s",
            "memory_radius",
            "brake_k_v",
            "brake_k_vz",
            "brake_k_att",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyFilterConfig.{name} must be > 0, got {value!r}")
        if self.unseen_distance is not None and not (
            np.isfinite(self.unseen_distance) and self.unseen_distance > self.r_safe
        ):
            raise ValueError(
                f"SafetyFilterConfig.unseen_distance must exceed r_safe or be None, got {self.unseen_distance!r}"
            )
        if self.ground_clearance is not None and not (
            np.isfinite(self.ground_clearance) and self.ground_clearance >= 0
        ):
            raise ValueError(f"SafetyFilterConfig.ground_clearance must be >= 0 or None, got {self.ground_clearance!r}")
        if not 0 < self.brake_max_tilt < math.pi / 2:
            raise ValueError(f"SafetyFilterConfig.brake_max_tilt must be in (0, pi/2) rad, got {self.brake_max_tilt!r}")
        for name in ("change_tol", "residual_tol", "margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SafetyFilterConfig.{name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def n_unseen(self) -> int:
        """Virtual points standing for the space the forward camera does not see."""
        return 0 if self.unseen_distance is None else 3

    @property
    def n_rows(self) -> int:
        """K, the point rows of the QP: TTC points, nearest points, unseen-space points."""
        return int(self.n_obstacles) + int(self.n_nearest) + self.n_unseen


class FilterResult(NamedTuple):
    """One filter step.

    :param action: the action to apply (4,), float32, in ``[-1, 1]``.
    :param status: ``pass`` (proposal already safe, returned unchanged), ``filtered``
        (QP solution), ``infeasible`` (brake) or ``solver_failed`` (brake).
    :param change: ``|action - proposal|_2`` in normalised units.
    :param residual: smallest ``G_k u - b_k`` over the active rows at the returned
        action (>= 0 means every constraint holds; ``inf`` without active rows).
    :param solve_ms: time in OSQP's update and solve [ms] (0 when no QP was needed).
    """

    action: np.ndarray
    status: str
    change: float
    residual: float
    solve_ms: float


# --------------------------------------------------------------------------- the model
def _dm(values) -> ca.DM:
    return ca.DM(np.asarray(values, dtype=float))


def _onboard_rate_loop(params: VehicleParams, x, a):
    """Motor thrusts [N] of the published onboard rate loop for a normalised ctbr action
    ``a`` (``hunt_env.vehicle.rate_controller`` without the motor clipping; the action map
    of ``hunt_env.env.HuntEnv._motor_commands``), as CasADi."""
    collective = 0.5 * (a[0] + 1.0) * 4.0 * params.max_motor_thrust
    omega_cmd = a[1:4] * _dm(params.max_body_rate)
    J = _dm(params.inertia)
    w = x[10:13]
    tau = J * (_dm(params.rate_gain) * (omega_cmd - w)) + ca.cross(w, J * w)
    return _dm(np.linalg.inv(allocation_matrix(params))) @ ca.vertcat(collective, tau)


def _brake_ctbr(params: VehicleParams, cfg: SafetyFilterConfig, x):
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
    return ca.vertcat(
        collective / (4.0 * params.max_motor_thrust) * 2.0 - 1.0,
        omega_cmd / _dm(params.max_body_rate),
    )


def brake_function(params: VehicleParams, action_type: str, config: SafetyFilterConfig | None = None) -> ca.Function:
    """The brake as the environment's normalised action: ``brake(x[13]) -> a[4]``
    (unclipped; for ``thrusts`` the rate loop on ``omega_B`` gives the motor thrusts)."""
    cfg = config or SafetyFilterConfig()
    x = ca.SX.sym("x", NX)
    a = _brake_ctbr(params, cfg, x)
    if action_type == "thrusts":
        a = 2.0 * _onboard_rate_loop(params, x, a) / params.max_motor_thrust - 1.0
    return ca.Function("brake", [x], [a], ["x"], ["a"])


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

    A last row per time is the ground: ``h_g = z_ground + p_z - clearance`` [m] (the
    barometric height above the take-off ground), ``psi_1 = h_g' + lam h_g``.

    :return: ``lookahead_cbf(x0[13], u[4], O_RO[3xK], r_safe, lam, ground[2]) ->
        (psi1_t[J*(K+1)], dpsi1_t_du[J*(K+1) x 4], psi1_0[K+1], x_T[13])`` (``psi_1`` in
        m^2/s for points, m/s for the ground; row ``j (K+1) + k`` is point ``k`` at
        ``t_j``); the times are ``fn.check_times_s`` (J,) [s].
    """
    if action_type not in _ACTION_TYPES:
        raise ValueError(f"action_type must be one of {_ACTION_TYPES}, got {action_type!r}")
    cfg = config or SafetyFilterConfig()
    T = float(cfg.lookahead_s)
    if not 0 < period_s < T:
        raise ValueError(f"lookahead_s ({T} s) must exceed the control period ({period_s} s)")
    f = quadrotor_dynamics(params)
    terms = cbf_terms(params)
    K = cfg.n_rows
    x0 = ca.SX.sym("x0", NX)
    u = ca.SX.sym("u", NU)
    O = ca.SX.sym("O_RO", 3, K)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    ground = ca.SX.sym("ground", 2)  # [height of the body above the ground, clearance] [m]
    # Field-of-view cone of the velocity: [forward x, forward y, tan(half angle), v0 [m/s]].
    fov = ca.SX.sym("fov", 4)

    def xdot_action(x):
        if action_type == "thrusts":
            return f(x, 0.5 * (u + 1.0) * params.max_motor_thrust)
        return f(x, _onboard_rate_loop(params, x, u))

    def xdot_brake(x):
        return f(x, _onboard_rate_loop(params, x, _brake_ctbr(params, cfg, x)))

    def rk4(x, xdot, duration, n):
        h = float(duration) / n
        for _ in range(n):
            k1 = xdot(x)
            k2 = xdot(x + 0.5 * h * k1)
            k3 = xdot(x + 0.5 * h * k2)
            k4 = xdot(x + h * k3)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    n = int(cfg.lookahead_steps)
    J = min(int(cfg.check_points), n)
    h = (T - period_s) / n
    ends = sorted({int(round((j + 1) * n / J)) for j in range(J)})
    x = rk4(x0, xdot_action, period_s, 1)
    states, times, done = [], [], 0
    for end in ends:
        x = rk4(x, xdot_brake, h * (end - done), end - done)
        done = end
        states.append(x)
        times.append(period_s + h * end)
    zero_u = ca.SX.zeros(NU)  # h and h_dot do not depend on the input

    def ground_psi(x):  # h_g = height above ground - clearance [m], psi_1 = h_g' + lam h_g
        return x[5] + lam * (ground[0] + x[2] - ground[1])

    psi_t, psi_0 = [], []
    for k in range(K):
        h0, hd0, _, _ = terms(x0, zero_u, O[:, k], r, lam)
        psi_0.append(hd0 + lam * h0)

    def fov_rows(x):  # >= 0 inside the cone |v_left| <= c v_fwd + v0, v_fwd >= -v0
        v_f = fov[0] * x[3] + fov[1] * x[4]
        v_l = -fov[1] * x[3] + fov[0] * x[4]
        return [fov[3] + fov[2] * v_f - v_l, fov[3] + fov[2] * v_f + v_l, fov[3] + v_f]

    psi_0.append(ground_psi(x0))
    psi_0.extend(fov_rows(x0))
    for xj in states:  # row j (K + 4) + k: point k, then the ground, then 3 FOV rows
        for k in range(K):
            hj, hdj, _, _ = terms(xj, zero_u, O[:, k], r, lam)
            psi_t.append(hdj + lam * hj)
        psi_t.append(ground_psi(xj))
        psi_t.extend(fov_rows(xj))
    psi_t = ca.vertcat(*psi_t)
    psi_0 = ca.vertcat(*psi_0)
    fn = ca.Function(
        "lookahead_cbf",
        [x0, u, O, r, lam, ground, fov],
        [psi_t, ca.densify(ca.jacobian(psi_t, u)), psi_0, states[-1]],
        ["x0", "u", "O_RO", "r_safe", "lam", "ground", "fov"],
        ["psi1_t", "dpsi1_t_du", "psi1_0", "x_T"],
    )
    fn.check_times_s = np.asarray(times)  # type: ignore[attr-defined]
    return fn


# --------------------------------------------------------------------------- the QP
class SafetyFilter:
    """The QP of the module docstring, built once and re-parameterised each call.

    :param vehicle: published vehicle parameters.
    :param action_type: ``thrusts`` or ``ctbr``.
    :param config: settings.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        action_type: str = "thrusts",
        config: SafetyFilterConfig | None = None,
        period_s: float = 0.02,
    ):
        import osqp

        if action_type not in _ACTION_TYPES:
            raise ValueError(f"SafetyFilter: action_type must be one of {_ACTION_TYPES}, got {action_type!r}")
        self.vehicle = vehicle
        self.action_type = action_type
        self.config = cfg = config or SafetyFilterConfig()
        if cfg.formulation == "instant" and action_type == "ctbr":
            raise ValueError(
                "SafetyFilter: formulation='instant' has no authority over body rates (ctbr); use 'lookahead'"
            )
        self.n_points = cfg.n_rows
        self.K = K = cfg.n_rows + 4  # QP rows: the points, the ground, 3 field-of-view rows
        # Velocity-level rows (field of view) keep psi(t_j) >= min(0, decay psi(0)).
        self._floored = np.zeros(K, dtype=bool)
        self._floored[-3:] = True
        self.period_s = float(period_s)
        if cfg.formulation == "lookahead":
            self._rows = lookahead_function(vehicle, action_type, self.period_s, cfg)
            self._decays = np.exp(-cfg.cbf_rate * self._rows.check_times_s)
        else:
            self._model = QuadrotorModel(vehicle)
        self._brake_fn = brake_function(vehicle, action_type, cfg)
        # Fixed sparsity: K dense CBF rows over the 4 inputs, then the identity (bounds).
        self._dense_rows = np.repeat(np.arange(K), NU)
        rows = np.concatenate([np.tile(np.arange(K), NU), K + np.arange(NU)])
        cols = np.concatenate([np.repeat(np.arange(NU), K), np.arange(NU)])
        self._A = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(K + NU, NU))
        self._A.sort_indices()
        self._Ax = np.ones((NU, K + 1))
        self._l = np.concatenate([np.full(K, -np.inf), -np.ones(NU)])
        self._u = np.concatenate([np.full(K, np.inf), np.ones(NU)])
        self._solver = osqp.OSQP()
        self._weights = np.asarray(
            cfg.weights if cfg.weights is not None else _DEFAULT_WEIGHTS[action_type], dtype=float
        )
        self._solver.setup(
            sp.csc_matrix(np.diag(2.0 * self._weights)),
            np.zeros(NU),
            self._A,
            self._l,
            self._u,
            verbose=False,
            warm_starting=True,
            polishing=False,
            eps_abs=cfg.eps,
            eps_rel=cfg.eps,
            eps_prim_inf=1e-5,
            eps_dual_inf=1e-5,
            max_iter=int(cfg.max_iter),
        )
        self.last_rows: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ rows
    def constraint_rows(
        self,
        x0: np.ndarray,
        proposal: np.ndarray,
        points_R: np.ndarray,
        is_real: np.ndarray,
        altitude: float | None = None,
    ):
        """The CBF rows ``(G (K, 4), b (K,))``, ``G u >= b``, unit-norm rows; rows of
        padded points are zero with ``b = -inf``.  A row with no authority keeps
        ``G = 0`` and its ``b`` (``b > 0`` then means infeasible)."""
        cfg = self.config
        O = np.asarray(points_R, dtype=float).reshape(self.n_points, 3)
        use_ground = (
            cfg.formulation == "lookahead"
            and cfg.ground_clearance is not None
            and altitude is not None
            and bool(np.isfinite(altitude))
        )
        use_fov = cfg.formulation == "lookahead" and cfg.fov_half_angle is not None
        real = np.concatenate([np.asarray(is_real, dtype=bool).reshape(self.n_points), [use_ground], [use_fov] * 3])
        if cfg.formulation == "lookahead":
            ground = [float(altitude) if use_ground else 1e3, float(cfg.ground_clearance or 0.0)]
            R = quat_to_rotmat(np.asarray(x0[Q_RB], dtype=float))
            fwd = np.array([R[0, 0], R[1, 0]])
            nf = float(np.linalg.norm(fwd))
            fwd = fwd / nf if nf > 1e-6 else np.array([1.0, 0.0])
            fov = [fwd[0], fwd[1], math.tan(cfg.fov_half_angle or 0.5), cfg.fov_speed]
            psi_t, dpsi, psi_0, _ = self._rows(x0, proposal, O.T, cfg.r_safe, cfg.cbf_rate, ground, fov)
            J = self._decays.size
            psi_t = np.asarray(psi_t, dtype=float).reshape(J, self.K)
            G_all = np.asarray(dpsi, dtype=float).reshape(J, self.K, NU)
            # psi_1(t_j) >= exp(-lam t_j) psi_1(0); per point the time with least slack
            # (in action-space distance) at the linearisation point becomes its row.
            bound = self._decays[:, None] * np.asarray(psi_0, dtype=float).reshape(1, self.K)
            bound = np.where(self._floored[None, :], np.minimum(bound, 0.0), bound)
            slack = psi_t - bound
            dist = slack / np.maximum(np.linalg.norm(G_all, axis=2), 1e-12)
            j = np.argmin(dist, axis=0)
            idx = np.arange(self.K)
            G = G_all[j, idx]
            b = G @ proposal - slack[j, idx]
        else:
            c, Gf = self._model.cbf_affine(x0, O, cfg.r_safe, cfg.cbf_rate)
            # psi = c + Gf f, with f = (u + 1) f_max / 2:  G u >= b  (no ground row)
            G = np.vstack([Gf * (0.5 * self.vehicle.max_motor_thrust), np.zeros((4, NU))])
            b = np.append(-(c + Gf @ np.full(NU, 0.5 * self.vehicle.max_motor_thrust)), [-np.inf] * 4)
        norm = np.linalg.norm(G, axis=1)
        live = norm > 1e-9
        G = np.where(live[:, None], G / np.where(live, norm, 1.0)[:, None], 0.0)
        b = np.where(live, b / np.where(live, norm, 1.0), b)
        G[~real] = 0.0
        b = np.where(real, b, -np.inf)
        return G, b

    # ------------------------------------------------------------------ filter
    def filter(
        self,
        proposal: np.ndarray,
        x0: np.ndarray,
        points_R: np.ndarray,
        is_real: np.ndarray,
        altitude: float | None = None,
    ) -> FilterResult:
        """Filter one proposed action.

        :param proposal: normalised action (4,); clipped to the bounds first.
        :param x0: the estimate ``[p_RB, v_RB, q_RB, omega_B]`` (13,) in R.
        :param points_R: obstacle points (K, 3) [m] in R, e.g. ``select_obstacles_by_ttc``.
        :param is_real: which points are real (K,); padded ones are ignored.
        :param altitude: height of the body above the ground [m] (barometer) for the
            ground row; ``None`` leaves the ground out.
        """
        cfg = self.config
        u_l = np.clip(np.nan_to_num(np.asarray(proposal, dtype=float).reshape(NU)), -1.0, 1.0)
        x0 = np.asarray(x0, dtype=float).reshape(NX)
        G, b = self.constraint_rows(x0, u_l, points_R, is_real, altitude)
        self.last_rows = (G, b)
        active = np.isfinite(b)
        residual0 = float(np.min(G[active] @ u_l - b[active])) if active.any() else math.inf
        if residual0 >= 0.0:
            return FilterResult(u_l.astype(np.float32), "pass", 0.0, residual0, 0.0)
        solve_ms = 0.0
        u_lin = u_l
        for iteration in range(int(cfg.sqp_iterations)):
            dead = active & ~np.any(G != 0.0, axis=1)
            if np.any(b[dead] > 0.0):  # a violated row no input reaches
                return self._brake(u_l, x0, "infeasible", residual0, solve_ms)
            t0 = time.perf_counter()
            l = self._l.copy()
            l[: self.K] = np.where(active & ~dead, b + cfg.margin, -np.inf)
            # Ax in CSC order: per input column, the K CBF rows then its bound row.
            self._Ax[:, : self.K] = G.T
            self._solver.update(q=-2.0 * self._weights * u_l, Ax=self._Ax.reshape(-1), l=l)
            res = self._solver.solve(raise_error=False)
            solve_ms += 1e3 * (time.perf_counter() - t0)
            if res.info.status_val in (3, 4):  # OSQP_PRIMAL_INFEASIBLE(_INACCURATE)
                return self._brake(u_l, x0, "infeasible", residual0, solve_ms)
            u = None if res.x is None else np.asarray(res.x, dtype=float)
            if u is None or not np.all(np.isfinite(u)):
                return self._brake(u_l, x0, "solver_failed", residual0, solve_ms)
            u = np.clip(u, -1.0, 1.0)
            residual = float(np.min(G[active] @ u - b[active]))
            if residual < -cfg.residual_tol:
                return self._brake(u_l, x0, "solver_failed", residual, solve_ms)
            if iteration + 1 == cfg.sqp_iterations or np.linalg.norm(u - u_lin) < cfg.relinearise_change:
                break
            # A large step: re-linearise at the solution (one more SQP iteration) unless
            # the solution already satisfies the rows linearised at itself.
            G2, b2 = self.constraint_rows(x0, u, points_R, is_real, altitude)
            if float(np.min(G2[active] @ u - b2[active])) >= 0.0:
                break
            G, b, u_lin = G2, b2, u
            self.last_rows = (G, b)
        change = float(np.linalg.norm(u - u_l))
        return FilterResult(u.astype(np.float32), "filtered", change, residual, solve_ms)

    def brake_action(self, x0: np.ndarray) -> np.ndarray:
        """The brake (module docstring) at the estimate ``x0``, clipped to the bounds."""
        a = np.asarray(self._brake_fn(np.asarray(x0, dtype=float))).ravel()
        a = np.where(np.isfinite(a), a, 0.0)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def _brake(self, u_l, x0, status, residual, solve_ms) -> FilterResult:
        a = self.brake_action(x0)
        return FilterResult(a, status, float(np.linalg.norm(a - u_l)), residual, solve_ms)


# --------------------------------------------------------------------------- estimate
class OnboardEstimate:
    """The filter's state from the observation alone (module docstring, Onboard estimate).

    :param camera: the depth camera's :class:`hunt_env.camera.CameraParams`.
    :param dt: control period [s].
    :param config: filter settings (K, r_safe, depth stride).
    """

    def __init__(self, camera, dt: float, config: SafetyFilterConfig):
        self.camera = camera
        self.dt = float(dt)
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.v_RB = np.zeros(3)
        self.offsets_R = np.zeros((0, 3))
        self.ages_s = np.zeros(0)
        self._last_depth = None

    def update(self, obs: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, float | None]:
        """``(x0 (13,), points_R (K, 3), is_real (K,), altitude [m] or None)``."""
        cfg = self.config
        q = np.asarray(obs["attitude"], dtype=float)
        n = float(np.linalg.norm(q))
        q = q / n if np.isfinite(n) and n > 1e-6 else np.array([1.0, 0.0, 0.0, 0.0])
        v_B = np.asarray(obs["velocity"], dtype=float)
        valid = np.asarray(obs.get("velocity_valid", [0.0]), dtype=float).reshape(-1)[0]
        if valid > 0.5 and np.all(np.isfinite(v_B)):
            self.v_RB = quat_rotate(q, v_B)
        gyro = np.asarray(obs.get("gyro", np.zeros(3)), dtype=float)
        x0 = np.zeros(NX)
        x0[V_RB] = self.v_RB
        x0[Q_RB] = q
        x0[10:13] = np.where(np.isfinite(gyro), gyro, 0.0)
        # Between depth frames the body-relative offsets move opposite to the body.
        if len(self.offsets_R):
            self.offsets_R = self.offsets_R - self.v_RB * self.dt
            self.ages_s = self.ages_s + self.dt
        depth = obs.get("depth")
        if depth is not None and not (self._last_depth is not None and np.array_equal(depth, self._last_depth)):
            self._last_depth = np.array(depth, copy=True)
            d = np.where(np.isfinite(depth), depth, 0.0)
            pts = depth_to_points_R(d, self.camera, q, np.zeros(3), stride=cfg.depth_stride)
            # Ranked by pure time to contact (r_safe = 0 in the ranking: with r_safe in it,
            # points already inside the radius get TTC <= 0 and the barely approaching,
            # tangential ones rank first) within ttc_max; beyond it by distance, so that a
            # slow drift toward far points never pushes the nearest ones out of the K.
            sel = select_obstacles_by_ttc(
                pts, np.zeros(3), self.v_RB, K=cfg.n_obstacles, r_safe=0.0, ttc_max=cfg.ttc_max
            )
            chosen = [sel.points_R[sel.is_real]]
            ages = [np.zeros(int(sel.is_real.sum()))]
            if cfg.n_nearest:
                # The nearest points of this frame and of the remembered ones: a trunk
                # closer than the camera's near range (0.3 m) or turned out of view
                # is still there.
                keep = (self.ages_s < cfg.memory_s) & (np.linalg.norm(self.offsets_R, axis=1) < cfg.memory_radius)
                cand = np.concatenate([pts, self.offsets_R[keep]])
                cand_age = np.concatenate([np.zeros(len(pts)), self.ages_s[keep]])
                if len(cand):
                    dist = np.einsum("ij,ij->i", cand, cand)
                    k = min(cfg.n_nearest, len(cand))
                    idx = np.argpartition(dist, k - 1)[:k] if len(cand) > k else np.arange(len(cand))
                    chosen.append(cand[idx])
                    ages.append(cand_age[idx])
            self.offsets_R = np.concatenate(chosen)
            self.ages_s = np.concatenate(ages)
        K = cfg.n_rows
        points = np.tile(np.array([0.0, 0.0, -1.0e3]), (K, 1))
        is_real = np.zeros(K, dtype=bool)
        m = min(K - cfg.n_unseen, len(self.offsets_R))
        points[:m] = self.offsets_R[:m]
        is_real[:m] = True
        if cfg.n_unseen:  # left, right, back of the current heading, at body height
            R = quat_to_rotmat(q)
            fwd = np.array([R[0, 0], R[1, 0], 0.0])
            nf = np.linalg.norm(fwd)
            fwd = fwd / nf if nf > 1e-6 else np.array([1.0, 0.0, 0.0])
            left = np.array([-fwd[1], fwd[0], 0.0])
            D = cfg.unseen_distance
            points[K - 3 :] = [D * left, -D * left, -D * fwd]
            is_real[K - 3 :] = True
        alt = obs.get("altitude")
        alt = float(np.asarray(alt, dtype=float).reshape(-1)[0]) if alt is not None else None
        return x0, points, is_real, (alt if alt is not None and np.isfinite(alt) else None)


def _published_of(policy, env, published):
    if published is not None:
        return published
    if env is not None:
        return env.unwrapped.published
    from policies.base import unwrap_attr

    pub = unwrap_attr(policy, "published")
    if pub is None:
        raise ValueError("SafePolicy needs env= (or published=) when the policy has no .published")
    return pub


class _FilterStats:
    def __init__(self):
        self.d = {
            "steps": 0,
            "interventions": 0,
            "intervention_rate": 0.0,
            "action_change_sum": 0.0,
            "mean_action_change": 0.0,
            "max_action_change": 0.0,
            "infeasible": 0,
            "solver_failed": 0,
            "brakes": 0,
            "qp_solves": 0,
            "solve_ms_sum": 0.0,
        }

    def add(self, r: FilterResult, change_tol: float) -> None:
        d = self.d
        d["steps"] += 1
        d["interventions"] += int(r.change > change_tol or r.status in ("infeasible", "solver_failed"))
        d["action_change_sum"] += r.change
        d["max_action_change"] = max(d["max_action_change"], r.change)
        if r.status in ("infeasible", "solver_failed"):
            d[r.status] += 1
            d["brakes"] += 1
        if r.solve_ms > 0:
            d["qp_solves"] += 1
            d["solve_ms_sum"] += r.solve_ms
        d["intervention_rate"] = d["interventions"] / d["steps"]
        d["mean_action_change"] = d["action_change_sum"] / d["steps"]


class SafePolicy(PolicyBase):
    """Any policy wearing the safety filter: ``act`` filters the wrapped policy's action.

    :param policy: the wrapped policy (anything with ``act``).
    :param env: the environment (its published parameters); optional when the policy
        has ``.published``.
    :param config: filter settings.
    :param published: published parameters instead of ``env``.

    ``filter_stats``: ``steps``, ``interventions``, ``intervention_rate``,
    ``mean_action_change`` (mean ``|a_filtered - a_proposed|_2``), ``max_action_change``,
    ``infeasible``, ``solver_failed``, ``brakes``, ``qp_solves``, ``solve_ms_sum``.
    ``last_change``, ``last_status`` and ``last_proposal`` describe the latest step.
    """

    def __init__(self, policy, env=None, config: SafetyFilterConfig | None = None, published=None):
        self.policy = as_policy(policy)
        pub = _published_of(policy, env, published)
        self.published = pub
        self.config = config or SafetyFilterConfig()
        self.filter = SafetyFilter(pub.vehicle, pub.action_type, self.config, 1.0 / pub.ctrl_freq)
        self.estimate = OnboardEstimate(pub.camera, 1.0 / pub.ctrl_freq, self.config)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self.estimate.reset()
        self._stats = _FilterStats()
        self.last_change = 0.0
        self.last_status = "none"
        self.last_proposal = None

    @property
    def filter_stats(self) -> dict[str, Any]:
        return dict(self._stats.d)

    @property
    def mode(self):
        return getattr(self.policy, "mode", None)

    @property
    def stats(self):
        return getattr(self.policy, "stats", None)

    def filter_action(self, observation: dict, proposal) -> np.ndarray:
        """Filter ``proposal`` for ``observation`` (updates the estimate and the stats)."""
        x0, points, is_real, altitude = self.estimate.update(observation)
        r = self.filter.filter(proposal, x0, points, is_real, altitude)
        self._stats.add(r, self.config.change_tol)
        self.last_change = r.change
        self.last_status = r.status
        self.last_result = r
        return r.action

    def act(self, observation: dict) -> np.ndarray:
        proposal = np.asarray(self.policy.act(observation), dtype=float)
        self.last_proposal = proposal
        return self.filter_action(observation, proposal)


class SafetyFilterWrapper(gym.ActionWrapper):
    """The safety filter as a Gymnasium action wrapper around a ``Hunt*-v0`` env (Dict
    observation; put :class:`hunt_env.FlattenHuntObservation` outside it).

    ``info["safety_filter"]`` carries ``status``, ``change`` and the proposed action;
    ``filter_stats`` the episode's counters (as :class:`SafePolicy`).
    """

    def __init__(self, env: gym.Env, config: SafetyFilterConfig | None = None):
        super().__init__(env)
        pub = env.unwrapped.published
        self.config = config or SafetyFilterConfig()
        self.safety_filter = SafetyFilter(pub.vehicle, pub.action_type, self.config, 1.0 / pub.ctrl_freq)
        self.estimate = OnboardEstimate(pub.camera, 1.0 / pub.ctrl_freq, self.config)
        self._obs = None
        self._stats = _FilterStats()
        self.last_result: FilterResult | None = None

    @property
    def filter_stats(self) -> dict[str, Any]:
        return dict(self._stats.d)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.estimate.reset()
        self._stats = _FilterStats()
        self._obs = obs
        return obs, info

    def action(self, action):
        if self._obs is None:
            raise RuntimeError("SafetyFilterWrapper: call reset() before step()")
        x0, points, is_real, altitude = self.estimate.update(self._obs)
        r = self.safety_filter.filter(action, x0, points, is_real, altitude)
        self._stats.add(r, self.config.change_tol)
        self.last_result = r
        return r.action

    def step(self, action):
        proposal = np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        r = self.last_result
        info = dict(info)
        info["safety_filter"] = {"status": r.status, "change": r.change, "proposal": proposal}
        return obs, reward, terminated, truncated, info


# --------------------------------------------------------------------------- benchmark
def benchmark_filter(
    action_type: str = "ctbr", n: int = 500, seed: int = 0, config: SafetyFilterConfig | None = None
) -> dict:
    """Median and p95 of the filter on random states near obstacles (every call solves a QP).

    :return: ``{"filter_median_ms" (OSQP update + solve), "filter_p95_ms",
        "filter_step_median_ms" (rows + QP, the whole :meth:`SafetyFilter.filter`),
        "statuses": {status: count}}``.
    """
    rng = np.random.default_rng(seed)
    flt = SafetyFilter(VehicleParams(), action_type, config)
    K = flt.n_points
    qp_ms, step_ms, statuses = [], [], {}
    for _ in range(n):
        x0 = np.zeros(NX)
        x0[V_RB] = [rng.uniform(1.5, 3.0), rng.normal(0, 0.3), rng.normal(0, 0.2)]
        x0[Q_RB] = [1.0, 0.0, 0.0, 0.0]
        # Points where braking after the proposal is marginal, so most calls solve a QP.
        centre = np.array([x0[3] * rng.uniform(1.05, 1.3), rng.normal(0, 0.3), 0.0])
        points = centre + rng.normal(0.0, 0.1, (K, 3))
        proposal = np.array([-0.5, 0.0, 0.3, 0.0]) if action_type == "ctbr" else np.array([-0.55, -0.45, -0.45, -0.55])
        proposal = proposal + rng.normal(0, 0.03, 4)
        t0 = time.perf_counter()
        r = flt.filter(proposal, x0, points, np.ones(K, bool))
        step_ms.append(1e3 * (time.perf_counter() - t0))
        statuses[r.status] = statuses.get(r.status, 0) + 1
        if r.solve_ms > 0:
            qp_ms.append(r.solve_ms)
    return {
        "filter_median_ms": float(np.median(qp_ms)) if qp_ms else float("nan"),
        "filter_p95_ms": float(np.percentile(qp_ms, 95)) if qp_ms else float("nan"),
        "filter_step_median_ms": float(np.median(step_ms)),
        "statuses": statuses,
    }

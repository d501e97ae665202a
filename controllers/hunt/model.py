"""Nominal quadrotor model of the HUNT NMPC, written once as pure CasADi functions.

The NMPC (:mod:`controllers.hunt.nmpc`), the tests and the OSQP CBF safety filter all use
the functions built here, so there is one model in the tree.  Everything is derived from
the published :class:`hunt_env.vehicle.VehicleParams` only.

State and input (paper, Motion Planning and Control, "the state estimate provided by the
UKF without the biases and with angular velocity included"; "individual motor thrusts"):

=========  =====  ==========================================================  ========
slice      size   meaning (frame)                                              unit
=========  =====  ==========================================================  ========
``0:3``    3      ``p_RB`` position of B in the relative frame R               m
``3:6``    3      ``v_RB`` velocity of B in R, expressed in R                  m/s
``6:10``   4      ``q_RB`` attitude, scalar first ``[w, x, y, z]``             -
``10:13``  3      ``omega_B`` body rate of B, expressed in B                   rad/s
=========  =====  ==========================================================  ========

Input ``u = f`` (4,): motor thrusts [N] in ``[0, max_motor_thrust]`` in the motor order
of :mod:`hunt_env.vehicle` (front-left, rear-left, rear-right, front-right).

Dynamics (the nominal model ``f(.)`` of the paper), with ``[F, tau_B] = A_alloc f``::

    p_RB'    = v_RB
    v_RB'    = R(q) [0, 0, F/m] - g e_z - R(q) diag(d)/m R(q)^T v_RB
    q_RB'    = 0.5 q_RB (x) [0, omega_B]
    omega_B' = J^-1 (tau_B - omega_B x J omega_B)

``d = body_drag`` [N s/m] is the linear body drag.  The first-order motor lag of the
simulator (``motor_time_constant``, 30 ms) is deliberately left out of the nominal model:
it would add four states per stage for a 30 ms effect that the 50 Hz re-planning absorbs.
``R(q)`` uses the unit-quaternion formula; :class:`QuadrotorModel.step` re-normalises the
quaternion after each step, the NMPC after each iterate.

Second-order CBF (paper, Collision Avoidance), for an obstacle point ``o_RO`` in R::

    h      = |p_RB - o_RO|^2 - r_safe^2
    h'     = 2 (p_RB - o_RO) . v_RB
    h''    = 2 v_RB . v_RB + 2 (p_RB - o_RO) . a_RB(x, u)
    psi    = h'' + 2 lambda h' + lambda^2 h   >= 0

``a_RB`` is the translational acceleration of the dynamics above.  It is affine in the
motor thrusts, so ``psi(x, u) = c(x) + G(x) u`` exactly; :func:`cbf_affine` returns
``c`` and ``G`` for a safety filter's QP row ``G u >= -c``.

CasADi functions (names are what ``Function.name()`` returns, signatures ``in -> out``):

* ``quadrotor_dynamics``: ``(x[13], u[4]) -> xdot[13]``
* ``quadrotor_acceleration``: ``(x[13], u[4]) -> a_RB[3]``
* ``quadrotor_rk4``: ``(x[13], u[4]) -> x_next[13]`` (fixed ``dt``) or
  ``(x[13], u[4], dt[1]) -> x_next[13]`` (``dt=None``)
* ``quadrotor_rk4_sens``: ``(x[13], u[4], dt[1]) -> (x_next[13], A[13x13], B[13x4])``,
  the RK4 step and its exact Jacobians (variational RK4, cheaper than generic AD)
* ``cbf_terms``: ``(x[13], u[4], o_RO[3], r_safe[1], lam[1]) -> (h, h_dot, h_ddot, psi)``
* ``cbf_affine``: ``(x[13], o_RO[3], r_safe[1], lam[1]) -> (c[1], G[1x4])``
* ``cbf_linearization``: ``(x[13], u[4], O_RO[3xK], r_safe[1], lam[1]) ->
  (psi[K], dpsi_dx[Kx13], dpsi_du[Kx4])`` for K points at once, in closed form with the
  acceleration Jacobian shared by all points (checked against AD of ``cbf_terms``)

:class:`QuadrotorModel` wraps them for numpy callers (vectorised over K obstacle points).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from hunt_env.validation import check_positive
from hunt_env.vehicle import VehicleParams, allocation_matrix

__all__ = [
    "NX",
    "NU",
    "P_RB",
    "V_RB",
    "Q_RB",
    "OMEGA_B",
    "quadrotor_dynamics",
    "quadrotor_acceleration",
    "discrete_dynamics",
    "discrete_dynamics_sensitivities",
    "cbf_terms",
    "cbf_linearization",
    "cbf_affine",
    "hover_state",
    "QuadrotorModel",
]

NX = 13
NU = 4
P_RB = slice(0, 3)
V_RB = slice(3, 6)
Q_RB = slice(6, 10)
OMEGA_B = slice(10, 13)


def _quat_to_rotmat(q: ca.SX) -> ca.SX:
    """``R_RB`` of a unit quaternion ``q_RB`` (same formula as ``hunt_env.frames``)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def _quat_times_pure(q: ca.SX, w_B: ca.SX) -> ca.SX:
    """Hamilton product ``q (x) [0, w_B]`` (scalar first)."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    wx, wy, wz = w_B[0], w_B[1], w_B[2]
    return ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx,
    )


def _acceleration_expr(params: VehicleParams, x: ca.SX, u: ca.SX) -> ca.SX:
    """``a_RB = v_RB'`` [m/s^2] as an SX expression of ``x`` and ``u``."""
    v = x[V_RB]
    R = _quat_to_rotmat(x[Q_RB])
    thrust = ca.sum1(u)  # F = sum f_i, first row of the allocation matrix
    drag = ca.DM(np.asarray(params.body_drag)) / params.mass
    v_B = R.T @ v
    return R[:, 2] * (thrust / params.mass) - ca.DM([0.0, 0.0, params.gravity]) - R @ (drag * v_B)


def _dynamics_expr(params: VehicleParams, x: ca.SX, u: ca.SX) -> ca.SX:
    alloc = ca.DM(allocation_matrix(params))
    tau_B = alloc[1:4, :] @ u
    J = np.asarray(params.inertia, dtype=float)
    w = x[OMEGA_B]
    Jw = ca.DM(J) * w
    omega_dot = (tau_B - ca.cross(w, Jw)) / ca.DM(J)
    return ca.vertcat(
        x[V_RB],
        _acceleration_expr(params, x, u),
        0.5 * _quat_times_pure(x[Q_RB], w),
        omega_dot,
    )


def quadrotor_dynamics(params: VehicleParams) -> ca.Function:
    """Continuous nominal dynamics ``xdot = f(x, u)`` (module docstring).

    :param params: published vehicle parameters.
    :return: ``quadrotor_dynamics(x[13], u[4]) -> xdot[13]`` (SX, units of the state
        table per second; ``u`` in N).
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("quadrotor_dynamics", [x, u], [_dynamics_expr(params, x, u)], ["x", "u"], ["xdot"])


def quadrotor_acceleration(params: VehicleParams) -> ca.Function:
    """Translational acceleration ``a_RB(x, u)`` [m/s^2] in R, gravity and drag included.

    :return: ``quadrotor_acceleration(x[13], u[4]) -> a_RB[3]``.
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("quadrotor_acceleration", [x, u], [_acceleration_expr(params, x, u)], ["x", "u"], ["a_RB"])


def discrete_dynamics(params: VehicleParams, dt: float | None, substeps: int = 1) -> ca.Function:
    """Explicit RK4 discretisation of :func:`quadrotor_dynamics` with a zero-order-hold input.

    :param params: published vehicle parameters.
    :param dt: step length [s]; ``None`` makes ``dt`` a third (symbolic) input so one
        function serves a non-uniform time grid.
    :param substeps: RK4 sub-steps per ``dt`` (>= 1).
    :return: ``quadrotor_rk4(x, u) -> x_next`` or ``quadrotor_rk4(x, u, dt) -> x_next``.
        The quaternion is *not* re-normalised (keeps the function smooth for the NMPC).
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"discrete_dynamics: substeps must be an integer >= 1, got {substeps!r}")
    if dt is not None:
        check_positive("discrete_dynamics: dt", dt, unit="[s]", finite=True)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    h_sym = ca.SX.sym("dt") if dt is None else None
    h = (h_sym if dt is None else ca.SX(dt)) / int(substeps)
    xk = x
    for _ in range(int(substeps)):
        k1 = _dynamics_expr(params, xk, u)
        k2 = _dynamics_expr(params, xk + 0.5 * h * k1, u)
        k3 = _dynamics_expr(params, xk + 0.5 * h * k2, u)
        k4 = _dynamics_expr(params, xk + h * k3, u)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    if dt is None:
        return ca.Function("quadrotor_rk4", [x, u, h_sym], [xk], ["x", "u", "dt"], ["x_next"])
    return ca.Function("quadrotor_rk4", [x, u], [xk], ["x", "u"], ["x_next"])


def discrete_dynamics_sensitivities(params: VehicleParams, substeps: int = 1) -> ca.Function:
    """One RK4 interval (``substeps`` steps) and its exact Jacobians.

    The sensitivities ``S = d x / d [x_0, u]`` are propagated through the same RK4 stages
    (``dk_i = J_f(x_i) S_i + [0, J_u]``), which is the chain rule of the discrete map, so
    ``A`` and ``B`` equal ``jacobian`` of :func:`discrete_dynamics` to rounding, at about
    two thirds of the instructions of generic AD (the continuous Jacobian has 54 + 24
    structural non-zeros).

    :return: ``quadrotor_rk4_sens(x[13], u[4], dt) -> (x_next[13], A[13x13], B[13x4])``,
        ``dt`` [s] the whole interval.
    """
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"discrete_dynamics_sensitivities: substeps must be an integer >= 1, got {substeps!r}")
    xs = ca.SX.sym("x", NX)
    us = ca.SX.sym("u", NU)
    f_expr = _dynamics_expr(params, xs, us)
    f_jac = ca.Function("f_jac", [xs, us], [f_expr, ca.jacobian(f_expr, xs), ca.jacobian(f_expr, us)])
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    dt = ca.SX.sym("dt")
    h = dt / int(substeps)
    zeros_x = ca.SX.zeros(NX, NX)

    def stage(xi, Si):
        fi, Jx, Ju = f_jac(xi, u)
        return fi, Jx @ Si + ca.horzcat(zeros_x, Ju)

    xk = x
    S = ca.horzcat(ca.SX.eye(NX), ca.SX.zeros(NX, NU))
    for _ in range(int(substeps)):
        k1, K1 = stage(xk, S)
        k2, K2 = stage(xk + 0.5 * h * k1, S + 0.5 * h * K1)
        k3, K3 = stage(xk + 0.5 * h * k2, S + 0.5 * h * K2)
        k4, K4 = stage(xk + h * k3, S + h * K3)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        S = S + (h / 6.0) * (K1 + 2 * K2 + 2 * K3 + K4)
    return ca.Function(
        "quadrotor_rk4_sens",
        [x, u, dt],
        [xk, ca.densify(S[:, :NX]), ca.densify(S[:, NX:])],
        ["x", "u", "dt"],
        ["x_next", "A", "B"],
    )


def _cbf_exprs(params: VehicleParams, x, u, o, r_safe, lam):
    d = x[P_RB] - o
    v = x[V_RB]
    a = _acceleration_expr(params, x, u)
    h = ca.dot(d, d) - r_safe**2
    h_dot = 2 * ca.dot(d, v)
    h_ddot = 2 * ca.dot(v, v) + 2 * ca.dot(d, a)
    psi = h_ddot + 2 * lam * h_dot + lam**2 * h
    return h, h_dot, h_ddot, psi


def cbf_terms(params: VehicleParams) -> ca.Function:
    """Second-order CBF terms of one obstacle point (paper, Collision Avoidance).

    :return: ``cbf_terms(x[13], u[4], o_RO[3], r_safe, lam) -> (h, h_dot, h_ddot, psi)``
        with ``h`` [m^2], ``h_dot`` [m^2/s], ``h_ddot`` [m^2/s^2] and the CBF condition
        ``psi = h_ddot + 2 lam h_dot + lam^2 h`` [m^2/s^2] (safe when ``psi >= 0``);
        ``o_RO`` [m] in R, ``r_safe`` [m], ``lam`` the barrier rate [1/s].
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    o = ca.SX.sym("o_RO", 3)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    return ca.Function(
        "cbf_terms",
        [x, u, o, r, lam],
        list(_cbf_exprs(params, x, u, o, r, lam)),
        ["x", "u", "o_RO", "r_safe", "lam"],
        ["h", "h_dot", "h_ddot", "psi"],
    )


def cbf_affine(params: VehicleParams) -> ca.Function:
    """The CBF condition as an exact affine function of the motor thrusts.

    ``psi(x, u) = c(x) + G(x) u`` because ``a_RB`` is affine in ``u``.  A safety filter
    imposes ``G u >= -c`` per obstacle point.

    :return: ``cbf_affine(x[13], o_RO[3], r_safe, lam) -> (c [m^2/s^2], G[1x4] [m^2/s^2/N])``.
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    o = ca.SX.sym("o_RO", 3)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    psi = _cbf_exprs(params, x, u, o, r, lam)[3]
    G = ca.jacobian(psi, u)
    c = ca.substitute(psi, u, ca.SX.zeros(NU))
    G = ca.substitute(G, u, ca.SX.zeros(NU))  # already independent of u; makes it explicit
    return ca.Function("cbf_affine", [x, o, r, lam], [c, G], ["x", "o_RO", "r_safe", "lam"], ["c", "G"])


def cbf_linearization(params: VehicleParams, n_points: int) -> ca.Function:
    """CBF conditions of K points and their exact Jacobians, in closed form.

    With ``d_k = p_RB - o_k`` and ``a = a_RB(x, u)``::

        psi_k      = 2 v.v + 2 d_k.a + 4 lam d_k.v + lam^2 (d_k.d_k - r_safe^2)
        dpsi_k/dx  = 2 d_k^T da/dx + [2 a + 4 lam v + 2 lam^2 d_k, 4 v + 4 lam d_k, 0, 0]
        dpsi_k/du  = 2 d_k^T da/du

    ``da/dx`` and ``da/du`` are computed once for all K points.

    :param n_points: K, the number of obstacle columns.
    :return: ``cbf_linearization(x[13], u[4], O_RO[3xK], r_safe, lam) ->
        (psi[K], dpsi_dx[Kx13], dpsi_du[Kx4])`` in the units of :func:`cbf_terms`.
    """
    K = int(n_points)
    if K != n_points or K < 1:
        raise ValueError(f"cbf_linearization: n_points must be an integer >= 1, got {n_points!r}")
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    O = ca.SX.sym("O_RO", 3, K)
    r = ca.SX.sym("r_safe")
    lam = ca.SX.sym("lam")
    a = _acceleration_expr(params, x, u)
    Ja_x = ca.jacobian(a, x)
    Ja_u = ca.jacobian(a, u)
    v = x[V_RB]
    D = ca.repmat(x[P_RB], 1, K) - O
    psi = 2 * ca.dot(v, v) + 2 * (D.T @ a) + 4 * lam * (D.T @ v) + lam**2 * (ca.sum1(D * D).T - r**2)
    dpsi_dx_t = 2 * (Ja_x.T @ D) + ca.vertcat(
        ca.repmat(2 * a + 4 * lam * v, 1, K) + 2 * lam**2 * D,
        ca.repmat(4 * v, 1, K) + 4 * lam * D,
        ca.SX.zeros(NX - 6, K),
    )
    dpsi_du_t = 2 * (Ja_u.T @ D)
    return ca.Function(
        "cbf_linearization",
        [x, u, O, r, lam],
        [psi, ca.densify(dpsi_dx_t.T), ca.densify(dpsi_du_t.T)],
        ["x", "u", "O_RO", "r_safe", "lam"],
        ["psi", "dpsi_dx", "dpsi_du"],
    )


def hover_state(p_RB=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """Level, motionless state (13,) at ``p_RB`` [m] with heading ``yaw`` [rad]."""
    x = np.zeros(NX)
    x[P_RB] = p_RB
    x[Q_RB] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    return x


class QuadrotorModel:
    """Numpy front end of the CasADi model functions (same functions, no second model).

    :param params: published vehicle parameters.

    Example::

        model = QuadrotorModel(VehicleParams())
        xdot = model.xdot(hover_state(), model.hover_input)      # zeros
        c, G = model.cbf_affine(x, obstacles_RO, r_safe=0.6, lam=3.0)  # psi = c + G @ u
    """

    def __init__(self, params: VehicleParams | None = None):
        self.params = params if params is not None else VehicleParams()
        self.f_continuous = quadrotor_dynamics(self.params)
        self.f_acceleration = quadrotor_acceleration(self.params)
        self.f_rk4 = discrete_dynamics(self.params, None, 1)
        self.f_cbf_terms = cbf_terms(self.params)
        self.f_cbf_affine = cbf_affine(self.params)
        # Vectorised over K obstacle columns, built once per width on first use.
        self._cbf_terms_map: dict[int, ca.Function] = {}
        self._cbf_affine_map: dict[int, ca.Function] = {}

    @property
    def hover_input(self) -> np.ndarray:
        """Per-motor hover thrust (4,) [N]."""
        return np.full(NU, self.params.hover_thrust)

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u_min, u_max)`` motor thrust bounds (4,) [N]."""
        return np.zeros(NU), np.full(NU, self.params.max_motor_thrust)

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)`` (13,) of a state (13,) and motor thrusts (4,) [N]."""
        return np.asarray(self.f_continuous(x, u)).ravel()

    def acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``a_RB(x, u)`` (3,) [m/s^2]."""
        return np.asarray(self.f_acceleration(x, u)).ravel()

    def step(self, x: np.ndarray, u: np.ndarray, dt: float, substeps: int = 1) -> np.ndarray:
        """Integrate ``dt`` [s] with RK4 (``substeps`` steps), thrusts held; unit ``q``."""
        h = dt / substeps
        for _ in range(substeps):
            x = np.asarray(self.f_rk4(x, u, h)).ravel()
            x[Q_RB] /= np.linalg.norm(x[Q_RB])
        return x

    def _mapped(self, cache: dict, fn: ca.Function, k: int) -> ca.Function:
        if k not in cache:
            # x, u (where present), r_safe, lam are shared; obstacle columns vary.
            reduce_in = [fn.name_in(i) != "o_RO" for i in range(fn.n_in())]
            cache[k] = fn.map(k, reduce_in, [False] * fn.n_out(), {})
        return cache[k]

    def cbf(
        self, x: np.ndarray, u: np.ndarray, obstacles_RO: np.ndarray, r_safe: float, lam: float
    ) -> dict[str, np.ndarray]:
        """CBF terms for K obstacle points (K, 3) [m]: dict of ``h, h_dot, h_ddot, psi`` (K,)."""
        o = np.atleast_2d(np.asarray(obstacles_RO, dtype=float))
        fn = self._mapped(self._cbf_terms_map, self.f_cbf_terms, o.shape[0])
        out = fn(x, u, o.T, r_safe, lam)
        return {name: np.asarray(val).ravel() for name, val in zip(("h", "h_dot", "h_ddot", "psi"), out)}

    def cbf_affine(
        self, x: np.ndarray, obstacles_RO: np.ndarray, r_safe: float, lam: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(c (K,), G (K, 4))`` with ``psi_k(x, u) = c_k + G_k @ u`` for K points (K, 3)."""
        o = np.atleast_2d(np.asarray(obstacles_RO, dtype=float))
        fn = self._mapped(self._cbf_affine_map, self.f_cbf_affine, o.shape[0])
        c, G = fn(x, o.T, r_safe, lam)
        return np.asarray(c).ravel(), np.asarray(G).reshape(NU, -1, order="F").T.copy()

"""The filter's QP: the action nearest the proposal that the barrier rows admit.

Given a proposed action ``u_l`` (normalised, ``[-1, 1]^4``), the onboard estimate and the
obstacle points, solve::

    min_u  sum_i w_i (u_i - u_l,i)^2
    s.t.   G_k u >= b_k          the rows of policies.safety_filter.model (points, unseen
                                 space, ground, tilt, rate, speed, field of view)
           -1 <= u <= 1          (actuator bounds of the normalised action)

with OSQP, set up once (fixed sparsity: dense barrier rows plus the identity) and only
re-parameterised (``q``, ``A`` values, ``l``) and warm-started each step.  ``w = 1``
except 10 on the ``ctbr`` collective (a unit of it is 2 g of thrust: unweighted, the QP
buys safety by climbing or diving).  A step larger than 0.1 is re-linearised at the
solution and solved again until the rows linearised at the solution hold (two SQP
iterations at most at a 20 ms period, proportionally more for a longer hold:
:func:`policies.safety_filter.config.sqp_linearisations`; there a solution whose own
rows miss by more than ``sqp_tol`` gives the brake, ``infeasible``).  The rows ``G_k``, ``b_k``
come from :func:`policies.safety_filter.model.lookahead_function` (or, for
``formulation="instant"``, the paper's condition at the instant), compiled to C once
(``codegen``, cached) or on CasADi's virtual machine.

Where OSQP stops short (its iteration limit, an inaccurate solve, a residual worse than
``residual_tol``: the near-infeasible problems), DAQP, an exact dual active-set solver,
solves the same small dense problem, or proves it infeasible.  Infeasible problems (a
violated row no input reaches, OSQP's or DAQP's infeasibility certificate) return the
brake (:func:`policies.safety_filter.model.brake_function`) as ``infeasible``: no action
satisfies the linearised rows, and the brake is what the rows assumed after any action
(where obstacle points lie inside ``r_safe`` it backs away from them at
``recovery_speed``: :meth:`SafetyFilter.recovery_velocity`).
``solver_failed`` (the brake too) is left for DAQP failing as well.
"""

from __future__ import annotations

import math
import time

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from controllers.hunt.codegen import load_function
from controllers.hunt.model import NU, NX, Q_RB, V_RB, QuadrotorModel
from hunt_env import actions
from hunt_env.frames import quat_to_rotmat
from hunt_env.realism import NO_DISTURBANCE, DisturbanceBounds
from hunt_env.validation import check_at_least
from hunt_env.vehicle import VehicleParams
from hunt_env.velocity_control import NUMPY_OPS, heading_of
from policies.safety_filter.config import DEFAULT_WEIGHTS, FilterResult, SafetyFilterConfig, sqp_linearisations
from policies.safety_filter.model import N_EXTRA_ROWS, N_FOV_ROWS, brake_function, lookahead_function, packed_function
from policies.safety_filter.robust import position_margins

__all__ = ["SafetyFilter", "PRIMAL_INFEASIBLE", "FILTERED_ACTION_TYPES"]

#: The action types the filter's model covers.
FILTERED_ACTION_TYPES = ("thrusts", "ctbr", "velocity")

#: OSQP's statuses that prove the rows have no common solution (then the filter brakes).
PRIMAL_INFEASIBLE = (
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
)
#: DAQP's exit flags (optimal, soft-optimal; primal infeasible) and its "no bound".
_DAQP_OPTIMAL = (1, 2)
_DAQP_INFEASIBLE = -1
_DAQP_INF = 1e30
#: OSQP's infeasibility tolerances (absolute, for both certificates).
_EPS_INFEASIBLE = 1e-5
#: The ground row's height above the ground when there is no altitude: far above, inactive [m].
_NO_GROUND_HEIGHT = 1e3
#: The cone's half angle when the field of view is off (any value: its rows are inactive) [rad].
_NO_FOV_HALF_ANGLE = 0.5
#: Tilt, rate and speed limits when their rows are off (any value: the rows are inactive).
_NO_TILT_LIMIT = math.pi / 2
_NO_RATE_LIMIT = 1.0


class SafetyFilter:
    """The QP of the module docstring, built once and re-parameterised each call.

    :param vehicle: published vehicle parameters.
    :param action_type: ``thrusts``, ``ctbr`` or ``velocity`` (through the published velocity controller).
    :param config: settings.
    :param period_s: control period [s] (the action is held this long in the look-ahead).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        action_type: str = "thrusts",
        config: SafetyFilterConfig | None = None,
        period_s: float = 0.02,
        bounds: DisturbanceBounds | None = None,
        inflight_s: float = 0.0,
    ):
        actions.action_type(action_type, what="SafetyFilter: action_type")
        if action_type not in FILTERED_ACTION_TYPES:
            raise ValueError(
                f"SafetyFilter: action_type {action_type!r} is not filtered; the filter's model covers "
                f"{FILTERED_ACTION_TYPES}"
            )
        self.vehicle = vehicle
        self.action_type = action_type
        self.config = cfg = config or SafetyFilterConfig()
        if cfg.formulation == "instant" and action_type != "thrusts":
            raise ValueError(
                f"SafetyFilter: formulation='instant' has no authority over {action_type} commands; use 'lookahead'"
            )
        self.n_points = cfg.n_rows
        # QP rows: the points, the ground, tilt, rate, the field of view.
        self.K = cfg.n_rows + N_EXTRA_ROWS
        self.period_s = float(period_s)
        self.sqp_iterations = sqp_linearisations(cfg.sqp_iterations, self.period_s)
        # A control period of several hold steps: its solutions are checked (filter).
        self._long_hold = self.sqp_iterations > cfg.sqp_iterations
        if action_type == "thrusts" and self._long_hold:
            raise ValueError(
                f"SafetyFilter: thrusts at a {1e3 * self.period_s:.0f} ms control period hold the motor thrusts "
                f"that long with no rate loop, and no brake of that interface holds the attitude through the "
                f"hold (it flips under field realism); filter ctbr or velocity there, or control at 40 Hz or faster"
            )
        if cfg.formulation == "lookahead":
            self._rows = lookahead_function(vehicle, action_type, self.period_s, cfg)
            self._rows_eval = load_function(packed_function(self._rows, n_outputs=3), codegen=cfg.codegen)
            # The end of the action's period, the J check times, then the terminal blocks at T.
            self._n_terminal = int(self._rows.n_terminal)
            times = np.append(self._rows.check_times_s, [self._rows.check_times_s[-1]] * self._n_terminal)
            self._decays = np.exp(-cfg.cbf_rate * times)
            self._block_times = times
            self._no_margins = np.zeros(times.size)
        else:
            self._model = QuadrotorModel(vehicle)
        self.bounds = bounds or NO_DISTURBANCE
        self.inflight_s = check_at_least("SafetyFilter: inflight_s", inflight_s, 0.0)
        self._brake_fn = brake_function(vehicle, action_type, cfg)
        self._thrust_ratio = 1.0
        self._end_margin = 0.0  # the look-ahead's margin at its end, this step [m]
        self._hover_thrusts = np.full(NU, vehicle.hover_thrust)
        self._weights = np.asarray(
            cfg.weights if cfg.weights is not None else DEFAULT_WEIGHTS[action_type], dtype=float
        )
        # Which of the extra rows are live: the ground (when there is an altitude), then
        # tilt, rate, speed and the field of view (fixed by the configuration).
        lookahead = cfg.formulation == "lookahead"
        fixed = [lookahead and limit is not None for limit in (cfg.tilt_max, cfg.rate_max, cfg.speed_max)]
        fixed += [lookahead and cfg.fov_half_angle is not None] * N_FOV_ROWS
        self._extra_real = {g: np.array([g, *fixed], dtype=bool) for g in (False, True)}
        self._setup_qp()
        self.last_rows: tuple[np.ndarray, np.ndarray] | None = None

    def _setup_qp(self) -> None:
        """OSQP with the fixed sparsity: K dense rows over the 4 inputs, then the identity (bounds)."""
        cfg, K = self.config, self.K
        rows = np.concatenate([np.tile(np.arange(K), NU), K + np.arange(NU)])
        cols = np.concatenate([np.repeat(np.arange(NU), K), np.arange(NU)])
        self._A = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(K + NU, NU))
        self._A.sort_indices()
        self._Ax = np.ones((NU, K + 1))
        self._l = np.concatenate([np.full(K, -np.inf), -np.ones(NU)])
        self._u = np.concatenate([np.full(K, np.inf), np.ones(NU)])
        self._solver = osqp.OSQP()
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
            eps_prim_inf=_EPS_INFEASIBLE,
            eps_dual_inf=_EPS_INFEASIBLE,
            max_iter=int(cfg.max_iter),
        )

    def margins(self, speed: float) -> np.ndarray:
        """The robust margin [m] of each look-ahead block at the speed ``speed`` [m/s]
        (:func:`policies.safety_filter.robust.position_margins`; zeros without bounds)."""
        if not self.bounds.any:
            return self._no_margins
        return position_margins(
            self.vehicle, self.config, self.bounds, self._block_times, self.period_s, self.inflight_s, speed
        )

    # ------------------------------------------------------------------ rows
    def constraint_rows(
        self,
        x0: np.ndarray,
        proposal: np.ndarray,
        points_R: np.ndarray,
        is_real: np.ndarray,
        altitude: float | None = None,
        motor_thrusts: np.ndarray | None = None,
        speed_limit: float | None = None,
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
        real = np.concatenate([np.asarray(is_real, dtype=bool).reshape(self.n_points), self._extra_real[use_ground]])
        if cfg.formulation == "lookahead":
            G, b = self._lookahead_rows(x0, proposal, O, altitude if use_ground else None, motor_thrusts, speed_limit)
        else:
            G, b = self._instant_rows(x0, O)
        norm = np.sqrt(np.add.reduce(G * G, axis=1))  # np.linalg.norm without its overhead
        live = norm > 1e-9
        scale = np.where(live, norm, 1.0)
        G = np.where(live[:, None], G / scale[:, None], 0.0)
        b = np.where(live, b / scale, b)
        G[~real] = 0.0
        b = np.where(real, b, -np.inf)
        return G, b

    def _lookahead_rows(self, x0, proposal, O, altitude, motor_thrusts, speed_limit):
        """The look-ahead's rows linearised at ``proposal`` (unnormalised)."""
        cfg = self.config
        ground = [float(altitude) if altitude is not None else _NO_GROUND_HEIGHT, float(cfg.ground_clearance or 0.0)]
        R = quat_to_rotmat(np.asarray(x0[Q_RB], dtype=float))
        fwd = np.array([R[0, 0], R[1, 0]])
        nf = math.sqrt(fwd.dot(fwd))
        fwd = fwd / nf if nf > 1e-6 else np.array([1.0, 0.0])
        fov = [fwd[0], fwd[1], math.tan(cfg.fov_half_angle or _NO_FOV_HALF_ANGLE), cfg.fov_speed]
        limits = [
            math.cos(cfg.tilt_max or _NO_TILT_LIMIT),
            cfg.rate_max or _NO_RATE_LIMIT,
            cfg.terminal_rate,
            min(cfg.speed_max or math.inf, speed_limit or math.inf) if cfg.speed_max else _NO_RATE_LIMIT,
        ]
        f0 = self._hover_thrusts if motor_thrusts is None else np.asarray(motor_thrusts, dtype=float)
        n_blocks = self._decays.size  # the period's end, J check times, the terminal blocks
        n = n_blocks * self.K
        fn = self._rows_eval
        # The packed input, x0, f0, the proposal, the points, then the scalars, in place.
        inp, m = fn.inp, NX + 2 * NU + O.size
        inp[:NX] = x0
        inp[NX : NX + NU] = f0
        inp[NX + NU : NX + 2 * NU] = proposal
        inp[NX + 2 * NU : m] = O.reshape(-1)
        inp[m : m + 12] = [cfg.r_safe, cfg.cbf_rate, *ground, *limits, *fov]
        margins = self.margins(float(np.sqrt(x0[V_RB] @ x0[V_RB])))
        self._end_margin = float(margins[-1])
        inp[m + 12 : -1] = margins
        inp[-1] = self._thrust_ratio
        out = fn()
        psi_t = out[:n].reshape(n_blocks, self.K)
        G_all = out[n : 5 * n].reshape(NU, n).T.reshape(n_blocks, self.K, NU)  # column-major Jacobian
        psi_0 = out[5 * n :]
        # row(t_j) >= min(0, exp(-lam t_j) row(0)), each block against its own value now
        # (zero-order or terminal, with its margin); per row the time with least
        # slack (in action-space distance) at the linearisation point becomes its row.
        now = np.asarray(psi_0, dtype=float).reshape(n_blocks, self.K)  # each block's value now, its margin in it
        bound = np.minimum(self._decays[:, None] * now, 0.0)
        slack = psi_t - bound
        dist = slack / np.maximum(np.sqrt(np.add.reduce(G_all * G_all, axis=2)), 1e-12)
        j = np.argmin(dist, axis=0)
        idx = np.arange(self.K)
        G = G_all[j, idx]
        return G, G @ proposal - slack[j, idx]

    def _instant_rows(self, x0, O):
        """The paper's condition at the instant, ``psi = c + Gf f(u)`` (no ground row)."""
        c, Gf = self._model.cbf_affine(x0, O, self.config.r_safe, self.config.cbf_rate)
        # The thrust map is affine, f(u) = f(0) + df_du u:  G u >= b.
        thrusts = actions.ACTIONS["thrusts"]
        f_0 = thrusts.to_command(self.vehicle, np.zeros(NU))
        df_du = thrusts.to_command(self.vehicle, np.ones(NU)) - f_0
        G = np.vstack([Gf * df_du, np.zeros((N_EXTRA_ROWS, NU))])
        b = np.append(-(c + Gf @ f_0), [-np.inf] * N_EXTRA_ROWS)
        return G, b

    # ------------------------------------------------------------------ filter
    def filter(
        self,
        proposal: np.ndarray,
        x0: np.ndarray,
        points_R: np.ndarray,
        is_real: np.ndarray,
        altitude: float | None = None,
        motor_thrusts: np.ndarray | None = None,
        speed_limit: float | None = None,
        thrust_ratio: float = 1.0,
    ) -> FilterResult:
        """Filter one proposed action.

        :param proposal: normalised action (4,); clipped to the bounds first.
        :param x0: the estimate ``[p_RB, v_RB, q_RB, omega_B]`` (13,) in R.
        :param points_R: obstacle points (K, 3) [m] in R, e.g. ``select_obstacles_by_ttc``.
        :param is_real: which points are real (K,); padded ones are ignored.
        :param altitude: height of the body above the ground [m] (barometer) for the
            ground row; ``None`` leaves the ground out.
        :param motor_thrusts: the motors' thrusts now [N] (4,), the state of their lag
            (:meth:`OnboardEstimate.applied` integrates the filter's own commands);
            ``None``: hover thrust.
        :param speed_limit: the speed row's bound now [m/s] if below ``speed_max``
            (:meth:`OnboardEstimate.speed_limit`: what the brake stops within the range
            the camera sees); ``None``: ``speed_max``.
        :param thrust_ratio: the motors' thrust per commanded newton over the published
            vehicle's, per unit mass (:attr:`OnboardEstimate.thrust_ratio`; 1: the
            published vehicle): the look-ahead's model and the brake's thrust use it.
        """
        cfg = self.config
        self._thrust_ratio = float(thrust_ratio)
        u_l = np.asarray(proposal, dtype=float).reshape(NU)
        # NaN -> 0, then the bounds (+-inf -> +-1): np.nan_to_num and np.clip without their overhead.
        u_l = np.minimum(np.maximum(np.where(np.isnan(u_l), 0.0, u_l), -1.0), 1.0)
        x0 = np.asarray(x0, dtype=float).reshape(NX)
        G, b = self.constraint_rows(x0, u_l, points_R, is_real, altitude, motor_thrusts, speed_limit)
        self.last_rows = (G, b)
        active = np.isfinite(b)
        residual0 = float(np.min(G[active] @ u_l - b[active])) if active.any() else math.inf
        if residual0 >= 0.0:
            return FilterResult(u_l.astype(np.float32), "pass", 0.0, residual0, 0.0)
        solve_ms = 0.0
        u_lin = u_l
        verified = False  # the rows linearised at u hold
        for iteration in range(self.sqp_iterations):
            dead = active & ~np.any(G != 0.0, axis=1)
            if np.any(b[dead] > 0.0):  # a violated row no input reaches
                return self._brake(u_l, x0, "infeasible", residual0, solve_ms, points_R, is_real, altitude)
            t0 = time.perf_counter()
            u, status = self._qp(u_l, G, b, active & ~dead)
            solve_ms += 1e3 * (time.perf_counter() - t0)
            if u is None:
                return self._brake(u_l, x0, status, residual0, solve_ms, points_R, is_real, altitude)
            residual = float(np.min(G[active] @ u - b[active]))
            if iteration + 1 == self.sqp_iterations or np.linalg.norm(u - u_lin) < cfg.relinearise_change:
                break
            # A large step: re-linearise at the solution (one more SQP iteration) unless
            # the solution already satisfies the rows linearised at itself.
            G2, b2 = self.constraint_rows(x0, u, points_R, is_real, altitude, motor_thrusts, speed_limit)
            if float(np.min(G2[active] @ u - b2[active])) >= 0.0:
                verified = True
                break
            G, b, u_lin = G2, b2, u
            self.last_rows = (G, b)
        if self._long_hold and not verified:
            # A long hold: the solution is admitted only if the rows linearised at it hold
            # (within sqp_tol); the linearisation may cycle, and then the brake is safer.
            G2, b2 = self.constraint_rows(x0, u, points_R, is_real, altitude, motor_thrusts, speed_limit)
            if float(np.min(G2[active] @ u - b2[active])) < -cfg.sqp_tol:
                return self._brake(u_l, x0, "infeasible", residual0, solve_ms, points_R, is_real, altitude)
        change = float(np.linalg.norm(u - u_l))
        return FilterResult(u.astype(np.float32), "filtered", change, residual, solve_ms)

    def _qp(self, u_l: np.ndarray, G: np.ndarray, b: np.ndarray, rows: np.ndarray):
        """``(u, "filtered")``, or ``(None, "infeasible" | "solver_failed")``: OSQP, and
        where it stops short (iteration limit, inaccurate, a residual above
        ``residual_tol``: near-infeasible rows) the exact dual active-set solver DAQP on
        the same problem, which either solves it or proves it infeasible."""
        res = self._solve(u_l, G, b, rows)
        if res.info.status_val in PRIMAL_INFEASIBLE:
            return None, "infeasible"
        if res.info.status_val == osqp.SolverStatus.OSQP_SOLVED and res.x is not None:
            u = np.clip(np.asarray(res.x, dtype=float), -1.0, 1.0)
            if np.all(np.isfinite(u)) and np.min(G[rows] @ u - b[rows], initial=math.inf) >= -self.config.residual_tol:
                return u, "filtered"
        return self._solve_exact(u_l, G, b, rows)

    def _solve_exact(self, u_l: np.ndarray, G: np.ndarray, b: np.ndarray, rows: np.ndarray):
        """The QP by DAQP (dense, exact): the fallback of :meth:`_qp`."""
        A = np.ascontiguousarray(G[rows])
        m = A.shape[0]
        upper = np.concatenate([np.ones(NU), np.full(m, _DAQP_INF)])
        lower = np.concatenate([-np.ones(NU), b[rows] + self.config.margin])
        u, _, flag, _ = daqp.solve(
            np.diag(2.0 * self._weights),
            -2.0 * self._weights * u_l,
            A,
            upper,
            lower,
            np.zeros(NU + m, dtype=np.int32),
        )
        if flag == _DAQP_INFEASIBLE:
            return None, "infeasible"
        u = np.clip(np.asarray(u, dtype=float), -1.0, 1.0)
        ok = flag in _DAQP_OPTIMAL and np.all(np.isfinite(u))
        if ok and np.min(A @ u - b[rows], initial=math.inf) >= -self.config.residual_tol:
            return u, "filtered"
        return None, "solver_failed"

    def _solve(self, u_l: np.ndarray, G: np.ndarray, b: np.ndarray, rows: np.ndarray):
        """One OSQP solve nearest ``u_l`` subject to the ``rows`` of ``G u >= b``."""
        l = self._l.copy()
        l[: self.K] = np.where(rows, b + self.config.margin, -np.inf)
        # Ax in CSC order: per input column, the K CBF rows then its bound row.
        self._Ax[:, : self.K] = G.T
        self._solver.update(q=-2.0 * self._weights * u_l, Ax=self._Ax.reshape(-1), l=l)
        return self._solver.solve(raise_error=False)

    def brake_action(self, x0: np.ndarray, v_target_R: np.ndarray | None = None) -> np.ndarray:
        """The brake (:mod:`policies.safety_filter.model`) at the estimate ``x0``, clipped
        to the bounds; with ``v_target_R`` [m/s] it flies that velocity instead of zero
        (the thrust and rate brakes are velocity feedback: fed ``v - v_target`` they track
        ``v_target``; the velocity type commands it in the heading frame)."""
        x = np.asarray(x0, dtype=float)
        if v_target_R is not None and np.any(v_target_R):
            if self.action_type == "velocity":
                R_HR = heading_of(quat_to_rotmat(x[Q_RB]), NUMPY_OPS)
                velocity = actions.ACTIONS["velocity"]
                a = velocity.from_command(self.vehicle, (R_HR @ v_target_R, 0.0))
                a = a + np.asarray(self._brake_fn(x, self._thrust_ratio)).ravel()  # the brake's vertical offset
                return np.clip(a, -1, 1).astype(np.float32)
            x = x.copy()
            x[V_RB] = x[V_RB] - v_target_R
        a = np.asarray(self._brake_fn(x, self._thrust_ratio)).ravel()
        a = np.where(np.isfinite(a), a, 0.0)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def recovery_velocity(self, points_R: np.ndarray, is_real: np.ndarray) -> np.ndarray:
        """The brake's velocity [m/s] in R where no action is safe: ``recovery_speed``
        horizontally away from the real points inside ``r_safe`` (and, under published bounds, the
        look-ahead's end margin beyond it; each weighted by how far inside it lies), zero where none is
        (or they balance).  Only the horizontal: the
        obstacles are trunks and walls, and the ground keeps its own row."""
        cfg = self.config
        P = np.asarray(points_R, dtype=float).reshape(self.n_points, 3)[np.asarray(is_real, dtype=bool).ravel()]
        d = np.linalg.norm(P, axis=1)
        r = cfg.r_safe + self._end_margin  # inside the robust margin's band too: its rows ask for recovery there
        inside = (d < r) & (d > 1e-6)
        if cfg.recovery_speed <= 0.0 or not inside.any():
            return np.zeros(3)
        push = -(((r - d[inside]) / (r * d[inside]))[:, None] * P[inside]).sum(axis=0)
        push[2] = 0.0
        n = float(np.linalg.norm(push))
        return np.zeros(3) if n < 1e-9 else cfg.recovery_speed * push / n

    def climb_velocity(self, altitude: float | None) -> float:
        """The brake's vertical velocity [m/s] where no action is safe: under published
        bounds, ``recovery_speed`` up while the body is below the ground clearance and the
        look-ahead's end margin (the thrust ratio's residual error leaves the brake's
        velocity loop a steady sink, and a velocity loop alone never climbs back); else 0."""
        cfg = self.config
        if not self.bounds.any or altitude is None or cfg.ground_clearance is None or not np.isfinite(altitude):
            return 0.0
        return cfg.recovery_speed if altitude < cfg.ground_clearance + self._end_margin else 0.0

    def _brake(self, u_l, x0, status, residual, solve_ms, points_R=None, is_real=None, altitude=None) -> FilterResult:
        v_target = None if points_R is None else self.recovery_velocity(points_R, is_real)
        climb = self.climb_velocity(altitude)
        if climb:
            v_target = (np.zeros(3) if v_target is None else v_target) + np.array([0.0, 0.0, climb])
        a = self.brake_action(x0, v_target)
        return FilterResult(a, status, float(np.linalg.norm(a - u_l)), residual, solve_ms)

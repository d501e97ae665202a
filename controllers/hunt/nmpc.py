"""NMPC with second-order CBF constraints: the HUNT expert's single controller.

Problem (paper, Motion Planning and Control, with the CBF of Collision Avoidance),
solved once per control step::

    min   sum_{j=1..N} ||x_j - xbar_j||^2_{Q_j} + sum_{j<N} ||u_j - u_hover||^2_{R_j}
          + sum_{j<N} rho_1,j (s_j + sigma_j) + rho_2,j (s_j^2 + sigma_j^2)
    s.t.  x_0 = x_est,   x_{j+1} = f_j(x_j, u_j)        (RK4 of controllers.hunt.model)
          0 <= u_j <= f_max                             (motor thrusts [N])
          h_k'' + 2 lambda h_k' + lambda^2 h_k >= -s_j  (x_j, u_j; all k < K, j < N)
          lambda^2 h_k(x_{j+1}) >= -sigma_j             (node rows, all k, j < N)
          |omega_B(x_{j+1})| <= omega_max + s_j / c_w   (state bounds on the body rate)
          cos tilt(x_{j+1}) >= cos tilt_max - s_j / c_t (opt-in attitude bound, tilt_limit)
          s_j, sigma_j >= 0

with ``h_k = |p_RB - o_k|^2 - r_safe^2`` (:func:`controllers.hunt.model.cbf_terms`).

Deviations from the paper's equation, and why:

* Input cost ``||u - u_hover||_R`` instead of ``||u||_R``: penalising raw thrust pulls
  every prediction below hover and biases the altitude.
* Attitude cost on ``vec(q_ref^-1 (x) q)`` (roll, pitch, yaw weights) instead of
  ``||q - q_ref||_Q``: the same to first order near the reference, but the same for ``q``
  and ``-q`` and correct for yaw errors near 180 degrees, where ``q - q_ref`` lives in the
  ``w`` component.  It is still linear in ``q`` for a given reference (Gauss-Newton).
  Sign ambiguity is handled twice over: ``x_est``'s quaternion is flipped into the warm
  start's hemisphere (so the QP never sees a jump of 2 in ``q``) and each reference
  quaternion into its stage's.
* Slacks: the CBF rows of stage ``j`` share ``s_j``, the node rows ``sigma_j``, with an
  exact L1 and a small L2 penalty, so the QP is always feasible (a vehicle already inside
  ``r_safe`` still gets an answer; ``max_slack`` says how much was given up) and a violated
  early stage does not relax later ones.  Penalties and weights are scaled by
  ``dt_j / (T / N)`` (the time integral of cost and violation on the non-uniform grid).
  The first stages can hardly be helped (psi at ``j = 0`` depends on ``u_0`` only
  through the collective thrust); unscaled, their irreducible slack at speed dominates
  the cost, and the optimum (IPOPT's as well as the RTI's) becomes a near-flip to shave
  it.
* Node rows ``h(x_j) >= 0``: the CBF condition at the stages alone lets the predicted
  trajectory end inside ``r_safe`` at the unconstrained terminal node and across the
  long late intervals; ``node_constraints=False`` restores the paper's rows only.
* State bounds: only the body rate, ``|omega| <= VehicleParams.max_body_rate`` (6, 6,
  3 rad/s), soft (``c_w = rate_slack_scale``).  They keep emergency manoeuvres inside the
  range where the linearisation holds (without them, aggressive manoeuvres reach body
  rates where the QPs fail).

Parameters.  ``r_safe = 0.6 m`` is the 0.19 m collision radius plus 0.41 m for depth
noise, estimator drift and the unconstrained space between nodes.  ``lambda = 3 1/s``
(the paper's; the expert flies 5, :data:`controllers.hunt.expert.EXPERT_NMPC`): the CBF
condition bounds how fast ``h`` may fall over about ``1 / lambda``; keep ``1 / lambda``
near the last intervals' length (0.38-0.49 s), or plans jump a thin wall of points
between two nodes (the tuning notes: ``NMPC_SOLVERS.md``).

Time grid.  ``N = 10`` intervals over ``T = 2 s``, geometric: the first 50 ms, each next
one 1.29 times longer: ``dt = 50, 64, 83, 107, 137, 177, 227, 293, 377, 485 ms``, RK4
steps of at most 0.1 s inside.  With motor-thrust inputs the uniform 200 ms grid plans
each thrust for 200 ms although it is applied for one control period, and tracks a
speed step with more overshoot; a first interval as short as the control period makes
emergency manoeuvres harsher.  The comparison: ``NMPC_SOLVERS.md``;
``first_interval_s = horizon_s / n_intervals`` gives the uniform grid.

Solution method: real-time-iteration SQP (Gauss-Newton), one QP per call.  The previous
solution, shifted in time by the control period (interpolated on the grid), is the
linearisation point.  One CasADi function (:mod:`controllers.hunt.linearization`: C
generated and compiled with gcc once, cached under :func:`controllers.hunt.codegen.cache_dir`
by a hash of the generated source; the CasADi virtual machine when no compiler works)
returns stage end points, Jacobians and CBF rows; numpy condenses the multiple-shooting
QP onto the inputs and slacks (``4N + 2N = 60`` variables, ``2 N K + 6 N = 260`` rows) and
DAQP (:mod:`controllers.hunt.qp`) solves it, warm-started with the previous active set.
The solver was chosen by measurement against qpOASES, DAQP through CasADi and PIQP
(``NMPC_SOLVERS.md``); the current timings are in ``docs/benchmarks.md``
(``python -m controllers.bench``).

Usage::

    nmpc = NmpcCbf(VehicleParams(), NmpcConfig())
    t = nmpc.node_times_s                        # (N+1,) sample the reference here [s]
    res = nmpc.solve(x_RB, xref, obstacles_RO)   # (13,), (N+1, 13), (<=K, 3)
    if res.status is NmpcStatus.FAILED: ...      # fall back; a bad QP never raises
    motor_thrusts = res.u0                       # (4,) [N]
"""

from __future__ import annotations

import enum
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np

from controllers.hunt.linearization import NmpcLinearization
from controllers.hunt.model import NU, NX, OMEGA_B, P_RB, Q_RB, V_RB
from controllers.hunt.qp import QP_INF, QP_SOLVERS, make_qp_backend
from hunt_env.vehicle import VehicleParams

__all__ = [
    "NmpcConfig",
    "NmpcStatus",
    "NmpcResult",
    "NmpcCbf",
    "geometric_time_grid",
    "attitude_error_map",
]

_FAR_M = 1.0e3  # padding obstacle points sit this far above the vehicle [m]
_MAX_SENSITIVITY = 1.0e6  # |d x_j / d u| beyond this means a diverged linearisation point
_GRID_TOL = 1e-9  # relative slack of "first interval times N fits in the horizon"
_UNIFORM_TOL = 1e-12  # relative: first interval times N this close to the horizon is the uniform grid
_RATE_ROWS = 6  # rate-bound rows per node: upper and lower bound on each body axis

# Residuals per node (12,): position and velocity, attitude error vec(q_ref^-1 (x) q), body rate.
_N_RESIDUALS = 12
_R_PV, _R_ATT, _R_OMEGA = slice(0, 6), slice(6, 9), slice(9, 12)
_PV = slice(P_RB.start, V_RB.stop)  # position and velocity, adjacent in the state


def geometric_time_grid(horizon_s: float, n: int, first_s: float) -> np.ndarray:
    """Interval lengths ``dt_j = first_s r^j`` (n,) [s] summing to ``horizon_s``.

    ``first_s = horizon_s / n`` gives the uniform grid (``r = 1``).
    """
    if first_s * n > horizon_s * (1 + _GRID_TOL):
        raise ValueError(f"first interval {first_s} s times {n} exceeds the horizon {horizon_s} s")
    if abs(first_s * n - horizon_s) < _UNIFORM_TOL * horizon_s:
        return np.full(n, horizon_s / n)
    lo, hi = 1.0, 10.0
    for _ in range(200):  # bisection on the growth ratio
        r = 0.5 * (lo + hi)
        total = first_s * (r**n - 1.0) / (r - 1.0)
        lo, hi = (r, hi) if total < horizon_s else (lo, r)
    dt = first_s * r ** np.arange(n)
    return dt * (horizon_s / dt.sum())


def _triple(name: str, value, *, positive: bool) -> tuple[float, float, float]:
    """``value`` as three finite floats (> 0 or >= 0), or a ValueError naming the field."""
    arr = np.asarray(value, dtype=float).ravel()
    if not np.all(np.isfinite(arr)) or (np.any(arr <= 0) if positive else np.any(arr < 0)):
        bound = "> 0" if positive else ">= 0"
        raise ValueError(f"NmpcConfig.{name} must be finite and {bound}, got {value!r}")
    if arr.size != 3:
        raise ValueError(f"NmpcConfig.{name} needs 3 entries, got {value!r}")
    return tuple(float(a) for a in arr)


# Fields of NmpcConfig that must be finite numbers > 0.
_POSITIVE_FIELDS = (
    "horizon_s",
    "r_safe",
    "cbf_rate",
    "control_period_s",
    "first_interval_s",
    "integration_step_s",
    "r_thrust",
    "slow_solve_s",
    "rate_slack_scale",
    "tilt_slack_scale",
)
_CASADI_PREFIX = "casadi:"  # NmpcConfig.solver "casadi:<plugin>"


@dataclass(frozen=True)
class NmpcConfig:
    """Configuration of :class:`NmpcCbf` (T, N, K from the paper's Experimental Setup;
    the weights and rates were tuned in closed loop, ``NMPC_SOLVERS.md``).

    :param horizon_s: prediction horizon T [s] (paper: 2 s).
    :param n_intervals: shooting intervals N (paper: 10).
    :param n_obstacles: obstacle points K per solve (paper: 10).
    :param r_safe: CBF safety radius [m].  0.6 m = the 0.19 m collision radius of the
        frame plus 0.41 m for depth noise, estimator drift and the gaps between shooting
        nodes where the CBF is not enforced.
    :param cbf_rate: barrier rate lambda [1/s]; larger lets the vehicle approach faster
        (keep ``1 / lambda`` near the late interval lengths, module docstring).
    :param control_period_s: expected time between calls [s] (50 Hz); :meth:`NmpcCbf.solve`
        shifts the warm start by this much unless told otherwise.
    :param first_interval_s: length of the first shooting interval [s]; the others grow
        geometrically to fill the horizon.  ``horizon_s / n_intervals`` = uniform grid.
    :param integration_step_s: longest RK4 step inside an interval [s].
    :param q_position: state weight on ``p_RB`` (x, y, z) [1/m^2].
    :param q_velocity: state weight on ``v_RB`` [s^2/m^2].
    :param q_attitude: weight on the attitude error ``vec(q_ref^-1 (x) q_RB)`` about the
        reference frame's x, y, z (roll, pitch, yaw) [-].
    :param q_rate: state weight on ``omega_B`` [s^2/rad^2].
    :param terminal_factor: extra factor on the last node's state weight.
    :param r_thrust: input weight on each motor's thrust deviation from hover [1/N^2].
    :param slack_l1: linear slack penalty rho_1 [s^2/m^2] (CBF and node slacks).
    :param slack_l2: quadratic slack penalty rho_2 [s^4/m^4].
    :param solver: QP solver: ``"daqp"`` (the default, the fastest here), ``"piqp"``, ``"osqp"``
        (their PyPI packages) or ``"casadi:<plugin>"``.
    :param weight_by_interval: scale ``Q_j``, ``R_j`` by ``dt_j / (T / N)`` (the sum
        approximates the time integral); ``False`` weighs every node alike.
    :param levenberg_marquardt: ``mu`` of ``mu ||delta u||^2`` added to each QP [1/N^2]:
        damps the Gauss-Newton step (0 = pure RTI).
    :param cold_start_iterations: SQP iterations of a solve without warm start (first
        call, after :meth:`NmpcCbf.reset` or a failure); warm solves always take one.
    :param max_qp_iterations: QP iteration limit; hitting it is status FAILED.
    :param slow_solve_s: a solve longer than this [s] returns status SLOW.
    :param node_constraints: also impose ``lambda^2 h(x_{j+1}) >= -sigma_j`` at nodes
        ``1..N`` with their own slacks (module docstring); ``False`` keeps the paper's
        CBF rows only.
    :param rate_constraints: soft body-rate bounds ``|omega_j| <= body_rate_limit`` at
        nodes ``1..N`` (the paper's state bounds), sharing the CBF slack of the stage.
    :param body_rate_limit: roll, pitch, yaw rate bounds [rad/s]; ``None`` takes
        ``VehicleParams.max_body_rate``.
    :param rate_slack_scale: slack units [m^2/s^2] per rad/s of rate-bound excess.
    :param tilt_limit: soft bound on the tilt (angle of the body z axis from R's z
        axis) [rad] at nodes ``1..N``, ``cos tilt = 1 - 2 (q_x^2 + q_y^2) >= cos
        tilt_limit``, sharing the CBF slack of the stage; ``None`` (the default): no
        attitude bound, as in the paper.
    :param tilt_slack_scale: slack units [m^2/s^2] per unit of ``cos tilt`` below the bound.
    :param codegen: compile the linearisation with gcc (cached) when available.
    """

    horizon_s: float = 2.0
    n_intervals: int = 10
    n_obstacles: int = 10
    r_safe: float = 0.6
    cbf_rate: float = 3.0
    control_period_s: float = 0.02
    first_interval_s: float = 0.05
    integration_step_s: float = 0.1
    q_position: tuple[float, float, float] = (20.0, 20.0, 40.0)
    q_velocity: tuple[float, float, float] = (4.0, 4.0, 4.0)
    q_attitude: tuple[float, float, float] = (10.0, 10.0, 60.0)
    q_rate: tuple[float, float, float] = (1.5, 1.5, 0.5)
    terminal_factor: float = 2.0
    r_thrust: float = 0.5
    slack_l1: float = 1.0e3
    slack_l2: float = 10.0
    solver: str = "daqp"
    weight_by_interval: bool = True
    levenberg_marquardt: float = 0.0
    cold_start_iterations: int = 1
    max_qp_iterations: int = 1000
    slow_solve_s: float = 3.0e-3
    node_constraints: bool = True
    rate_constraints: bool = True
    body_rate_limit: tuple[float, float, float] | None = None
    rate_slack_scale: float = 100.0
    tilt_limit: float | None = None
    tilt_slack_scale: float = 1000.0
    codegen: bool = True

    def __post_init__(self):
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"NmpcConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("terminal_factor", "slack_l1", "slack_l2", "levenberg_marquardt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"NmpcConfig.{name} must be a finite number >= 0, got {value!r}")
        if self.slack_l2 <= 0:
            raise ValueError(f"NmpcConfig.slack_l2 must be > 0 (strictly convex QP), got {self.slack_l2!r}")
        for name in ("n_intervals", "n_obstacles", "max_qp_iterations", "cold_start_iterations"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"NmpcConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("weight_by_interval", "rate_constraints", "node_constraints", "codegen"):
            value = getattr(self, name)
            if not isinstance(value, bool):
                raise ValueError(f"NmpcConfig.{name} must be a bool, got {value!r}")
        for name in ("q_position", "q_velocity", "q_attitude", "q_rate"):
            object.__setattr__(self, name, _triple(name, getattr(self, name), positive=False))
        if self.body_rate_limit is not None:
            object.__setattr__(self, "body_rate_limit", _triple("body_rate_limit", self.body_rate_limit, positive=True))
        if self.tilt_limit is not None and not (
            isinstance(self.tilt_limit, (int, float))
            and not isinstance(self.tilt_limit, bool)
            and 0.0 < self.tilt_limit < 0.5 * math.pi
        ):
            raise ValueError(f"NmpcConfig.tilt_limit must be None or in (0, pi/2) rad, got {self.tilt_limit!r}")
        if self.first_interval_s * self.n_intervals > self.horizon_s * (1 + _GRID_TOL):
            raise ValueError(
                f"NmpcConfig.first_interval_s={self.first_interval_s} s is longer than "
                f"horizon_s / n_intervals = {self.horizon_s / self.n_intervals} s"
            )
        if not isinstance(self.solver, str) or not (
            self.solver in QP_SOLVERS
            or (self.solver.startswith(_CASADI_PREFIX) and len(self.solver) > len(_CASADI_PREFIX))
        ):
            raise ValueError(f"NmpcConfig.solver must be one of {QP_SOLVERS} or 'casadi:<plugin>', got {self.solver!r}")

    @property
    def time_grid_s(self) -> np.ndarray:
        """Shooting interval lengths (N,) [s]."""
        return geometric_time_grid(self.horizon_s, self.n_intervals, self.first_interval_s)


class NmpcStatus(str, enum.Enum):
    """Outcome of one :meth:`NmpcCbf.solve`."""

    OK = "ok"
    SLOW = "slow"  # solved, but slower than NmpcConfig.slow_solve_s
    FAILED = "failed"  # QP not solved; u0 is the shifted warm start (or hover): fall back


@dataclass(frozen=True)
class NmpcResult:
    """One NMPC solve.

    :param u0: motor thrusts to apply now (4,) [N].
    :param states: predicted states (N+1, 13) at :attr:`NmpcCbf.node_times_s`.
    :param inputs: predicted motor thrusts (N, 4) [N], held over each interval.
    :param status: :class:`NmpcStatus`.
    :param qp_iterations: iterations of the QP solver (-1 where a CasADi plugin does
        not report them).
    :param solve_time_s: wall time of :meth:`NmpcCbf.solve` [s].
    :param cost: objective of the new iterate (QP model of the dynamics), slack included.
    :param max_slack: largest slack [m^2/s^2] (CBF, node, rate and tilt rows); 0 when all hold.
    """

    u0: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    status: NmpcStatus
    qp_iterations: int
    solve_time_s: float
    cost: float
    max_slack: float


_ERR_INDEX = np.array([1, 0, 3, 2, 2, 3, 0, 1, 3, 2, 1, 0])
_ERR_SIGN = np.array([-1, 1, 1, -1, -1, -1, 1, 1, -1, 1, -1, 1], dtype=float)


def attitude_error_map(q_ref: np.ndarray) -> np.ndarray:
    """``E (M, 3, 4)`` with ``E_m q = vec(conj(q_ref_m) (x) q)`` for references (M, 4).

    The vector part of ``q_err = q_ref^-1 (x) q`` is the attitude error in the (yawed)
    reference frame: ``sin(theta / 2)`` times the error axis.  It is linear in ``q`` for a
    given reference, and its squared norm is the same for ``q`` and ``-q``.
    """
    # Rows 1..3 of the left-multiplication matrix of conj(q_ref) = (w, -x, -y, -z):
    # [[-x, w, z, -y], [-y, -z, w, x], [-z, y, -x, w]].
    return (q_ref[:, _ERR_INDEX] * _ERR_SIGN).reshape(-1, 3, 4)


class NmpcCbf:
    """RTI-SQP NMPC with second-order CBF obstacle constraints (module docstring).

    :param params: published vehicle parameters (the nominal model's only input).
    :param config: :class:`NmpcConfig`.

    Everything symbolic is built (and compiled) here, once; :meth:`solve` only fills
    buffers, calls the compiled linearisation, condenses with numpy and solves one QP.
    """

    def __init__(self, params: VehicleParams | None = None, config: NmpcConfig | None = None):
        self.params = params if params is not None else VehicleParams()
        self.config = config if config is not None else NmpcConfig()
        cfg = self.config
        self.N, self.K = cfg.n_intervals, cfg.n_obstacles
        #: Shooting interval lengths (N,) [s] and node times (N+1,) [s].
        self.dt_s = cfg.time_grid_s
        self.node_times_s = np.concatenate([[0.0], np.cumsum(self.dt_s)])
        self.u_hover = np.full(NU, self.params.hover_thrust)
        self.u_max = self.params.max_motor_thrust
        self._init_weights()
        self._lin = NmpcLinearization(self.params, cfg)
        #: True when the linearisation runs as compiled C, False on the CasADi VM.
        self.compiled = self._lin.compiled
        self._init_qp()
        self._shift_cache: dict[float, tuple] = {}
        self._X: np.ndarray | None = None
        self._U: np.ndarray | None = None

    def _init_weights(self) -> None:
        """Cost weights and bounds: the time integral on the non-uniform grid (module docstring)."""
        cfg, N = self.config, self.N
        scale = self.dt_s / (cfg.horizon_s / N) if cfg.weight_by_interval else np.ones(N)
        node_scale = np.concatenate([[0.0], scale])  # x_0 is fixed: its cost is constant
        node_scale[-1] *= cfg.terminal_factor
        #: Residual weights per node (N+1, 12): p (3), v (3), attitude error (3), omega (3).
        self.residual_weights = (
            node_scale[:, None] * np.concatenate([cfg.q_position, cfg.q_velocity, cfg.q_attitude, cfg.q_rate])[None, :]
        )
        #: Input weight diagonals per interval (N, 4).
        self.input_weights = np.repeat(scale[:, None] * cfg.r_thrust, NU, axis=1)
        #: Slack penalties per slack variable: N CBF slacks, then N node slacks.
        self.n_slack = N * (2 if cfg.node_constraints else 1)
        reps = self.n_slack // N
        self.slack_weights_l1 = np.tile(cfg.slack_l1 * scale, reps)
        self.slack_weights_l2 = np.tile(cfg.slack_l2 * scale, reps)
        #: Body-rate bounds (3,) [rad/s] of the soft state bounds, or ``None``.
        self.body_rate_limit = (
            None
            if not cfg.rate_constraints
            else np.asarray(cfg.body_rate_limit or self.params.max_body_rate, dtype=float)
        )
        self._sqrt_w = np.sqrt(self.residual_weights[1:])  # (N, 12)

    def _init_qp(self) -> None:
        """The QP's layout, its constant entries, its buffers and its back end.

        Variables ``z = [delta u (4N), s (N), sigma (N)]``; rows, all ``C z >= lbc``::

            psi_k(x_j, u_j) + s_j >= 0                       j < N, k < K
            lambda^2 h_k(x_{j+1}) + sigma_j >= 0             (node_constraints)
            c_w (omega_max -/+ omega_{j+1}) + s_j >= 0       (rate_constraints)
            c_t (cos tilt(x_{j+1}) - cos tilt_max) + s_j >= 0 (tilt_limit)
        """
        cfg, N, K = self.config, self.N, self.K
        nu = NU * N
        self.nz = nu + self.n_slack
        self.n_node_rows = N * K if cfg.node_constraints else 0
        self.n_rate_rows = _RATE_ROWS * N if cfg.rate_constraints else 0
        self.n_obstacle_rows = N * K + self.n_node_rows
        self.n_tilt_rows = N if cfg.tilt_limit is not None else 0
        self._tilt_limit = cfg.tilt_limit
        self.nc = self.n_obstacle_rows + self.n_rate_rows + self.n_tilt_rows
        self._qp = make_qp_backend(cfg.solver, self.nz, self.nc, cfg.max_qp_iterations)
        #: Set True to keep a copy of each QP in :attr:`last_qp` (solver comparisons).
        self.record_qp = False
        #: ``(P, q, C, lbc, lbz, ubz)`` of the last QP when :attr:`record_qp` is set.
        self.last_qp: tuple | None = None
        self._P = np.zeros((self.nz, self.nz))
        slack_idx = np.arange(nu, self.nz)
        self._P[slack_idx, slack_idx] = 2.0 * self.slack_weights_l2
        self._C = np.zeros((self.nc, self.nz))
        for j in range(N):
            self._C[j * K : (j + 1) * K, nu + j] = 1.0
            if cfg.node_constraints:
                self._C[N * K + j * K : N * K + (j + 1) * K, nu + N + j] = 1.0
            if cfg.rate_constraints:
                r0 = self.n_obstacle_rows + _RATE_ROWS * j
                self._C[r0 : r0 + _RATE_ROWS, nu + j] = 1.0
            if self.n_tilt_rows:
                self._C[self.n_obstacle_rows + self.n_rate_rows + j, nu + j] = 1.0
        self._lbz = np.zeros(self.nz)
        self._ubz = np.full(self.nz, QP_INF)
        self._Gam = np.zeros((N + 1, NX, nu))
        self._diag_u = np.arange(nu)

    @property
    def tilt_limit(self) -> float | None:
        """The tilt bound of the next solves [rad] (``NmpcConfig.tilt_limit`` until set)."""
        return self._tilt_limit

    @tilt_limit.setter
    def tilt_limit(self, value: float) -> None:
        """Change the tilt bound between solves (the rows exist only where
        ``NmpcConfig.tilt_limit`` is set, so it cannot be switched on here)."""
        if not self.n_tilt_rows:
            raise ValueError("NmpcCbf.tilt_limit: this NMPC has no tilt rows (NmpcConfig.tilt_limit is None)")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 0.5 * math.pi:
            raise ValueError(f"NmpcCbf.tilt_limit must be in (0, pi/2) rad, got {value!r}")
        self._tilt_limit = float(value)

    # ---------------------------------------------------------------- warm start
    def reset(self) -> None:
        """Forget the warm start (the next solve starts from :meth:`cold_start`)."""
        self._X = None
        self._U = None
        self._qp.reset()

    @property
    def warm_start(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Current linearisation trajectory ``(states (N+1,13), inputs (N,4))`` or ``None``."""
        if self._X is None:
            return None
        return self._X.copy(), self._U.copy()

    def _shift_weights(self, dt_s: float):
        key = round(dt_s, 12)
        if key not in self._shift_cache:
            t = self.node_times_s + dt_s
            T = self.node_times_s[-1]
            tc = np.minimum(t, T)
            i = np.clip(np.searchsorted(self.node_times_s, tc, side="right") - 1, 0, self.N - 1)
            a = (tc - self.node_times_s[i]) / self.dt_s[i]
            ui = np.clip(np.searchsorted(self.node_times_s, t[:-1], side="right") - 1, 0, self.N - 1)
            self._shift_cache[key] = (i, a, t - tc, ui)
        return self._shift_cache[key]

    def shift(self, dt_s: float) -> None:
        """Advance the warm start by ``dt_s`` [s] on the (non-uniform) grid.

        States are interpolated linearly between nodes (quaternions re-normalised),
        inputs are looked up (zero-order hold); past the horizon the last state coasts
        at its velocity and the last input is held.  ``dt_s = 0`` keeps it as is (re-solve
        at the same instant: one more SQP iteration on the same problem).
        :meth:`solve` calls this itself (``shift_s``), so callers normally never do.
        """
        if self._X is None or dt_s == 0.0:
            return
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"NmpcCbf.shift: dt_s must be >= 0, got {dt_s!r}")
        i, a, beyond, ui = self._shift_weights(dt_s)
        X = self._X
        Xn = (1.0 - a)[:, None] * X[i] + a[:, None] * X[i + 1]
        Xn[:, P_RB] += beyond[:, None] * Xn[:, V_RB]
        Xn[:, Q_RB] /= np.linalg.norm(Xn[:, Q_RB], axis=1, keepdims=True)
        self._X = Xn
        self._U = self._U[ui].copy()

    def cold_start(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linearisation point without a warm start: coast at ``x0``'s velocity and
        attitude with zero body rate, hover thrust (a rate held over the 2 s horizon
        would spin the guess through several turns)."""
        X = np.repeat(x0[None, :], self.N + 1, axis=0)
        X[1:, P_RB] += self.node_times_s[1:, None] * x0[None, V_RB]
        X[1:, OMEGA_B] = 0.0
        return X, np.repeat(self.u_hover[None, :], self.N, axis=0)

    # ---------------------------------------------------------------- helpers
    def pad_obstacles(self, obstacles_RO, p_RB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(O (K,3), active (K,))``: slots past the given points, and non-finite rows,
        hold a point 1 km above the vehicle and are marked inactive (their QP rows are
        dropped as well)."""
        O = np.empty((self.K, 3))
        O[:] = p_RB + np.array([0.0, 0.0, _FAR_M])
        active = np.zeros(self.K, dtype=bool)
        if obstacles_RO is not None:
            obs = np.asarray(obstacles_RO, dtype=float).reshape(-1, 3)
            if obs.shape[0] > self.K:
                raise ValueError(f"NmpcCbf.solve: at most K={self.K} obstacle points, got {obs.shape[0]}")
            good = np.all(np.isfinite(obs), axis=1)
            n = obs.shape[0]
            O[:n][good] = obs[good]
            active[:n] = good
        return O, active

    def residuals(self, X: np.ndarray, xref: np.ndarray) -> np.ndarray:
        """Unweighted state residuals (N+1, 12): position, velocity, attitude error
        ``vec(q_ref^-1 (x) q)``, body rate (the cost is ``sum residual_weights * r^2``)."""
        r = np.empty((X.shape[0], _N_RESIDUALS))
        r[:, _R_PV] = X[:, _PV] - xref[:, _PV]
        r[:, _R_ATT] = np.einsum("mij,mj->mi", attitude_error_map(xref[:, Q_RB]), X[:, Q_RB])
        r[:, _R_OMEGA] = X[:, OMEGA_B] - xref[:, OMEGA_B]
        return r

    def objective(self, X: np.ndarray, U: np.ndarray, xref: np.ndarray, slack=None) -> float:
        """The NMPC objective of a trajectory (X (N+1,13), U (N,4)) for a reference
        (N+1,13); ``slack`` (:attr:`n_slack`,) adds ``rho_1 s + rho_2 s^2``."""
        r = self.residuals(X, xref)
        du = U - self.u_hover
        J = float(np.sum(self.residual_weights * r * r) + np.sum(self.input_weights * du * du))
        if slack is not None:
            s = np.asarray(slack, dtype=float)
            J += float(self.slack_weights_l1 @ s + self.slack_weights_l2 @ (s * s))
        return J

    @staticmethod
    def align_reference(xref: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Copy of ``xref`` with each node's quaternion flipped into ``X``'s hemisphere."""
        xr = np.array(xref, dtype=float)
        flip = np.einsum("ij,ij->i", xr[:, Q_RB], X[:, Q_RB]) < 0
        xr[flip, Q_RB] *= -1.0
        return xr

    def linearize(self, X: np.ndarray, U: np.ndarray, O: np.ndarray) -> dict[str, np.ndarray]:
        """Stage end points, Jacobians and CBF rows at (X, U) for K points O (K,3)
        (:class:`controllers.hunt.linearization.NmpcLinearization`)."""
        return self._lin(X, U, O)

    # ---------------------------------------------------------------- solve
    def solve(self, x0, xref, obstacles_RO=None, shift_s: float | None = None) -> NmpcResult:
        """One real-time iteration.

        :param x0: state estimate (13,): ``p_RB`` [m], ``v_RB`` [m/s], ``q_RB``,
            ``omega_B`` [rad/s] (:mod:`controllers.hunt.model` layout).
        :param xref: reference (N+1, 13) at :attr:`node_times_s` (pure-yaw quaternions,
            zero body rate); any quaternion sign.
        :param obstacles_RO: up to K obstacle points (k, 3) [m] in R, constant over the
            horizon; missing or non-finite rows are inactive.
        :param shift_s: shift of the warm start before linearising [s]; default the
            control period (``0`` re-solves the same instant).
        :return: :class:`NmpcResult`; status FAILED instead of raising when the QP fails.
        :raises ValueError: on wrongly shaped ``xref`` or more than K obstacle points
            (caller bugs, not solver failures).
        """
        t_start = time.perf_counter()
        cfg = self.config
        N = self.N
        x0 = np.array(x0, dtype=float).reshape(NX)
        xref = np.asarray(xref, dtype=float)
        if xref.shape != (N + 1, NX):
            raise ValueError(f"NmpcCbf.solve: xref must have shape {(N + 1, NX)}, got {xref.shape}")
        O, active = self.pad_obstacles(obstacles_RO, x0[P_RB])
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(xref))) or not np.any(x0[Q_RB]):
            return self._failed(x0, t_start)
        x0[Q_RB] /= np.linalg.norm(x0[Q_RB])

        self.shift(cfg.control_period_s if shift_s is None else float(shift_s))
        cold = self._X is None
        if cold:
            self._X, self._U = self.cold_start(x0)
        if np.dot(x0[Q_RB], self._X[0, Q_RB]) < 0:
            x0[Q_RB] *= -1.0  # same attitude, the warm start's hemisphere

        total_iters = 0
        for _ in range(cfg.cold_start_iterations if cold else 1):
            ok, iters, s, cost = self._sqp_iteration(x0, xref, O, active)
            total_iters += iters
            if not ok:
                return self._failed(x0, t_start, total_iters)
        X_new, U_new = self._X, self._U
        elapsed = time.perf_counter() - t_start
        status = NmpcStatus.SLOW if elapsed > cfg.slow_solve_s else NmpcStatus.OK
        return NmpcResult(
            u0=U_new[0].copy(),
            states=X_new.copy(),
            inputs=U_new.copy(),
            status=status,
            qp_iterations=total_iters,
            solve_time_s=elapsed,
            cost=cost,
            max_slack=float(s.max()),
        )

    def _sqp_iteration(self, x0, xref, O, active):
        """One Gauss-Newton SQP step from the stored linearisation point, in place.

        :return: ``(ok, qp_iterations, slack (n_slack,), cost)``; the cost is the QP model's
            objective of the new iterate (quaternions before re-normalisation).
        """
        X, U = self._X, self._U
        xr = self.align_reference(xref, X)
        L = self.linearize(X, U, O)
        if not np.all(np.isfinite(self._lin.out)):
            return False, 0, None, None
        c = self._condense(x0, X, L)
        if c is None:
            return False, 0, None, None  # the linearisation point has blown up
        qv, R2, r0, Xp = self._cost_terms(X, U, xr, c)
        lbc = self._constraint_rows(X, O, active, L, c, Xp)
        z, iters, ok = self._solve_qp(qv, lbc, U)
        if not ok:
            return False, iters, None, None
        s, cost = self._take_step(X, U, c, z, r0, R2)
        return True, iters, s, cost

    def _condense(self, x0, X, L) -> np.ndarray | None:
        """Condense the shooting gaps: ``delta x_j = Gam_j delta u + c_j`` (``delta x_0 =
        x0 - X_0``, gaps ``d_j``).  Fills :attr:`_Gam` and returns ``c`` (N+1, 13), or
        ``None`` when the sensitivities are not finite or diverge."""
        N = self.N
        A, B = L["A"], L["B"]
        Gam = self._Gam
        c = np.empty((N + 1, NX))
        c[0] = x0 - X[0]
        d = L["F"] - X[1:]
        for j in range(N):
            if j:
                Gam[j + 1, :, : NU * j] = A[j] @ Gam[j, :, : NU * j]
            Gam[j + 1, :, NU * j : NU * (j + 1)] = B[j]
            c[j + 1] = A[j] @ c[j] + d[j]
        if not (np.all(np.isfinite(Gam)) and np.abs(Gam).max() < _MAX_SENSITIVITY):
            return None
        return c

    def _cost_terms(self, X, U, xr, c):
        """Fill the QP's Hessian :attr:`_P` and return ``(q, R2, r0, Xp)``: the gradient,
        the weighted residuals at nodes 1..N, ``r = S_j (x_j - xref_j) = r0 + R2 du``
        (linear in ``delta u``), and the predicted states ``Xp`` at ``delta u = 0``."""
        cfg, N = self.config, self.N
        nu = NU * N
        E = attitude_error_map(xr[1:, Q_RB])  # (N, 3, 4)
        sw = self._sqrt_w
        Xp = X[1:] + c[1:]
        Gt = self._Gam[1:]
        R = np.empty((N, _N_RESIDUALS, nu))
        R[:, _R_PV] = Gt[:, _PV]
        R[:, _R_ATT] = np.matmul(E, Gt[:, Q_RB])
        R[:, _R_OMEGA] = Gt[:, OMEGA_B]
        R *= sw[:, :, None]
        r0 = np.empty((N, _N_RESIDUALS))
        r0[:, _R_PV] = Xp[:, _PV] - xr[1:, _PV]
        r0[:, _R_ATT] = np.einsum("mij,mj->mi", E, Xp[:, Q_RB])
        r0[:, _R_OMEGA] = Xp[:, OMEGA_B] - xr[1:, OMEGA_B]
        r0 *= sw
        R2 = R.reshape(N * _N_RESIDUALS, nu)
        rw = self.input_weights.reshape(-1)
        P = self._P
        P[:nu, :nu] = 2.0 * (R2.T @ R2)
        P[self._diag_u, self._diag_u] += 2.0 * rw + cfg.levenberg_marquardt
        qv = np.empty(self.nz)
        qv[:nu] = 2.0 * (R2.T @ r0.reshape(-1) + rw * (U - self.u_hover).reshape(-1))
        qv[nu:] = self.slack_weights_l1
        return qv, R2, r0, Xp

    def _constraint_rows(self, X, O, active, L, c, Xp) -> np.ndarray:
        """Fill the QP's constraint matrix :attr:`_C` (CBF, node and rate rows) and return
        their lower bounds ``lbc`` (inactive obstacle rows zeroed, bound ``-QP_INF``)."""
        cfg, N, K = self.config, self.N, self.K
        nu = NU * N
        Gam = self._Gam
        # CBF rows: psi + Px (c_j + Gam_j du) + Pu du_j + s_j >= 0.
        Px, Pu = L["Px"], L["Pu"]
        Cu = np.matmul(Px, Gam[:N])  # (N, K, 4N)
        for j in range(N):
            Cu[j, :, NU * j : NU * (j + 1)] += Pu[j]
        C = self._C
        nk = N * K
        C[:nk, :nu] = Cu.reshape(nk, nu)
        lbc = np.empty(self.nc)
        lbc[:nk] = -(L["psi"] + np.einsum("jkn,jn->jk", Px, c[:N])).reshape(-1)
        if cfg.node_constraints:
            # lambda^2 h(x_j) at nodes 1..N, h = |p - o|^2 - r_safe^2 (controllers.hunt.model.cbf_terms).
            lam2 = cfg.cbf_rate**2
            D = X[1:, None, P_RB] - O[None, :, :]  # (N, K, 3)
            h = np.einsum("jki,jki->jk", D, D) - cfg.r_safe**2
            C[nk : 2 * nk, :nu] = (2.0 * lam2 * np.matmul(D, Gam[1:, P_RB, :])).reshape(nk, nu)
            lbc[nk : 2 * nk] = -lam2 * (h + 2.0 * np.einsum("jki,ji->jk", D, c[1:, P_RB])).reshape(-1)
        if cfg.rate_constraints:
            # Soft bounds |omega_j| <= omega_max at nodes 1..N (paper: x_min <= x <= x_max),
            # scaled so 1 rad/s of excess costs rate_slack_scale units of CBF slack.
            cw = cfg.rate_slack_scale
            Gt = Gam[1:]
            w_pred = Xp[:, OMEGA_B]
            r_start = self.n_obstacle_rows
            r_end = r_start + self.n_rate_rows
            rows = C[r_start:r_end, :nu].reshape(N, _RATE_ROWS, nu)
            rows[:, :3, :] = -cw * Gt[:, OMEGA_B, :]
            rows[:, 3:, :] = cw * Gt[:, OMEGA_B, :]
            lb_rate = lbc[r_start:r_end].reshape(N, _RATE_ROWS)
            lb_rate[:, :3] = -cw * (self.body_rate_limit - w_pred)
            lb_rate[:, 3:] = -cw * (self.body_rate_limit + w_pred)
        if self.n_tilt_rows:
            # cos tilt = 1 - 2 (qx^2 + qy^2) of the predicted quaternion, linearised in du.
            ct = cfg.tilt_slack_scale
            q = Xp[:, Q_RB]
            grad = np.zeros((N, 4))
            grad[:, 1], grad[:, 2] = -4.0 * q[:, 1], -4.0 * q[:, 2]
            t_start = self.n_obstacle_rows + self.n_rate_rows
            C[t_start:, :nu] = ct * np.einsum("jq,jqn->jn", grad, Gam[1:, Q_RB, :])
            cos_tilt = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
            lbc[t_start:] = -ct * (cos_tilt - math.cos(self._tilt_limit))
        if not active.all():
            inactive = np.tile(~active, self.n_obstacle_rows // K)
            C[: self.n_obstacle_rows][inactive, :nu] = 0.0
            lbc[: self.n_obstacle_rows][inactive] = -QP_INF
        return lbc

    def _solve_qp(self, qv, lbc, U):
        """Input bounds ``0 <= U + du <= u_max``, then the QP: ``(z, iterations, ok)``;
        a back end that raises is a failed solve (warned), never a crash."""
        nu = NU * self.N
        P, C = self._P, self._C
        lbz, ubz = self._lbz, self._ubz
        lbz[:nu] = -U.reshape(-1)
        ubz[:nu] = self.u_max - U.reshape(-1)
        if self.record_qp:
            self.last_qp = (P.copy(), qv.copy(), C.copy(), lbc.copy(), lbz.copy(), ubz.copy())
        try:
            z, iters, ok = self._qp.solve(P, qv, C, lbc, lbz, ubz)
        except Exception as exc:  # a QP library error is a failed solve, never a crash
            warnings.warn(f"NMPC QP solver raised {exc!r}", stacklevel=3)
            z, iters, ok = None, 0, False
        ok = ok and z is not None and bool(np.all(np.isfinite(z)))
        return z, iters, ok

    def _take_step(self, X, U, c, z, r0, R2):
        """Apply the QP step ``z`` to the linearisation point (stored in place):
        ``(slack (n_slack,), cost)`` of the new iterate."""
        N = self.N
        nu = NU * N
        rw = self.input_weights.reshape(-1)
        s = np.maximum(z[nu:], 0.0)
        du = z[:nu]
        r = r0.reshape(-1) + R2 @ du  # weighted residuals of the new iterate
        e_u = (U - self.u_hover).reshape(-1) + du
        cost = float(r @ r + rw @ (e_u * e_u) + self.slack_weights_l1 @ s + self.slack_weights_l2 @ (s * s))
        U_new = np.clip(U + z[:nu].reshape(N, NU), 0.0, self.u_max)
        X_new = X + c
        X_new[1:] += (self._Gam[1:].reshape(N * NX, nu) @ z[:nu]).reshape(N, NX)
        X_new[:, Q_RB] /= np.linalg.norm(X_new[:, Q_RB], axis=1, keepdims=True)
        self._X, self._U = X_new, U_new
        return s, cost

    def _failed(self, x0: np.ndarray, t_start: float, iters: int = 0) -> NmpcResult:
        """Failed solve: keep a usable (shifted or hover) input, drop the warm start."""
        N = self.N
        U = self._U if self._U is not None else np.repeat(self.u_hover[None, :], N, axis=0)
        if not np.all(np.isfinite(U)):
            U = np.repeat(self.u_hover[None, :], N, axis=0)
        X = self._X if self._X is not None else np.repeat(x0[None, :], N + 1, axis=0)
        self.reset()
        return NmpcResult(
            u0=np.clip(U[0], 0.0, self.u_max).copy(),
            states=np.array(X, dtype=float),
            inputs=np.array(U, dtype=float),
            status=NmpcStatus.FAILED,
            qp_iterations=int(iters),
            solve_time_s=time.perf_counter() - t_start,
            cost=float("nan"),
            max_slack=float("nan"),
        )

"""Benchmark of the HUNT NMPC-CBF (:mod:`controllers.hunt.nmpc`): speed and optimality.

``bench_nmpc()`` runs closed loops on representative problems (the nominal model is the
plant, integrated at 400 Hz, the NMPC re-solving at 50 Hz), times every solve, and
compares the real-time iteration (one QP per step) with the same optimal control problem
solved to convergence by IPOPT.

Problems (:func:`representative_problems`), all at 1 m altitude in R:

* ``hover``: hold position from a level hover.
* ``forward_2ms``: 2 m/s forward reference from hover, 10 obstacle points 2-6 m ahead
  beside the path (a forest corridor, seeded).
* ``forward_8ms``: the same at 8 m/s, starting at 8 m/s.
* ``yaw_step``: hold position and turn 90 degrees.

Cost gap.  In closed loop the RTI is never converged: each step takes one Gauss-Newton
iteration from the shifted previous solution.  After a warm-up of ``warmup_steps``
closed-loop steps (the RTI's steady state), at ``gap_samples`` later steps (every 5) the
same optimal control problem (same ``x0``, reference, obstacles, grid, weights, rows and
slack penalties: :class:`IpoptReference`) is solved to convergence by IPOPT, started from
the RTI plan so both refer to the same local minimum.  ``J*`` is IPOPT's plan scored by
the NMPC's objective (inputs rolled out through the NMPC's own discrete model, slacks set
to the violation the rollout needs).

* ``cost_gap = sum(J_rti - J*) / sum(J*)``, ``J_rti`` the objective the RTI reports for
  its iterate (``NmpcResult.cost``: its states from the linearised dynamics, its inputs,
  its slacks).  This is the suboptimality of what the RTI optimises.
* ``cost_gap_rollout``: the same with ``J_rti`` replaced by the RTI's *inputs* rolled out
  open loop over the 2 s horizon.  Stricter: it also charges the multiple-shooting
  defects that the next iterations would close, which the unstable open-loop attitude
  dynamics amplify in aggressive manoeuvres.

Both are sums over all samples of all problems (so zero-cost hover samples cannot
dominate); per-problem values are reported too.

Run it on one core with single-threaded BLAS, e.g.
``OPENBLAS_NUM_THREADS=1 taskset -c 0 python -c "from controllers.bench_nmpc import
bench_nmpc; print(bench_nmpc())"``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from dataclasses import replace as dataclass_replace
from functools import partial

import casadi as ca
import numpy as np

from controllers.hunt import model as qmodel
from controllers.hunt.model import NU, NX, OMEGA_B, P_RB, Q_RB, V_RB, QuadrotorModel, hover_state
from controllers.hunt.nmpc import NmpcCbf, NmpcConfig, NmpcStatus
from controllers.hunt.qp import make_qp_backend
from hunt_env.frames import quat_to_euler
from hunt_env.vehicle import VehicleParams, motor_lag_step

__all__ = [
    "BenchProblem",
    "representative_problems",
    "reference_trajectory",
    "IpoptReference",
    "bench_nmpc",
    "compare_qp_solvers",
    "closed_loop_metrics",
]

_PV = slice(P_RB.start, V_RB.stop)  # position and velocity, adjacent in the state


@dataclass(frozen=True)
class BenchProblem:
    """One closed-loop benchmark problem.

    :param name: label.
    :param x0: initial state (13,).
    :param speed: forward reference speed along +x of R [m/s].
    :param yaw: reference heading [rad].
    :param obstacles_RO: obstacle points (k, 3) [m] in R, fixed in R.
    :param hold_position: reference position stays at the start (hover / yaw step).
    """

    name: str
    x0: np.ndarray
    speed: float = 0.0
    yaw: float = 0.0
    obstacles_RO: np.ndarray | None = None
    hold_position: bool = False


def _corridor(rng: np.random.Generator, k: int = 10, side_min: float = 0.8) -> np.ndarray:
    """k points 2-6 m ahead, ``side_min``-2 m beside the path, around the flight altitude."""
    ahead = rng.uniform(2.0, 6.0, k)
    side = rng.uniform(side_min, 2.0, k) * rng.choice([-1.0, 1.0], k)
    up = 1.0 + rng.uniform(-0.5, 0.5, k)
    return np.stack([ahead, side, up], axis=1)


def _start_state(forward_speed: float = 0.0) -> np.ndarray:
    """Level hover state at 1 m altitude in R, moving at ``forward_speed`` along +x [m/s]."""
    x = hover_state([0.0, 0.0, 1.0])
    x[V_RB] = [forward_speed, 0.0, 0.0]
    return x


def representative_problems(seed: int = 0) -> list[BenchProblem]:
    """The four benchmark problems of the module docstring."""
    rng = np.random.default_rng(seed)
    x_fast = _start_state(8.0)
    return [
        BenchProblem("hover", _start_state(), hold_position=True),
        BenchProblem("forward_2ms", _start_state(), speed=2.0, obstacles_RO=_corridor(rng)),
        BenchProblem("forward_8ms", x_fast, speed=8.0, obstacles_RO=_corridor(rng)),
        BenchProblem("yaw_step", _start_state(), yaw=math.pi / 2, hold_position=True),
    ]


def reference_trajectory(nmpc: NmpcCbf, x: np.ndarray, problem: BenchProblem, p_start: np.ndarray) -> np.ndarray:
    """Reference (N+1, 13) at the NMPC's node times: constant velocity from the current
    position (or the start position when holding), 1 m altitude, pure yaw, zero rate."""
    t = nmpc.node_times_s
    c, s = math.cos(problem.yaw), math.sin(problem.yaw)
    xr = np.zeros((nmpc.N + 1, NX))
    base = p_start if problem.hold_position else x[P_RB]
    xr[:, 0] = base[0] + c * problem.speed * t
    xr[:, 1] = base[1] + s * problem.speed * t
    xr[:, 2] = 1.0
    xr[:, 3] = c * problem.speed
    xr[:, 4] = s * problem.speed
    xr[:, 6] = math.cos(problem.yaw / 2)
    xr[:, 9] = math.sin(problem.yaw / 2)
    return xr


class IpoptReference:
    """The NMPC's optimal control problem, multiple shooting, solved to convergence.

    Same grid, RK4 sub-steps, weights, CBF rows, node rows and slack penalty as
    ``nmpc`` (built from :mod:`controllers.hunt.model`, not a second model).
    """

    def __init__(self, nmpc: NmpcCbf, tol: float = 1e-8, max_iter: int = 1000):
        self.nmpc = nmpc
        N, K = nmpc.N, nmpc.K
        params = nmpc.params
        X = ca.SX.sym("X", NX, N + 1)
        U = ca.SX.sym("U", NU, N)
        S = ca.SX.sym("S", nmpc.n_slack)  # CBF slacks s_j, then node slacks sigma_j
        x0 = ca.SX.sym("x0", NX)
        Xr = ca.SX.sym("Xr", NX, N + 1)
        O = ca.SX.sym("O", 3, K)
        g, lbg, ubg = self._dynamics_rows(X, U, x0)
        g_safe, lbg_safe, ubg_safe = self._safety_rows(X, U, S, O)
        g, lbg, ubg = g + g_safe, lbg + lbg_safe, ubg + ubg_safe
        J = self._objective(X, U, S, Xr)
        w = ca.vertcat(ca.vec(X), ca.vec(U), S)
        nlp = {"x": w, "p": ca.vertcat(x0, ca.vec(Xr), ca.vec(O)), "f": J, "g": ca.vertcat(*g)}
        opts = {
            "ipopt": {"print_level": 0, "tol": tol, "max_iter": max_iter, "acceptable_tol": 1e-6, "sb": "yes"},
            "print_time": False,
        }
        self.solver = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        self.lbg = np.concatenate([np.ravel(a) for a in lbg])
        self.ubg = np.concatenate([np.ravel(a) for a in ubg])
        nw = w.numel()
        self.lbw = np.full(nw, -np.inf)
        self.ubw = np.full(nw, np.inf)
        iu = slice(NX * (N + 1), NX * (N + 1) + NU * N)
        self.lbw[iu] = 0.0
        self.ubw[iu] = params.max_motor_thrust
        self.lbw[NX * (N + 1) + NU * N :] = 0.0
        self._iu = iu
        self._subs = [self._substeps(dt) for dt in nmpc.dt_s]
        self._step = [
            qmodel.discrete_dynamics(params, float(dt) / sub, 1) for dt, sub in zip(nmpc.dt_s, self._subs, strict=True)
        ]
        self._cbf = QuadrotorModel(params)

    def _substeps(self, dt: float) -> int:
        """RK4 sub-steps of a stage of length ``dt`` [s], as the NMPC integrates it."""
        return max(1, int(math.ceil(dt / self.nmpc.config.integration_step_s - 1e-9)))

    def _dynamics_rows(self, X, U, x0) -> tuple[list, list, list]:
        """``(g, lbg, ubg)`` of the initial-state and multiple-shooting equality rows."""
        nmpc = self.nmpc
        g, lbg, ubg = [X[:, 0] - x0], [np.zeros(NX)], [np.zeros(NX)]
        for j in range(nmpc.N):
            sub = self._substeps(nmpc.dt_s[j])
            step = qmodel.discrete_dynamics(nmpc.params, float(nmpc.dt_s[j]) / sub, 1)
            xk = X[:, j]
            for _ in range(sub):
                xk = step(xk, U[:, j])
            g.append(X[:, j + 1] - xk)
            lbg.append(np.zeros(NX))
            ubg.append(np.zeros(NX))
        return g, lbg, ubg

    def _safety_rows(self, X, U, S, O) -> tuple[list, list, list]:
        """``(g, lbg, ubg)`` of the slacked CBF, node and body-rate rows, stage by stage."""
        nmpc = self.nmpc
        cfg = nmpc.config
        N = nmpc.N
        cbf = qmodel.cbf_terms(nmpc.params)
        g, lbg, ubg = [], [], []
        for j in range(N):
            for k in range(nmpc.K):
                psi = cbf(X[:, j], U[:, j], O[:, k], cfg.r_safe, cfg.cbf_rate)[3]
                g.append(psi + S[j])
                lbg.append([0.0])
                ubg.append([np.inf])
                if cfg.node_constraints:
                    h = cbf(X[:, j + 1], U[:, j], O[:, k], cfg.r_safe, cfg.cbf_rate)[0]
                    g.append(cfg.cbf_rate**2 * h + S[N + j])
                    lbg.append([0.0])
                    ubg.append([np.inf])
            if nmpc.body_rate_limit is not None:
                w = X[OMEGA_B, j + 1]
                cw = cfg.rate_slack_scale
                wmax = ca.DM(nmpc.body_rate_limit)
                g.append(cw * (wmax - w) + S[j])
                g.append(cw * (wmax + w) + S[j])
                lbg.append(np.zeros(6))
                ubg.append(np.full(6, np.inf))
        return g, lbg, ubg

    def _objective(self, X, U, S, Xr):
        """The NMPC's objective: weighted residuals, input deviation from hover, slack penalties."""
        nmpc = self.nmpc
        N = nmpc.N
        Wr = ca.DM(nmpc.residual_weights.T)  # (12, N+1)
        res = []
        for j in range(N + 1):
            q, qr = X[Q_RB, j], Xr[Q_RB, j]
            # vec(conj(q_ref) (x) q): the NMPC's attitude error (nmpc.attitude_error_map).
            q_err = ca.vertcat(
                qr[0] * q[1] - qr[1] * q[0] - qr[2] * q[3] + qr[3] * q[2],
                qr[0] * q[2] + qr[1] * q[3] - qr[2] * q[0] - qr[3] * q[1],
                qr[0] * q[3] - qr[1] * q[2] + qr[2] * q[1] - qr[3] * q[0],
            )
            res.append(ca.vertcat(X[_PV, j] - Xr[_PV, j], q_err, X[OMEGA_B, j] - Xr[OMEGA_B, j]))
        Rs = ca.horzcat(*res)
        Wu = ca.DM(nmpc.input_weights.T)
        dU = U - ca.repmat(ca.DM(nmpc.u_hover), 1, N)
        return (
            ca.sum1(ca.sum2(Wr * Rs * Rs))
            + ca.sum1(ca.sum2(Wu * dU * dU))
            + ca.dot(ca.DM(nmpc.slack_weights_l1), S)
            + ca.dot(ca.DM(nmpc.slack_weights_l2), S * S)
        )

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (N+1, 13) of inputs U (N, 4) through the NMPC's discrete model."""
        X = np.empty((self.nmpc.N + 1, NX))
        X[0] = x0
        for j in range(self.nmpc.N):
            xk = X[j]
            for _ in range(self._subs[j]):
                xk = np.asarray(self._step[j](xk, U[j])).ravel()
            X[j + 1] = xk
        return X

    def required_slack(self, X: np.ndarray, U: np.ndarray, O: np.ndarray) -> np.ndarray:
        """Smallest slacks (n_slack,) that make the CBF, rate and node rows of (X, U) hold."""
        cfg = self.nmpc.config
        N = self.nmpc.N
        s = np.zeros(self.nmpc.n_slack)
        for j in range(N):
            worst = -self._cbf.cbf(X[j], U[j], O, cfg.r_safe, cfg.cbf_rate)["psi"].min()
            if self.nmpc.body_rate_limit is not None:
                excess = np.abs(X[j + 1, OMEGA_B]) - self.nmpc.body_rate_limit
                worst = max(worst, cfg.rate_slack_scale * excess.max())
            s[j] = max(0.0, worst)
            if cfg.node_constraints:
                h = self._cbf.cbf(X[j + 1], U[j], O, cfg.r_safe, cfg.cbf_rate)["h"]
                s[N + j] = max(0.0, -(cfg.cbf_rate**2) * h.min())
        return s

    def plan_cost(self, x0, U, xref, O) -> float:
        """Objective of the input plan U rolled out from x0, with the slack it needs."""
        X = self.rollout(x0, U)
        xr = self.nmpc.align_reference(xref, X)
        return self.nmpc.objective(X, U, xr, self.required_slack(X, U, O))

    def solve(self, x0, xref, O, X_guess, U_guess) -> tuple[float, np.ndarray, float, bool]:
        """``(J*, U*, wall time [s], success)`` started from the guess (X, U)."""
        N = self.nmpc.N
        xr = self.nmpc.align_reference(xref, X_guess)
        S0 = self.required_slack(X_guess, U_guess, O)
        w0 = np.concatenate([X_guess.ravel(), U_guess.ravel(), S0])
        p = np.concatenate([x0, xr.ravel(), O.ravel()])
        t0 = time.perf_counter()
        sol = self.solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        elapsed = time.perf_counter() - t0
        ok = bool(self.solver.stats()["success"])
        U = np.asarray(sol["x"][self._iu]).reshape(N, NU)
        return float(sol["f"]), U, elapsed, ok


def _closed_loop(nmpc, model, problem, steps, substeps=8, dt=0.02, on_step=None):
    """Run ``steps`` control steps; ``on_step(k, x, xref, O, result)`` sees each solve."""
    nmpc.reset()
    x = problem.x0.copy()
    p_start = x[P_RB].copy()
    O, _ = nmpc.pad_obstacles(problem.obstacles_RO, x[P_RB])
    times = []
    for k in range(steps):
        xref = reference_trajectory(nmpc, x, problem, p_start)
        if problem.obstacles_RO is None:
            O, _ = nmpc.pad_obstacles(None, x[P_RB])
        res = nmpc.solve(x, xref, problem.obstacles_RO)
        times.append(res.solve_time_s)
        if on_step is not None:
            on_step(k, x.copy(), xref, O, res)
        for _ in range(substeps):
            x = model.step(x, res.u0, dt / substeps)
        if not np.all(np.isfinite(x)):
            break
    return np.asarray(times)


def _gap(J, J_ref) -> float:
    J, J_ref = np.asarray(J), np.asarray(J_ref)
    if J.size == 0:
        return float("nan")
    if np.sum(J_ref) <= 1e-9:  # e.g. hover: both optimal costs are zero
        return 0.0 if np.max(np.abs(J - J_ref)) <= 1e-9 else float("nan")
    return float(np.sum(J - J_ref) / np.sum(J_ref))


def _time_stats(times_ms: np.ndarray) -> dict:
    """``median_ms``, ``p99_ms`` and ``max_ms`` of solve times [ms]."""
    return {
        "median_ms": float(np.median(times_ms)),
        "p99_ms": float(np.percentile(times_ms, 99)),
        "max_ms": float(times_ms.max()),
    }


def _timed_solves(nmpc, model, problem, n: int, episode_steps: int) -> tuple[np.ndarray, dict]:
    """``(times [ms] (n,), count per status)`` of ``n`` solves in closed-loop episodes."""
    times = []
    status_count = {s.value: 0 for s in NmpcStatus}

    def count(k, x, xref, O, res):
        status_count[res.status.value] += 1

    while len(times) < n:
        times.extend(_closed_loop(nmpc, model, problem, min(episode_steps, n - len(times)), on_step=count))
    return np.asarray(times[:n]) * 1e3, status_count


def _cost_samples(nmpc, model, ipopt, problem, warmup_steps: int, gap_samples: int, ipopt_times: list) -> list:
    """``(J_rti, J*, J_rti_rollout)`` at the gap samples of one closed loop (module
    docstring); IPOPT's wall times [s] are appended to ``ipopt_times``."""
    samples = []
    sample_steps = {warmup_steps + 5 * i for i in range(gap_samples)}

    def sample(k, x, xref, O, res):
        if k in sample_steps and res.status is not NmpcStatus.FAILED:
            J_rollout = ipopt.plan_cost(x, res.inputs, xref, O)
            X_guess = ipopt.rollout(x, res.inputs)
            _, U_opt, t_ip, ok = ipopt.solve(x, xref, O, X_guess, res.inputs)
            if ok:
                # Both plans scored by the same function (IPOPT's own f can sit a
                # tolerance below zero through slightly negative slacks).
                J_opt = ipopt.plan_cost(x, U_opt, xref, O)
                samples.append((res.cost, J_opt, J_rollout))
                ipopt_times.append(t_ip)

    if sample_steps:
        _closed_loop(nmpc, model, problem, max(sample_steps) + 1, on_step=sample)
    return samples


def bench_nmpc(
    problems: list[BenchProblem] | None = None,
    n: int = 500,
    config: NmpcConfig | None = None,
    params: VehicleParams | None = None,
    episode_steps: int = 50,
    warmup_steps: int = 10,
    gap_samples: int = 4,
) -> dict:
    """Time the NMPC and measure its optimality gap against IPOPT.

    :param problems: defaults to :func:`representative_problems`.
    :param n: timed solves per problem, in closed-loop episodes of ``episode_steps``
        (each episode restarts from the problem's initial state with a cold start).
    :param config: NMPC configuration (default :class:`NmpcConfig`).
    :param warmup_steps: closed-loop steps before the first cost-gap sample.
    :param gap_samples: cost-gap samples per problem, every 5 steps after the warm-up.
    :return: ``median_ms``, ``p99_ms``, ``max_ms`` over all timed solves (wall time of
        :meth:`NmpcCbf.solve`, warm-started closed loop, cold starts included),
        ``failed`` (count), ``ipopt_median_ms`` (IPOPT to convergence on the gap samples,
        started from the RTI plan), ``cost_gap`` and ``cost_gap_rollout`` (module
        docstring), ``per_problem`` (the same per problem, with the sampled costs),
        ``solver`` and ``compiled`` (False: the CasADi VM fallback was timed).
    """
    params = params if params is not None else VehicleParams()
    problems = problems if problems is not None else representative_problems()
    nmpc = NmpcCbf(params, config if config is not None else NmpcConfig())
    model = QuadrotorModel(params)
    ipopt = IpoptReference(nmpc) if gap_samples > 0 else None
    all_times, per_problem, failed = [], {}, 0
    num, num_roll, den, ipopt_times = 0.0, 0.0, 0.0, []
    for problem in problems:
        times, status_count = _timed_solves(nmpc, model, problem, n, episode_steps)
        failed += status_count[NmpcStatus.FAILED.value]
        samples = _cost_samples(nmpc, model, ipopt, problem, warmup_steps, gap_samples, ipopt_times)
        J_rti = np.array([s[0] for s in samples])
        J_opt = np.array([s[1] for s in samples])
        J_roll = np.array([s[2] for s in samples])
        num += float(np.sum(J_rti - J_opt))
        num_roll += float(np.sum(J_roll - J_opt))
        den += float(np.sum(J_opt))
        per_problem[problem.name] = {
            **_time_stats(times),
            "statuses": status_count,
            "cost_rti": J_rti.tolist(),
            "cost_rti_rollout": J_roll.tolist(),
            "cost_ipopt": J_opt.tolist(),
            "cost_gap": _gap(J_rti, J_opt),
            "cost_gap_rollout": _gap(J_roll, J_opt),
        }
        all_times.append(times)
    return {
        **_time_stats(np.concatenate(all_times)),
        "failed": failed,
        "ipopt_median_ms": float(np.median(ipopt_times) * 1e3) if ipopt_times else float("nan"),
        "cost_gap": num / den if den > 0 else float("nan"),
        "cost_gap_rollout": num_roll / den if den > 0 else float("nan"),
        "per_problem": per_problem,
        "solver": nmpc.config.solver,
        "compiled": nmpc.compiled,
    }


#: Candidates of :func:`compare_qp_solvers`: PyPI DAQP / PIQP / OSQP on the condensed QP,
#: and CasADi ``conic`` plugins that ship with casadi 3.8 on the same dense QP.
QP_CANDIDATES = (
    "daqp",
    "piqp",
    "osqp",
    "casadi:qpoases",
    "casadi:daqp",
    "casadi:proxqp",
    "casadi:piqp",
    "casadi:osqp",
    "casadi:qrqp",
    "casadi:hpipm",
)


def compare_qp_solvers(
    solvers=QP_CANDIDATES,
    problems: list[BenchProblem] | None = None,
    steps: int = 30,
    config: NmpcConfig | None = None,
    params: VehicleParams | None = None,
) -> dict[str, dict]:
    """Replay the QPs of a DAQP closed loop through each candidate QP solver.

    The QPs (``steps`` per problem, warm-started RTI, exactly what :class:`NmpcCbf` hands
    its solver) are recorded once, then each back end solves the same sequence in order
    (so warm starts carry over as in closed loop).

    :return: per solver ``qp_median_ms``, ``qp_p99_ms``, ``failed`` (count),
        ``max_du_error`` (largest thrust-step difference to DAQP [N]) and
        ``median_iterations``; or ``error`` when the back end cannot be built.
    """
    params = params if params is not None else VehicleParams()
    config = config if config is not None else NmpcConfig()
    problems = problems if problems is not None else representative_problems()
    nmpc = NmpcCbf(params, dataclass_replace(config, solver="daqp"))
    nmpc.record_qp = True
    model = QuadrotorModel(params)
    qps = []

    def record(k, x, xref, O, res):
        if nmpc.last_qp is not None and res.status is not NmpcStatus.FAILED:
            qps.append(nmpc.last_qp)

    for problem in problems:
        _closed_loop(nmpc, model, problem, steps, on_step=record)
    reference = []
    ref_backend = make_qp_backend("daqp", nmpc.nz, nmpc.nc, config.max_qp_iterations)
    for qp in qps:
        reference.append(ref_backend.solve(*qp)[0][: NU * nmpc.N])
    table = {}
    for name in solvers:
        try:
            backend = make_qp_backend(name, nmpc.nz, nmpc.nc, config.max_qp_iterations)
            times, errors, iters, failed = [], [], [], 0
            for qp, z_ref in zip(qps, reference):
                t0 = time.perf_counter()
                z, it, ok = backend.solve(*qp)
                times.append(time.perf_counter() - t0)
                if not ok:
                    failed += 1
                    continue
                iters.append(it)
                errors.append(float(np.abs(z[: NU * nmpc.N] - z_ref).max()))
            times = np.asarray(times) * 1e3
            table[name] = {
                "qp_median_ms": float(np.median(times)),
                "qp_p99_ms": float(np.percentile(times, 99)),
                "failed": failed,
                "n": len(qps),
                "max_du_error": max(errors) if errors else float("nan"),
                "median_iterations": float(np.median(iters)) if iters else float("nan"),
            }
        except Exception as exc:  # a candidate that cannot run is a table row, not a crash
            table[name] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[-1][:200]}"}
    return table


def _run_scenario(nmpc, model, params, motor_lag, x0, speed, seconds, obstacles=None, yaw=0.0, hold=False):
    """``(states (n, 13), metrics)`` of one closed loop of :func:`closed_loop_metrics`:
    the NMPC at 50 Hz, the plant at 400 Hz (with the motor lag when ``motor_lag``)."""
    problem = BenchProblem("m", x0, speed=speed, yaw=yaw, obstacles_RO=obstacles, hold_position=hold)
    nmpc.reset()
    x, f = x0.copy(), nmpc.u_hover.copy()
    p_start = x[P_RB].copy()
    log = []
    for _ in range(int(round(seconds / 0.02))):
        res = nmpc.solve(x, reference_trajectory(nmpc, x, problem, p_start), obstacles)
        for _ in range(8):
            f = motor_lag_step(f, res.u0, 1 / 400, params.motor_time_constant) if motor_lag else res.u0
            x = model.step(x, f, 1 / 400)
        if not np.all(np.isfinite(x)):
            break
        log.append((x.copy(), res.status))
    X = np.array([entry[0] for entry in log])
    failed = sum(entry[1] is NmpcStatus.FAILED for entry in log)
    dmin = (
        float(np.min(np.linalg.norm(X[:, None, P_RB] - obstacles[None], axis=2)))
        if obstacles is not None
        else float("inf")
    )
    return X, {"failed": failed, "max_rate": float(np.abs(X[:, OMEGA_B]).max()), "min_distance": dmin}


def _log_times(X: np.ndarray) -> np.ndarray:
    """Time [s] of each logged state of :func:`_run_scenario` (one per 50 Hz step)."""
    return 0.02 * (np.arange(len(X)) + 1)


def _step_response(run) -> dict:
    """The ``step`` scenario of :func:`closed_loop_metrics`."""
    X, m = run(_start_state(), 2.0, 3.0)
    vx = X[:, 3]
    late = np.nonzero(np.abs(vx - 2.0) > 0.1)[0]
    pitch = [math.degrees(quat_to_euler(q)[1]) for q in X[:, Q_RB]]
    return {
        **m,
        "overshoot": float(vx.max() - 2.0),
        "final_speed": float(vx[-1]),
        "settle_s": float(_log_times(X)[late[-1]]) if late.size else 0.0,
        "max_pitch_deg": float(np.max(np.abs(pitch))),
    }


def _worst_corridor(run, seeds: int) -> dict:
    """The ``corridor_8ms`` scenario of :func:`closed_loop_metrics` over ``seeds`` seeds."""
    worst = {"failed": 0, "max_rate": 0.0, "min_distance": float("inf")}
    for seed in range(seeds):
        obstacles = _corridor(np.random.default_rng(seed), 10, side_min=0.7)
        m = run(_start_state(8.0), 8.0, 1.5, obstacles)[1]
        worst = {
            "failed": worst["failed"] + m["failed"],
            "max_rate": max(worst["max_rate"], m["max_rate"]),
            "min_distance": min(worst["min_distance"], m["min_distance"]),
        }
    return worst


def _yaw_step(run) -> dict:
    """The ``yaw_step`` scenario of :func:`closed_loop_metrics`."""
    X, m = run(_start_state(), 0.0, 2.0, yaw=math.pi / 2, hold=True)
    yaw_err = np.abs([quat_to_euler(q)[2] - math.pi / 2 for q in X[:, Q_RB]])
    late = np.nonzero(yaw_err > math.radians(5.0))[0]
    return {**m, "settle_s": float(_log_times(X)[late[-1]]) if late.size else 0.0}


def closed_loop_metrics(
    config: NmpcConfig | None = None,
    params: VehicleParams | None = None,
    motor_lag: bool = True,
    corridor_seeds: int = 4,
) -> dict[str, dict]:
    """Closed-loop quality of one configuration (used to choose the time grid).

    The plant is the nominal model plus the simulator's first-order motor lag
    (``motor_lag``), 400 Hz, the NMPC at 50 Hz.  Scenarios:

    * ``step``: hover to a 2 m/s forward reference, 3 s: ``overshoot`` [m/s],
      ``settle_s`` (last time ``|v_x - 2| > 0.1``), ``max_pitch_deg``.
    * ``wall``: 2 m/s at 10 points on a wall 3 m ahead, 4 s: ``min_distance`` [m].
    * ``corridor_8ms``: 8 m/s through 10 points 2-6 m ahead, 0.7-2 m beside the path,
      ``corridor_seeds`` seeds, 1.5 s: worst ``min_distance``.
    * ``yaw_step``: 90 degree turn at hover, 2 s: ``settle_s`` (last error > 5 degrees).

    Each entry also has ``failed`` solves and ``max_rate`` (largest ``|omega_B|`` [rad/s]).
    """
    params = params if params is not None else VehicleParams()
    nmpc = NmpcCbf(params, config if config is not None else NmpcConfig())
    run = partial(_run_scenario, nmpc, QuadrotorModel(params), params, motor_lag)
    wall = np.array([[3.0, y, z] for y in np.linspace(-1.0, 1.0, 5) for z in (0.8, 1.2)])
    return {
        "step": _step_response(run),
        "wall": run(_start_state(2.0), 2.0, 4.0, wall)[1],
        "corridor_8ms": _worst_corridor(run, corridor_seeds),
        "yaw_step": _yaw_step(run),
    }

"""Dense QP back ends of the NMPC: ``min 0.5 z'Pz + q'z  s.t.  lbz <= z <= ubz,  C z >= lbc``.

Each back end keeps its own warm start between calls (``reset()`` drops it) and answers
``solve(P, q, C, lbc, lbz, ubz) -> (z, iterations, ok)``; a failed solve is ``ok=False``,
never an exception of its own.  Rows that must not bind (padding obstacle points) are zero
rows with the bound ``-QP_INF``.  Which solver, and why DAQP by default:
``NMPC_SOLVERS.md``.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np

__all__ = ["QP_SOLVERS", "QP_INF", "make_qp_backend"]

#: QP back ends (all on the condensed dense QP), from their PyPI packages.
#: ``"casadi:<plugin>"`` uses CasADi's ``conic`` interface with that plugin (``qpoases``,
#: ``daqp``, ``proxqp``, ``piqp``, ``osqp``, ``qrqp``; see NMPC_SOLVERS.md).
QP_SOLVERS = ("daqp", "piqp", "osqp")

#: DAQP's infinity: a bound at or beyond it is no bound.
QP_INF = 1e30

_DAQP_OPTIMAL = (1, 2)  # DAQP exit flags: optimal, soft-optimal
_DAQP_ACTIVE, _DAQP_ACTIVE_LOWER = 1, 3  # DAQP constraint senses: ACTIVE, ACTIVE | LOWER
_MULTIPLIER_TOL = 1e-9  # |lambda| above this marks a constraint active in the warm start
_OSQP_SOLVED = (1, 2)  # OSQP status_val: solved, solved inaccurate
_OSQP_EPS = 1e-5  # OSQP absolute and relative tolerances
_OSQP_ITERATION_FACTOR = 20  # OSQP iterations per allowed active-set iteration (first order)
_QPOASES_NWSR_FACTOR = 5  # qpOASES working-set recalculations per allowed iteration
_STRUCTURAL_ZERO = 1e-300  # keeps a zero entry in the sparse pattern


def _finite_inactive_rows(lbc: np.ndarray) -> np.ndarray:
    """Inactive rows are zero rows with bound ``-QP_INF``; give them the harmless finite
    bound -1 (``0 >= -1``) for solvers that dislike two infinite bounds."""
    return np.where(lbc <= -0.5 * QP_INF, -1.0, lbc)


class _DaqpBackend:
    def __init__(self, nz: int, nc: int, max_iter: int):
        import daqp

        self._solve = daqp.solve
        self._max_iter = max_iter
        self._nz, self._nc = nz, nc
        self._bu = np.empty(nz + nc)
        self._bl = np.empty(nz + nc)
        self._sense = np.zeros(nz + nc, dtype=np.int32)
        self._lam: np.ndarray | None = None

    def reset(self):
        self._lam = None

    def solve(self, P, q, C, lbc, lbz, ubz):
        nz = self._nz
        self._bu[:nz] = ubz
        self._bu[nz:] = QP_INF
        self._bl[:nz] = lbz
        self._bl[nz:] = lbc
        self._sense[:] = 0
        if self._lam is not None:
            # Previous active set as warm start: ACTIVE (1), plus LOWER (2) where the
            # multiplier is negative (DAQP's sign convention for a lower bound).
            self._sense[self._lam > _MULTIPLIER_TOL] = _DAQP_ACTIVE
            self._sense[self._lam < -_MULTIPLIER_TOL] = _DAQP_ACTIVE_LOWER
        x, _, flag, info = self._solve(P, q, C, self._bu, self._bl, self._sense, iter_limit=self._max_iter)
        ok = flag in _DAQP_OPTIMAL
        self._lam = np.asarray(info["lam"]).copy() if ok else None
        return np.asarray(x), int(info["iterations"]), ok


class _PiqpBackend:
    def __init__(self, nz: int, nc: int, max_iter: int):
        import piqp

        self._piqp = piqp
        self._nz, self._nc = nz, nc
        self._max_iter = max_iter
        self._solver = None

    def reset(self):
        self._solver = None

    def solve(self, P, q, C, lbc, lbz, ubz):
        piqp = self._piqp
        h_u = np.full(self._nc, np.inf)
        lbc = _finite_inactive_rows(lbc)
        if self._solver is None:
            s = piqp.DenseSolver()
            s.settings.verbose = False
            s.settings.max_iter = self._max_iter
            s.setup(P, q, None, None, C, lbc, h_u, lbz, ubz)
            self._solver = s
        else:
            self._solver.update(P=P, c=q, G=C, h_l=lbc, h_u=h_u, x_l=lbz, x_u=ubz)
        status = self._solver.solve()
        ok = status == piqp.PIQP_SOLVED
        info = self._solver.result.info
        return np.asarray(self._solver.result.x).copy(), int(info.iter), ok


class _OsqpBackend:
    def __init__(self, nz: int, nc: int, max_iter: int):
        import osqp
        import scipy.sparse as sp

        self._osqp, self._sp = osqp, sp
        self._nz, self._nc = nz, nc
        self._max_iter = max_iter
        self._solver = None

    def reset(self):
        self._solver = None

    def _csc(self, P, C):
        sp = self._sp
        # Dense patterns (explicit zeros kept) so updates never change the sparsity.
        Pu = np.triu(P) + np.triu(np.full_like(P, _STRUCTURAL_ZERO))
        Pc = sp.csc_matrix(Pu)
        Afull = np.vstack([np.eye(self._nz), C])
        Ac = sp.csc_matrix(Afull + np.where(Afull == 0, _STRUCTURAL_ZERO, 0))
        return Pc, Ac

    def solve(self, P, q, C, lbc, lbz, ubz):
        l = np.concatenate([lbz, lbc])
        u = np.concatenate([ubz, np.full(self._nc, np.inf)])
        Pc, Ac = self._csc(P, C)
        if self._solver is None:
            s = self._osqp.OSQP()
            s.setup(
                Pc,
                q,
                Ac,
                l,
                u,
                verbose=False,
                max_iter=self._max_iter * _OSQP_ITERATION_FACTOR,
                eps_abs=_OSQP_EPS,
                eps_rel=_OSQP_EPS,
                polishing=True,
                warm_starting=True,
            )
            self._solver = s
        else:
            self._solver.update(Px=Pc.data, Ax=Ac.data, q=q, l=l, u=u)
        res = self._solver.solve()
        ok = res.info.status_val in _OSQP_SOLVED
        return np.asarray(res.x).copy(), int(res.info.iter), ok


class _CasadiConicBackend:
    def __init__(self, nz: int, nc: int, max_iter: int, plugin: str):
        self._nz, self._nc = nz, nc
        H = ca.Sparsity.dense(nz, nz)
        A = ca.Sparsity.dense(nc, nz)
        opts = {"error_on_fail": False, "verbose": False}
        plugin_opts = {
            "qrqp": {"print_iter": False, "print_header": False, "max_iter": max_iter},
            "qpoases": {"printLevel": "none", "nWSR": max_iter * _QPOASES_NWSR_FACTOR},
            "osqp": {"osqp": {"verbose": False, "max_iter": max_iter * _OSQP_ITERATION_FACTOR}},
            "hpipm": {"hpipm": {"iter_max": max_iter}},
            "proxqp": {"proxqp": {"max_iter": max_iter}},
            "daqp": {"daqp": {"iter_limit": max_iter}},
            "piqp": {"piqp": {"max_iter": max_iter}},
        }
        opts.update(plugin_opts.get(plugin, {}))
        self._solver = ca.conic("nmpc_qp", plugin, {"h": H, "a": A}, opts)
        self._x0 = None

    def reset(self):
        self._x0 = None

    def solve(self, P, q, C, lbc, lbz, ubz):
        args = dict(h=P, g=q, a=C, lba=_finite_inactive_rows(lbc), uba=np.full(self._nc, np.inf), lbx=lbz, ubx=ubz)
        if self._x0 is not None:
            args["x0"] = self._x0
        sol = self._solver(**args)
        stats = self._solver.stats()
        ok = bool(stats.get("success", False))
        x = np.asarray(sol["x"]).ravel()
        self._x0 = x if ok else None
        return x, int(stats.get("iter_count", stats.get("n_call_solver", 0)) or 0), ok


def make_qp_backend(name: str, nz: int, nc: int, max_iterations: int):
    """A dense QP back end: ``backend.solve(P, q, C, lbc, lbz, ubz) -> (z, iterations, ok)``
    for ``min 0.5 z'Pz + q'z  s.t.  lbz <= z <= ubz,  C z >= lbc``; ``backend.reset()``
    drops its warm start.  ``name`` is one of :data:`QP_SOLVERS` or ``"casadi:<plugin>"``
    (:attr:`controllers.hunt.nmpc.NmpcConfig.solver`)."""
    if name == "daqp":
        try:
            return _DaqpBackend(nz, nc, max_iterations)
        except ImportError:
            # The same solver ships inside casadi, behind a much slower call interface.
            warnings.warn("the daqp package is missing (pip install daqp); using casadi:daqp", stacklevel=2)
            return _CasadiConicBackend(nz, nc, max_iterations, "daqp")
    if name == "piqp":
        return _PiqpBackend(nz, nc, max_iterations)
    if name == "osqp":
        return _OsqpBackend(nz, nc, max_iterations)
    return _CasadiConicBackend(nz, nc, max_iterations, name.split(":", 1)[1])

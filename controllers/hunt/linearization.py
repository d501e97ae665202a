"""The NMPC's linearisation: stage end points, Jacobians and CBF rows of the multiple-shooting
problem at a trajectory, as one CasADi function built once and compiled once
(:mod:`controllers.hunt.codegen`).

:class:`NmpcLinearization` owns the function, its flat input/output layout and its
evaluation; :class:`controllers.hunt.nmpc.NmpcCbf` calls it once per SQP iteration.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from controllers.hunt import model as qmodel
from controllers.hunt.codegen import CompiledFunction, load_function
from controllers.hunt.model import NU, NX
from hunt_env.vehicle import VehicleParams

if TYPE_CHECKING:
    from controllers.hunt.nmpc import NmpcConfig

__all__ = ["build_linearization", "NmpcLinearization"]

_CEIL_TOL = 1e-9  # an interval within this many steps of a multiple takes no extra RK4 step


def build_linearization(params: VehicleParams, cfg: NmpcConfig) -> ca.Function:
    """``lin(z) -> out``, flat in and out so the compiled call is one buffer each.

    ``z = [vec X (13 x N+1), vec U (4 x N), vec O (3 x K)]`` (column-major, i.e. numpy
    ``X`` of shape (N+1, 13) row-major).  ``out`` is, in numpy row-major terms:
    ``F (N,13)`` the stage end points ``f_j(x_j, u_j)``, ``A (N,13,13)``, ``B (N,13,4)``,
    ``psi (N,K)``, ``Px (N,K,13)``, ``Pu (N,K,4)`` (``d psi / d x``, ``d psi / d u``).

    Interval ``j`` (length ``dt_j`` of ``cfg.time_grid_s``) takes ``m_j = ceil(dt_j /
    integration_step_s)`` RK4 steps of one SX function (step plus exact Jacobians); an MX
    wrapper chains them (``A = A_m ... A_1``, ``B = A_m (... B_1) + B_m``), so the
    generated C holds the step once and compiles in seconds whatever the grid.
    """
    N, K = cfg.n_intervals, cfg.n_obstacles
    dt_s, integration_step_s = cfg.time_grid_s, cfg.integration_step_s
    rk4 = qmodel.discrete_dynamics_sensitivities(params, 1)
    cbf = qmodel.cbf_linearization(params, K)
    X = ca.MX.sym("X", NX, N + 1)
    U = ca.MX.sym("U", NU, N)
    O = ca.MX.sym("O", 3, K)
    cols = [[] for _ in range(6)]
    for j in range(N):
        xj, uj = X[:, j], U[:, j]
        sub = max(1, int(math.ceil(dt_s[j] / integration_step_s - _CEIL_TOL)))
        h = float(dt_s[j]) / sub
        xk, A, B = rk4(xj, uj, h)
        for _ in range(sub - 1):
            xk, Ai, Bi = rk4(xk, uj, h)
            A = ca.mtimes(Ai, A)
            B = ca.mtimes(Ai, B) + Bi
        psi, Px, Pu = cbf(xj, uj, O, cfg.r_safe, cfg.cbf_rate)
        for col, val in zip(cols, (xk, A.T, B.T, psi, Px.T, Pu.T)):
            col.append(val)
    out = ca.vertcat(*[ca.vec(ca.horzcat(*col)) for col in cols])
    z = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(O))
    return ca.Function("hunt_nmpc_lin", [z], [out], ["z"], ["out"])


class NmpcLinearization:
    """:func:`build_linearization`, compiled when possible, with named views of its output.

    :param params: vehicle parameters of the nominal model.
    :param cfg: the NMPC's :class:`~controllers.hunt.nmpc.NmpcConfig` (grid, K, CBF
        settings; ``codegen`` compiles with gcc, cached, when available, otherwise or when
        that fails the CasADi virtual machine evaluates the function).
    """

    def __init__(self, params: VehicleParams, cfg: NmpcConfig):
        fn = build_linearization(params, cfg)
        N, K = cfg.n_intervals, cfg.n_obstacles
        n_in, n_out = fn.size1_in(0), fn.size1_out(0)
        self._fn = load_function(fn, cfg.codegen)
        #: True when the linearisation runs as compiled C, False on the CasADi VM.
        self.compiled = isinstance(self._fn, CompiledFunction)
        o = 0
        self._views = {}
        for name, shape in (
            ("F", (N, NX)),
            ("A", (N, NX, NX)),
            ("B", (N, NX, NU)),
            ("psi", (N, K)),
            ("Px", (N, K, NX)),
            ("Pu", (N, K, NU)),
        ):
            size = int(np.prod(shape))
            self._views[name] = (slice(o, o + size), shape)
            o += size
        if o != n_out:
            raise RuntimeError("NMPC linearisation layout mismatch")
        self._in_X = slice(0, NX * (N + 1))
        self._in_U = slice(NX * (N + 1), NX * (N + 1) + NU * N)
        self._in_O = slice(NX * (N + 1) + NU * N, n_in)

    @property
    def out(self) -> np.ndarray:
        """The flat output buffer of the last call."""
        return self._fn.out

    def __call__(self, X: np.ndarray, U: np.ndarray, O: np.ndarray) -> dict[str, np.ndarray]:
        """``F, A, B, psi, Px, Pu`` (views of :attr:`out`) at states X (N+1,13), inputs
        U (N,4) and K points O (K,3)."""
        fn = self._fn
        fn.inp[self._in_X] = X.ravel()
        fn.inp[self._in_U] = U.ravel()
        fn.inp[self._in_O] = O.ravel()
        out = fn()
        return {name: out[s].reshape(shape) for name, (s, shape) in self._views.items()}

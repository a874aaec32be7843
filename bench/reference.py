"""Solution quality: first moves against tightly converged reference solutions.

* NMPC: IPOPT at tol 1e-12 (``NMPC(..., solver='ipopt', time_limited=False)``), cold-started on every
  problem, is the reference; the NMPC's first move must match it within
  :data:`U0_TOLERANCE` on every benchmark problem, a fallback being a failure.
* LMPC: the same QP restated from SPEC section 3 with the linear model in CasADi
  and solved exactly by qpOASES (dense active set), cold-started, is the
  reference of the LMPC (independent of lmpc.py's OSQP formulation and scaling).
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from bench.problems import Problem
from bench.timing import SolveRecord, solve_sequence
from tank_mpc.base import RecedingHorizonController
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_plant.model import LinearModel, TankParameters, linearise

#: Allowed deviation of a first move from its reference [m^3/s].
U0_TOLERANCE = 1e-6


def nmpc_reference(params: TankParameters, settings: MPCSettings) -> NMPC:
    """The tightly converged IPOPT reference of the NMPC."""
    return NMPC(params, settings.replace(nmpc_tol=1e-12, nmpc_max_iter=3000), solver="ipopt", time_limited=False)


class LinearQPReference(RecedingHorizonController):
    """The LMPC's problem (SPEC section 3, linear design model, absolute levels and
    inputs, soft level bounds with one slack per stage) solved by qpOASES."""

    name = "lmpc-reference"

    def __init__(self, params: TankParameters, settings: MPCSettings) -> None:
        super().__init__(params, settings)
        self.model = m = linearise(params)
        N, st = settings.N, settings
        u, x, s = ca.SX.sym("u", N), ca.SX.sym("x", N), ca.SX.sym("s", N)
        x0, u_prev, d, r = ca.SX.sym("x0"), ca.SX.sym("u_prev"), ca.SX.sym("d"), ca.SX.sym("r", N)
        xs, us = ca.vertcat(x0, x), ca.vertcat(u_prev, u)
        cost, g = 0, []
        for k in range(N):
            cost += st.Q_x * (xs[k] - r[k]) ** 2 + st.Q_u * (us[k + 1] - us[k]) ** 2
            cost += st.rho_1 * s[k] + st.rho_2 * s[k] ** 2
            g += [x[k] - m.h_L - m.step(xs[k] - m.h_L, u[k] - m.q_L, d), us[k + 1] - us[k], x[k] + s[k], x[k] - s[k]]
        qp = {"x": ca.vertcat(u, x, s), "p": ca.vertcat(x0, u_prev, d, r), "f": cost, "g": ca.vertcat(*g)}
        inf = np.inf
        self._lbg = np.tile([0.0, st.dq_min, st.h_min, -inf], N)
        self._ubg = np.tile([0.0, st.dq_max, inf, st.h_max], N)
        self._lbx = np.concatenate((np.full(N, params.q_min), np.full(N, -inf), np.zeros(N)))
        self._ubx = np.concatenate((np.full(N, params.q_max), np.full(N, inf), np.full(N, inf)))
        self._qp = ca.qpsol("lmpc_reference", "qpoases", qp, {"printLevel": "none", "error_on_fail": False})

    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        m: LinearModel = self.model
        levels = [x0]
        for u_k in inputs:
            levels.append(m.h_L + m.step(levels[-1] - m.h_L, float(u_k) - m.q_L, d))
        return np.array(levels)

    def _reset_solver(self) -> None:
        pass  # always solved from scratch

    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        N = self.N
        start = time.perf_counter()
        sol = self._qp(p=np.concatenate(([x0, u_prev, d], r)), lbx=self._lbx, ubx=self._ubx,
                       lbg=self._lbg, ubg=self._ubg)
        solve_time = time.perf_counter() - start
        stats = self._qp.stats()
        w = np.asarray(sol["x"], dtype=float).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        return self._result(w[:N], np.concatenate(([x0], w[N:2 * N])), u_prev, success=ok,
                            status="optimal" if ok else "failed", solver_status=str(stats.get("return_status", "")),
                            iterations=int(stats.get("iter_count", 0)), cost=float(sol["f"]), solve_time=solve_time)


def lmpc_reference(params: TankParameters, settings: MPCSettings) -> LinearQPReference:
    """The exact (active-set) reference of the LMPC."""
    return LinearQPReference(params, settings)


def reference_record(reference: Any, problems: Sequence[Problem]) -> SolveRecord:
    """The reference solved cold on every problem."""
    return solve_sequence(reference, problems, cold=True)


def deviation(record: SolveRecord, reference: SolveRecord, tolerance: float = U0_TOLERANCE) -> dict[str, Any]:
    """Max |u0 - u0_ref| and the count of problems off by more than ``tolerance``
    or not solved (fallbacks), wherever the reference solved; ``record`` may hold
    several passes over the reference's problems (its length a multiple of theirs)."""
    passes = len(record.u0) // len(reference.u0)
    ref_u0 = np.tile(reference.u0, passes)
    solved = np.tile(reference.success, passes)
    dev = np.abs(np.asarray(record.u0) - ref_u0)[solved]
    failed = ~np.asarray(record.success)[solved]
    return {
        "n": int(dev.size), "max_abs_u0_deviation": float(dev.max()) if dev.size else float("nan"),
        "tolerance": tolerance, "violations": int(np.count_nonzero((dev > tolerance) | failed)),
        "failures": int(failed.sum()), "reference_failures": reference.failures,
    }

r"""Nonlinear MPC on the Euler design model, built once with CasADi.

Multiple shooting: the decision variables are w = (u_0, x_1, s_1, ..., u_{N-1},
x_N, s_N) with the dynamics x_{k+1} = euler_step(x_k, u_k, d) as equality
constraints, interleaved per stage so the KKT matrices stay banded. The
parameters p = (x_0, u_{-1}, d, r_0..r_{N-1}) change each sample; the NLP is
never rebuilt. The default solver is CasADi's SQP method with exact Hessian and
qpOASES for the QPs, warm-started each sample from the previous primal-dual
solution shifted by one stage (a few SQP iterations suffice); IPOPT is the
alternative and the tightly converged reference of the tests and benchmark.
The design model floors the level inside sqrt and A(h)
(:data:`tank_plant.model.DESIGN_LEVEL_FLOOR`), so no iterate ever evaluates the
square root of a negative level.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_plant.model import TankParameters, euler_step

#: Solvers that :class:`NMPC` can be built with.
SOLVERS = ("sqp", "ipopt")


@contextlib.contextmanager
def _licence_banner_silenced() -> Iterator[None]:
    """qpOASES prints its licence banner on stdout (C level) whenever a solver is built;
    keep it out of the output of the nodes and scripts."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class NMPC(RecedingHorizonController):
    """Nonlinear MPC (see the module docstring)."""

    name = "nmpc"

    def __init__(self, params: TankParameters, settings: MPCSettings, solver: str = "sqp") -> None:
        super().__init__(params, settings)
        if solver not in SOLVERS:
            raise ValueError(f"NMPC solver must be one of {SOLVERS}, got {solver!r}")
        self.solver_name = solver
        N = settings.N
        u, x, s = ca.SX.sym("u", N), ca.SX.sym("x", N), ca.SX.sym("s", N)
        x0, u_prev, d, r = ca.SX.sym("x0"), ca.SX.sym("u_prev"), ca.SX.sym("d"), ca.SX.sym("r", N)
        xs = ca.vertcat(x0, x)  # x_0..x_N
        us = ca.vertcat(u_prev, u)  # u_{-1}..u_{N-1}
        cost = 0
        g = []
        for k in range(N):
            cost += settings.Q_x * (xs[k] - r[k]) ** 2 + settings.Q_u * (us[k + 1] - us[k]) ** 2
            cost += settings.rho_1 * s[k] + settings.rho_2 * s[k] ** 2
            g += [x[k] - euler_step(xs[k], u[k], d, params),  # = 0
                  us[k + 1] - us[k],  # in [dq_min, dq_max]
                  x[k] + s[k],  # >= h_min
                  x[k] - s[k]]  # <= h_max
        w = ca.vertcat(*[ca.vertcat(u[k], x[k], s[k]) for k in range(N)])
        nlp = {"x": w, "p": ca.vertcat(x0, u_prev, d, r), "f": cost, "g": ca.vertcat(*g)}
        inf = np.inf
        self._lbg = np.tile([0.0, settings.dq_min, settings.h_min, -inf], N)
        self._ubg = np.tile([0.0, settings.dq_max, inf, settings.h_max], N)
        self._lbw = np.tile([params.q_min, -inf, 0.0], N)
        self._ubw = np.tile([params.q_max, inf, inf], N)
        self._nlp = nlp
        self._build_solver()
        self._warm: dict[str, np.ndarray] | None = None

    def _build_solver(self) -> None:
        # A fresh solver also means fresh QP-solver memory: CasADi's qpOASES interface
        # hot-starts every QP from the last one, and after a failed QP that state stays
        # broken, so every later solve failed too, even after reset().
        plugin = "ipopt" if self.solver_name == "ipopt" else "sqpmethod"
        with _licence_banner_silenced():
            self._solver = ca.nlpsol("nmpc", plugin, self._nlp, self._solver_options(self.solver_name, self.settings))

    @staticmethod
    def _solver_options(solver: str, settings: MPCSettings) -> dict[str, Any]:
        if solver == "ipopt":
            return {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": settings.nmpc_tol, "ipopt.max_iter": settings.nmpc_max_iter,
                "ipopt.bound_relax_factor": 0.0, "ipopt.mu_strategy": "adaptive",
            }
        return {
            "qpsol": "qpoases", "qpsol_options": {"printLevel": "none", "error_on_fail": False},
            "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
            "max_iter": settings.nmpc_max_iter, "tol_pr": settings.nmpc_tol, "tol_du": settings.nmpc_tol,
            "min_step_size": 1e-14, "error_on_fail": False,
        }

    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        levels = [x0]
        for u_k in inputs:
            levels.append(float(euler_step(levels[-1], float(u_k), d, self.params)))
        return np.array(levels)

    def _reset_solver(self) -> None:
        self._warm = None
        self._build_solver()

    @staticmethod
    def _shift(v: np.ndarray, block: int) -> np.ndarray:
        return np.concatenate((v[block:], v[-block:]))

    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        N = self.N
        if self._warm is None:
            # Cold start: hold the input and the level, slacks at 0 with the multiplier of
            # their active bound s >= 0 (-rho_1), so a point that is already optimal is
            # recognised at once.
            args = {"x0": np.tile([u_prev, x0, 0.0], N),
                    "lam_x0": np.tile([0.0, 0.0, -self.settings.rho_1], N)}
        else:
            args = {"x0": self._shift(self._warm["x"], 3), "lam_g0": self._shift(self._warm["lam_g"], 4),
                    "lam_x0": self._shift(self._warm["lam_x"], 3)}
        start = time.perf_counter()
        try:
            sol = self._solver(p=np.concatenate(([x0, u_prev, d], r)), lbx=self._lbw, ubx=self._ubw,
                               lbg=self._lbg, ubg=self._ubg, **args)
            error = ""
        except RuntimeError as exc:  # e.g. an evaluation error raised inside CasADi
            sol, error = None, f"exception: {exc}"
        solve_time = time.perf_counter() - start
        try:
            stats = self._solver.stats()
        except RuntimeError:  # CasADi cannot report a status it never set
            stats = {}
        info = dict(solver_status=str(stats.get("return_status", error or "no status")),
                    iterations=int(stats.get("iter_count", 0)), solve_time=solve_time)
        w = None if sol is None else np.asarray(sol["x"], dtype=float).ravel()
        if w is None or not stats.get("success", False) or not np.all(np.isfinite(w)):
            return MPCSolution(u=u_prev, success=False, status="failed", cost=float("nan"),
                               levels=np.array([]), inputs=np.array([]), **info)
        self._warm = {key: np.asarray(sol[key], dtype=float).ravel() for key in ("x", "lam_g", "lam_x")}
        levels = np.concatenate(([x0], w[1::3]))
        return self._result(w[0::3], levels, u_prev, success=True, status="optimal",
                            cost=float(sol["f"]), **info)

r"""Nonlinear MPC on the Euler design model, built once with CasADi.

Multiple shooting: the decision variables are w = (u_0, x_1, s_1, ..., u_{N-1},
x_N, s_N) with the dynamics x_{k+1} = euler_step(x_k, u_k, d) as equality
constraints, interleaved per stage so the KKT matrices stay banded. The
parameters p = (x_0, u_{-1}, d, r_0..r_{N-1}) change each sample; the NLP is
never rebuilt. The default solver is CasADi's SQP method with exact Hessian and
qpOASES for the QPs, warm-started each sample from the previous primal-dual
solution shifted by one stage (a few SQP iterations suffice); IPOPT is the
alternative and the tightly converged reference of the tests and benchmark.
qpOASES is dense, so the cost of ``sqp`` grows about with N^3 (N > 20 gets slow).
``fatrop`` is the structure-exploiting alternative for long horizons (Riccati
recursion, cost about linear in N): it needs the NLP in optimal-control form,
stage k holding the controls (u_k, s_{k+1}) and the next state (x_{k+1},
v_{k+1}) with v a copy of the previous input, so that the rate bound and the
soft level bounds (written on the predicted level f(x_k, u_k, d)) are
constraints of one stage; it is warm-started from the shifted primal solution
with a small initial barrier parameter.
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
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_plant.model import TankParameters, euler_step

#: Solvers that :class:`NMPC` can be built with.
SOLVERS = ("sqp", "fatrop", "ipopt")
#: The CasADi nlpsol plugin of each solver.
PLUGINS = {"sqp": "sqpmethod", "fatrop": "fatrop", "ipopt": "ipopt"}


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


@dataclass(frozen=True)
class _Formulation:
    """An NLP with its bounds and the per-stage layout of w (``stage`` variables, ``rows``
    constraints a stage; ``u``, ``x``, ``s``, ``v``: offsets of u_k, x_{k+1}, s_{k+1} and
    the previous-input copy v_{k+1} in a stage, ``v`` None if there is none)."""

    nlp: dict[str, Any]
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    stage: int
    rows: int
    u: int
    x: int
    s: int
    v: int | None = None

    def stage_tile(self, N: int, u: float, x: float, s: float) -> np.ndarray:
        """A vector over w with these values in every stage (v takes u)."""
        block = np.zeros(self.stage)
        block[[self.u, self.x, self.s]] = u, x, s
        if self.v is not None:
            block[self.v] = u
        return np.tile(block, N)


def _symbols(N: int) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    return ca.SX.sym("x0"), ca.SX.sym("u_prev"), ca.SX.sym("d"), ca.SX.sym("r", N)


def _interleaved(params: TankParameters, settings: MPCSettings) -> _Formulation:
    """w = (u_k, x_{k+1}, s_{k+1})_k, constraints (dynamics, rate, level >=, level <=)_k."""
    N = settings.N
    u, x, s = ca.SX.sym("u", N), ca.SX.sym("x", N), ca.SX.sym("s", N)
    x0, u_prev, d, r = _symbols(N)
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
    inf = np.inf
    return _Formulation(
        {"x": w, "p": ca.vertcat(x0, u_prev, d, r), "f": cost, "g": ca.vertcat(*g)},
        lbw=np.tile([params.q_min, -inf, 0.0], N), ubw=np.tile([params.q_max, inf, inf], N),
        lbg=np.tile([0.0, settings.dq_min, settings.h_min, -inf], N),
        ubg=np.tile([0.0, settings.dq_max, inf, settings.h_max], N), stage=3, rows=4, u=0, x=1, s=2)


def _optimal_control_form(params: TankParameters, settings: MPCSettings) -> _Formulation:
    """w = (u_k, s_{k+1}, x_{k+1}, v_{k+1})_k, constraints (x_{k+1} - f, v_{k+1} - u_k,
    u_k - v_k, f + s_{k+1}, f - s_{k+1})_k with f = euler_step(x_k, u_k, d), v_0 = u_{-1}:
    stage 0 has no state, every other stage the state (x_k, v_k), the controls
    (u_k, s_{k+1}) and 3 stage constraints, as fatrop's structure options say."""
    N = settings.N
    x0, u_prev, d, r = _symbols(N)
    x, v = x0, u_prev
    cost = 0
    w, g = [], []
    for k in range(N):
        u, s, x_next, v_next = (ca.SX.sym(f"{name}_{k}") for name in ("u", "s", "x", "v"))
        f = euler_step(x, u, d, params)
        cost += settings.Q_x * (x - r[k]) ** 2 + settings.Q_u * (u - v) ** 2
        cost += settings.rho_1 * s + settings.rho_2 * s ** 2
        w += [u, s, x_next, v_next]
        g += [x_next - f, v_next - u, u - v, f + s, f - s]
        x, v = x_next, v_next
    inf = np.inf
    return _Formulation(
        {"x": ca.vertcat(*w), "p": ca.vertcat(x0, u_prev, d, r), "f": cost, "g": ca.vertcat(*g)},
        lbw=np.tile([params.q_min, 0.0, -inf, -inf], N), ubw=np.tile([params.q_max, inf, inf, inf], N),
        lbg=np.tile([0.0, 0.0, settings.dq_min, settings.h_min, -inf], N),
        ubg=np.tile([0.0, 0.0, settings.dq_max, inf, settings.h_max], N), stage=4, rows=5, u=0, x=2, s=1, v=3)


class NMPC(RecedingHorizonController):
    """Nonlinear MPC (see the module docstring)."""

    name = "nmpc"

    def __init__(self, params: TankParameters, settings: MPCSettings, solver: str = "sqp") -> None:
        super().__init__(params, settings)
        if solver not in SOLVERS:
            raise ValueError(f"NMPC solver must be one of {SOLVERS}, got {solver!r}")
        self.solver_name = solver
        build = _optimal_control_form if solver == "fatrop" else _interleaved
        self._form = build(params, settings)
        self._build_solver()
        self._warm: dict[str, np.ndarray] | None = None

    def _build_solver(self) -> None:
        # A fresh solver also means fresh QP-solver memory: CasADi's qpOASES interface
        # hot-starts every QP from the last one, and after a failed QP that state stays
        # broken, so every later solve failed too, even after reset().
        with _licence_banner_silenced():
            self._solver = ca.nlpsol("nmpc", PLUGINS[self.solver_name], self._form.nlp,
                                     self._solver_options(self.solver_name, self.settings))

    @staticmethod
    def _solver_options(solver: str, settings: MPCSettings) -> dict[str, Any]:
        if solver == "ipopt":
            return {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": settings.nmpc_tol, "ipopt.max_iter": settings.nmpc_max_iter,
                "ipopt.bound_relax_factor": 0.0, "ipopt.mu_strategy": "adaptive",
            }
        if solver == "fatrop":
            N = settings.N
            return {
                "structure_detection": "manual", "N": N, "nx": [0] + [2] * N, "nu": [2] * N + [0],
                "ng": [3] * N + [0], "print_time": False, "error_on_fail": False,
                # A small initial barrier and bound push keep the iterates near the warm
                # start: 4-7 iterations a sample instead of 12-20.
                "fatrop": {"print_level": 0, "tol": settings.nmpc_tol, "max_iter": settings.nmpc_max_iter,
                           "mu_init": 1e-6, "bound_push": 1e-8, "bound_frac": 1e-8},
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
        N, form = self.N, self._form
        if self._warm is None:
            # Cold start: hold the input and the level, slacks at 0 with the multiplier of
            # their active bound s >= 0 (-rho_1), so a point that is already optimal is
            # recognised at once.
            args = {"x0": form.stage_tile(N, u_prev, x0, 0.0),
                    "lam_x0": form.stage_tile(N, 0.0, 0.0, -self.settings.rho_1)}
        else:
            args = {"x0": self._shift(self._warm["x"], form.stage),
                    "lam_g0": self._shift(self._warm["lam_g"], form.rows),
                    "lam_x0": self._shift(self._warm["lam_x"], form.stage)}
        start = time.perf_counter()
        try:
            sol = self._solver(p=np.concatenate(([x0, u_prev, d], r)), lbx=form.lbw, ubx=form.ubw,
                               lbg=form.lbg, ubg=form.ubg, **args)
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
        levels = np.concatenate(([x0], w[form.x::form.stage]))
        return self._result(w[form.u::form.stage], levels, u_prev, success=True, status="optimal",
                            cost=float(sol["f"]), **info)

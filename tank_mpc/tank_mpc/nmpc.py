r"""Nonlinear MPC on the Euler design model, built once with CasADi.

**Design model.** The explicit Euler step of SPEC section 2 with the level floored
smoothly where Euler is unstable (:func:`design_step`, :func:`design_level`)::

    x+ = x + T_s*(u + d - k_v*sqrt(h(x)))/A(h(x))

h(x) = x for x >= 3/2*h_s, h(x) = h_s for x <= h_s/2, and the C1 quadratic blend
h_s + (x - h_s/2)^2/(2*h_s) between, with h_s = (T_s*k_v/(4*pi*R2^2))^2 (5.6 mm
for the paper's tank): above h_s the Euler map of the outflow is stable
(|dx+/dx| <= 1, as sqrt(h)*A(h) >= sqrt(h)*pi*R2^2 >= T_s*k_v/4); below it the slope of
sqrt grows without bound and the map flips a nearly empty tank between levels of
opposite sign. With the hard floor of :data:`tank_plant.model.DESIGN_LEVEL_FLOOR`
(1e-6 m) the NLP of a nearly empty tank had optima on the kink of the floor,
where no Newton-type solver converges (IPOPT stopped at its iteration limit on
4 % of random nearly empty states, the SQP and IPOPT returned different points);
with the smooth floor both converge on all of them to the same point. The model
is Euler's exactly above 3/2*h_s (8.4 mm).

**NLP.** Multiple shooting with the input scaled to [0, 1] (u = q_min +
q_span*v, q_span = q_max - q_min, so that all variables are O(1)),
w = (v_0, x_1, s_1, ..., v_{N-1}, x_N, s_N), interleaved per stage (banded KKT
matrices); the objective is :func:`tank_mpc.cost.horizon_cost` of the stage cost
:data:`tank_mpc.cost.STAGE_COST`; per stage the rows (x_{k+1} - x+(x_k, u_k, d) = 0,
dq_min <= u_k - u_{k-1} <= dq_max, x_{k+1} + s_{k+1} >= h_min, x_{k+1} - s_{k+1} <=
h_max); bounds 0 <= v_k <= 1, s_k >= 0. Every number enters as a parameter,
p = (x_0, u_{-1}, d, r_0..r_{N-1}, weights, tank, limits), so one NLP (and one
compiled library) serves any weights, bounds and tank: only N and the solver
limits shape it. Multiple shooting converged from every cold state tried where
single shooting (the levels eliminated) failed on 6-15 % of them.

**Solvers.** ``sqp`` (default): CasADi's SQP method with the exact Hessian and the
active-set QP solver qrqp, code-generated with the solver function around it
(cold-start guess, warm-start shift, KKT residuals) and compiled with the
machine's C compiler (:mod:`tank_mpc.compiled`, cached per user); until the
library is compiled (in a background thread, once per machine), or where there is
no compiler, the same function runs in-process. Cold start: the held input rolled
out through the design model, the slacks at the violation, the multipliers from
the adjoint recursion at that point, so a held input that is already optimal (a
steady state, a saturated fill) is recognised at once. Success is decided on the
returned point: constraint violation, Lagrangian gradient and complementarity all
within 10x ``nmpc.tolerance``. ``sqp`` serves horizons up to
:data:`SQP_MAX_HORIZON`; longer ones are served by ``fatrop``.
``fatrop``: structure-exploiting interior point (Riccati recursion, cost linear in
N) on the NLP in optimal-control form (stage k holds the controls (v_k, s_{k+1})
and the next state (x_{k+1}, c_{k+1}), c a copy of the previous input, so that the
rate bound and the soft level bounds on the predicted level are constraints of one
stage). ``ipopt``: the tightly converged reference of the tests and benchmark.

**Time budget.** Each solve must end within ``settings.time_budget(params)``
(``nmpc.time_budget``, default T_s/2). IPOPT stops itself (``max_wall_time``); for
sqp and fatrop the iteration limit is capped at construction so that the measured
time per iteration (of a cold solve at build time; for sqp that of the in-process
solver, slower than the compiled one) times the limit fits into half the budget.
A configuration that cannot run :data:`MIN_ITERATIONS` iterations within the
budget is refused (ValueError naming ``mpc.horizon`` and ``nmpc.solver``). A cut-off
solve fails, and the fallback of :class:`~tank_mpc.base.RecedingHorizonController`
applies.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.compiled import CompiledFunction, Source, build, generate
from tank_mpc.cost import WEIGHT_NAMES, horizon_cost, weights
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_plant.model import TankParameters, level_rate

#: Solvers that :class:`NMPC` can be built with.
SOLVERS = ("sqp", "fatrop", "ipopt")
#: The CasADi nlpsol plugin of each solver.
PLUGINS = {"sqp": "sqpmethod", "fatrop": "fatrop", "ipopt": "ipopt"}
#: Longest horizon that ``sqp`` serves; a longer one is served by ``fatrop``
#: (qrqp's sparse QR refactorisations and the size of the generated code grow
#: faster than N: the compiled SQP takes about as long as fatrop at N = 40).
SQP_MAX_HORIZON = 40
#: Fewest iterations a solve must be able to run within the time budget.
MIN_ITERATIONS = 3
#: Fraction of the time budget that the measured iterations may fill (the rest is
#: the margin for a loaded machine).
BUDGET_FILL = 0.5
#: Tank parameters that enter the NLP as parameters.
TANK_FIELDS = ("k_v", "h_max", "R1", "R2", "q_min", "q_max", "T_s")
#: Settings that enter the NLP as parameters (after the weights).
LIMIT_FIELDS = ("dq_min", "dq_max", "h_min", "h_max")
#: Success threshold of the KKT residuals, as a multiple of ``nmpc.tolerance``.
KKT_FACTOR = 10.0
#: Iteration limit of each QP of the SQP (qrqp cycles on some degenerate QPs; the
#: SQP recovers from a QP cut off after this many iterations).
QP_MAX_ITERATIONS = 50


def stable_level(params: Any) -> Any:
    """h_s = (T_s*k_v/(4*pi*R2^2))^2 [m]: above it the Euler map of the outflow is stable."""
    return (params.T_s * params.k_v / (4.0 * math.pi * params.R2 ** 2)) ** 2


def design_level(h: Any, params: Any) -> Any:
    """The level seen by sqrt and A(h) in :func:`design_step` [m] (module docstring):
    ``h`` above 3/2*h_s, h_s below h_s/2, the C1 quadratic blend between."""
    h_s = stable_level(params)
    low, high = 0.5 * h_s, 1.5 * h_s
    blend = h_s + (h - low) ** 2 / (2.0 * h_s)
    if isinstance(h, (ca.SX, ca.MX)) or isinstance(h_s, (ca.SX, ca.MX)):
        return ca.if_else(h >= high, h, ca.if_else(h <= low, h_s, blend))
    return h if h >= high else (h_s if h <= low else blend)


def design_step(x: Any, u: Any, d: Any, params: Any) -> Any:
    """x+ = x + T_s*(u + d - k_v*sqrt(h(x)))/A(h(x)) [m], h = :func:`design_level`;
    ``params`` a :class:`TankParameters` or its symbolic stand-in."""
    return x + params.T_s * level_rate(design_level(x, params), u + d, params)


@dataclass(frozen=True)
class _Formulation:
    """An NLP in w with parameters p, its bounds as functions of p, and the layout of w
    (``stage`` variables and ``rows`` constraints a stage; ``v``, ``x``, ``s``: offsets
    of the scaled input v_k, the level x_{k+1} and its slack s_{k+1} in a stage).
    ``guess(p) -> (w0, lam_x0, lam_g0, cost_lam_x0, cost_lam_g0)`` the cold starts (see
    :func:`_adjoint_guess`)."""

    nlp: dict[str, Any]
    lbw: np.ndarray
    ubw: np.ndarray
    bounds_g: ca.Function
    guess: ca.Function
    stage: int
    rows: int
    v: int
    x: int
    s: int

    @property
    def N(self) -> int:
        return self.nlp["x"].shape[0] // self.stage


class _Parameters:
    """The symbols of p = (x_0, u_{-1}, d, r_0..r_{N-1}, weights, tank, limits) and the
    numeric layout of the constant part."""

    def __init__(self, N: int) -> None:
        self.N = N
        self.x0, self.u_prev, self.d = ca.SX.sym("x0"), ca.SX.sym("u_prev"), ca.SX.sym("d")
        self.r = ca.SX.sym("r", N)
        self.w = ca.SX.sym("weights", len(WEIGHT_NAMES))
        tank = ca.SX.sym("tank", len(TANK_FIELDS))
        self.tank = SimpleNamespace(**dict(zip(TANK_FIELDS, ca.vertsplit(tank))))
        limits = ca.SX.sym("limits", len(LIMIT_FIELDS))
        self.limits = SimpleNamespace(**dict(zip(LIMIT_FIELDS, ca.vertsplit(limits))))
        self.vector = ca.vertcat(self.x0, self.u_prev, self.d, self.r, self.w, tank, limits)

    @staticmethod
    def tank_index(N: int, field: str) -> int:
        """The index in p of the tank parameter ``field``."""
        return 3 + N + len(WEIGHT_NAMES) + TANK_FIELDS.index(field)

    @staticmethod
    def constant(params: TankParameters, settings: MPCSettings) -> np.ndarray:
        """The part of p after r: weights, tank, limits."""
        return np.concatenate((weights(settings), [getattr(params, f) for f in TANK_FIELDS],
                               [getattr(settings, f) for f in LIMIT_FIELDS]))


def _slack_guess(x: Any, lim: SimpleNamespace) -> Any:
    return ca.fmax(0.0, ca.fmax(lim.h_min - x, x - lim.h_max))


def _interleaved(N: int) -> _Formulation:
    """w = (v_k, x_{k+1}, s_{k+1})_k; rows (dynamics, rate, level >=, level <=)_k."""
    p = _Parameters(N)
    tank, lim = p.tank, p.limits
    q_span = tank.q_max - tank.q_min
    v, x, s = ca.SX.sym("v", N), ca.SX.sym("x", N), ca.SX.sym("s", N)
    u = tank.q_min + q_span * v
    xs, vs = ca.vertcat(p.x0, x), ca.vertcat((p.u_prev - tank.q_min) / q_span, v)
    cost = horizon_cost(ca.vertsplit(xs[:N]), ca.vertsplit(p.r), ca.vertsplit(u), p.u_prev, ca.vertsplit(s), p.w)
    g = []
    for k in range(N):
        g += [x[k] - design_step(xs[k], u[k], p.d, tank), vs[k + 1] - vs[k], x[k] + s[k], x[k] - s[k]]
    w = ca.vertcat(*[ca.vertcat(v[k], x[k], s[k]) for k in range(N)])
    nlp = {"x": w, "p": p.vector, "f": cost, "g": ca.vertcat(*g)}
    inf = math.inf
    lbg = ca.repmat(ca.vertcat(0.0, lim.dq_min / q_span, lim.h_min, -inf), N)
    ubg = ca.repmat(ca.vertcat(0.0, lim.dq_max / q_span, inf, lim.h_max), N)
    bounds_g = ca.Function("bounds_g", [p.vector], [lbg, ubg])
    return _Formulation(nlp, lbw=np.tile([0.0, -inf, 0.0], N), ubw=np.tile([1.0, inf, inf], N),
                        bounds_g=bounds_g, guess=_adjoint_guess(nlp, p, N), stage=3, rows=4, v=0, x=1, s=2)


def _adjoint_guess(nlp: dict[str, Any], p: _Parameters, N: int) -> ca.Function:
    """Cold starts of the interleaved NLP: v_k = v_{-1} held, x rolled out through the
    design model, s at the level violation, with two sets of multipliers (CasADi's
    L = f + lam_g'g + lam_x'w):

    * ``adjoint``: those that make the Lagrangian stationary there, for each stage k
      from the last: the slack's (lam_x(s) = -dl/ds, no level bound violated), the
      dynamics row's from dL/dx_{k+1} = 0, and the input bound's -dL/dv_k if v_k sits
      on a bound with that sign (the rate rows' are 0). A held input that is already
      optimal (a steady state, a saturated fill) is then recognised at once; with
      zero multipliers the SQP stalls there (its step is 0, the line search
      rejects it and only damps the multiplier update).
    * ``cost``: only the slack bounds' (-rho_1), the dynamics rows' 0, so that the
      first Hessian is the cost's (a Gauss-Newton step). Where the rollout violates a
      level bound the adjoint multipliers carry the slack penalty back through the
      horizon (hundreds per row), the first Hessian is far from convex and the SQP
      diverged from 8 of 300 random cold states; these multipliers are used there
      instead of the adjoint ones, and as the second attempt after a failure.
    """
    tank, lim = p.tank, p.limits
    q_span = tank.q_max - tank.q_min
    v_hold = (p.u_prev - tank.q_min) / q_span
    levels, x = [], p.x0
    for _ in range(N):
        x = design_step(x, p.u_prev, p.d, tank)
        levels.append(x)
    w0 = ca.vertcat(*[ca.vertcat(v_hold, x_k, _slack_guess(x_k, lim)) for x_k in levels])
    w = nlp["x"]
    grad, jac = ca.substitute([ca.gradient(nlp["f"], w), ca.jacobian(nlp["g"], w)], [w], [w0])
    lam_x, lam_g = [ca.SX(0)] * (3 * N), [ca.SX(0)] * (4 * N)
    mu_next = ca.SX(0)  # multiplier of the dynamics row of stage k + 1
    for k in reversed(range(N)):
        iv, ix, isl = 3 * k, 3 * k + 1, 3 * k + 2
        dyn, low, high = 4 * k, 4 * k + 2, 4 * k + 3
        x_k, dl_ds = levels[k], grad[isl]
        below, above = x_k < lim.h_min, x_k > lim.h_max
        lam_g[low] = ca.if_else(below, -dl_ds, 0.0)
        lam_g[high] = ca.if_else(above, dl_ds, 0.0)
        lam_x[isl] = ca.if_else(below + above, 0.0, -dl_ds)
        next_term = jac[4 * (k + 1), ix] * mu_next if k + 1 < N else 0.0
        mu = -(grad[ix] + next_term + lam_g[low] + lam_g[high])
        lam_g[dyn] = mu
        dL_dv = grad[iv] + jac[dyn, iv] * mu
        lam_x[iv] = ca.if_else(v_hold <= 0.0, ca.fmin(-dL_dv, 0.0), ca.if_else(v_hold >= 1.0, ca.fmax(-dL_dv, 0.0), 0.0))
        mu_next = mu
    cost_lam_x = ca.repmat(ca.vertcat(0.0, 0.0, -p.w[WEIGHT_NAMES.index("rho_1")]), N)
    cost_lam_g = ca.DM.zeros(4 * N)
    violated = ca.mmax(w0[2::3]) > 0.0
    return ca.Function("cold_start", [p.vector],
                       [w0, ca.if_else(violated, cost_lam_x, ca.vertcat(*lam_x)),
                        ca.if_else(violated, cost_lam_g, ca.vertcat(*lam_g)), cost_lam_x, cost_lam_g],
                       ["p"], ["w0", "lam_x0", "lam_g0", "cost_lam_x0", "cost_lam_g0"])


def _optimal_control_form(N: int) -> _Formulation:
    """w = (v_k, s_{k+1}, x_{k+1}, c_{k+1})_k, rows (x_{k+1} - f, c_{k+1} - v_k, v_k - c_k,
    f + s_{k+1}, f - s_{k+1})_k with f = x+(x_k, u_k, d), c_0 = v_{-1}: stage 0 has no
    state, every other stage the state (x_k, c_k), the controls (v_k, s_{k+1}) and 3
    stage constraints, as fatrop's structure options say."""
    p = _Parameters(N)
    tank, lim = p.tank, p.limits
    q_span = tank.q_max - tank.q_min
    x, c = p.x0, (p.u_prev - tank.q_min) / q_span
    w, g, levels, inputs, slacks = [], [], [], [], []
    for k in range(N):
        v_k, s_k, x_next, c_next = (ca.SX.sym(f"{name}_{k}") for name in ("v", "s", "x", "c"))
        u_k = tank.q_min + q_span * v_k
        f = design_step(x, u_k, p.d, tank)
        levels.append(x)
        inputs.append(u_k)
        slacks.append(s_k)
        w += [v_k, s_k, x_next, c_next]
        g += [x_next - f, c_next - v_k, v_k - c, f + s_k, f - s_k]
        x, c = x_next, c_next
    cost = horizon_cost(levels, ca.vertsplit(p.r), inputs, p.u_prev, slacks, p.w)
    nlp = {"x": ca.vertcat(*w), "p": p.vector, "f": cost, "g": ca.vertcat(*g)}
    inf = math.inf
    lbg = ca.repmat(ca.vertcat(0.0, 0.0, lim.dq_min / q_span, lim.h_min, -inf), N)
    ubg = ca.repmat(ca.vertcat(0.0, 0.0, lim.dq_max / q_span, inf, lim.h_max), N)
    held, rolled = (p.u_prev - tank.q_min) / q_span, []
    level = p.x0
    for _ in range(N):
        level = design_step(level, p.u_prev, p.d, tank)
        rolled += [held, _slack_guess(level, lim), level, held]
    w0 = ca.vertcat(*rolled)
    lam_x0 = ca.repmat(ca.vertcat(0.0, -p.w[WEIGHT_NAMES.index("rho_1")], 0.0, 0.0), N)
    lam_g0 = ca.DM.zeros(5 * N)
    guess = ca.Function("cold_start", [p.vector], [w0, lam_x0, lam_g0, lam_x0, lam_g0],
                        ["p"], ["w0", "lam_x0", "lam_g0", "cost_lam_x0", "cost_lam_g0"])
    return _Formulation(nlp, lbw=np.tile([0.0, 0.0, -inf, -inf], N), ubw=np.tile([1.0, inf, inf, inf], N),
                        bounds_g=ca.Function("bounds_g", [p.vector], [lbg, ubg]), guess=guess,
                        stage=4, rows=5, v=0, x=2, s=1)


def _kkt_residuals(form: _Formulation) -> ca.Function:
    """(w, p, lam_x, lam_g) -> (primal infeasibility, inf-norm of the Lagrangian gradient,
    complementarity max_i |lam_i|*min(gap_i, 1), gap_i the distance to the bound on the
    side of lam_i's sign)."""
    nlp = form.nlp
    w, p = nlp["x"], nlp["p"]
    lam_x, lam_g = ca.SX.sym("lam_x", w.shape[0]), ca.SX.sym("lam_g", nlp["g"].shape[0])
    lbg, ubg = form.bounds_g(p)
    z, lam = ca.vertcat(w, nlp["g"]), ca.vertcat(lam_x, lam_g)
    lb, ub = ca.vertcat(form.lbw, lbg), ca.vertcat(form.ubw, ubg)
    primal = ca.mmax(ca.fmax(ca.fmax(lb - z, z - ub), 0.0))
    dual = ca.mmax(ca.fabs(ca.gradient(nlp["f"], w) + ca.jtimes(nlp["g"], w, lam_g, True) + lam_x))
    gap = ca.if_else(lam > 0, ub - z, z - lb)
    comp = ca.mmax(ca.fabs(lam) * ca.fmin(ca.fabs(gap), 1.0))
    return ca.Function("kkt_residuals", [w, p, lam_x, lam_g], [ca.vertcat(primal, dual, comp)])


def _sqp_options(settings: MPCSettings, max_iter: int) -> dict[str, Any]:
    return {
        "qpsol": "qrqp",
        "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                          "error_on_fail": False, "min_lam": 1e-12, "max_iter": QP_MAX_ITERATIONS},
        "print_header": False, "print_iteration": False, "print_status": False, "print_time": False,
        "max_iter": max_iter, "tol_pr": settings.nmpc_tol, "tol_du": settings.nmpc_tol,
        "min_step_size": 1e-14, "error_on_fail": False, "calc_lam_p": False,
    }


def _solver_options(solver: str, settings: MPCSettings, max_iter: int, budget: float) -> dict[str, Any]:
    if solver == "ipopt":
        return {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.tol": settings.nmpc_tol, "ipopt.max_iter": max_iter, "ipopt.max_wall_time": budget,
            "ipopt.bound_relax_factor": 0.0, "ipopt.mu_strategy": "adaptive", "error_on_fail": False,
        }
    if solver == "fatrop":
        N = settings.N
        return {
            "structure_detection": "manual", "N": N, "nx": [0] + [2] * N, "nu": [2] * N + [0],
            "ng": [3] * N + [0], "print_time": False, "error_on_fail": False,
            # A small initial barrier and bound push keep the iterates near the warm
            # start: 4-7 iterations a sample instead of 12-20.
            "fatrop": {"print_level": 0, "tol": settings.nmpc_tol, "max_iter": max_iter,
                       "mu_init": 1e-6, "bound_push": 1e-8, "bound_frac": 1e-8},
        }
    return _sqp_options(settings, max_iter)


#: Start modes of the sqp solver function: the previous solution shifted by one stage,
#: the cold start with the adjoint multipliers, the cold start with the cost's.
WARM, COLD, COLD_COST = 0.0, 1.0, 2.0


def _sqp_function(form: _Formulation, solver: ca.Function, tolerance: float) -> ca.Function:
    """The sqp solver function: (p, w, lam_x, lam_g, start) -> (w*, f*, lam_x*, lam_g*, kkt,
    ok, u*, x*) where (w, lam_x, lam_g) is the previous solution, ``start`` one of
    :data:`WARM` (start from it, shifted by one stage), :data:`COLD`, :data:`COLD_COST`
    (the cold starts of ``form.guess``); kkt the residuals of :func:`_kkt_residuals` at
    the solution, ok 1 if they are all within ``tolerance`` and w* is finite, u* the
    inputs u_0..u_{N-1} [m^3/s] and x* the levels x_1..x_N [m]."""
    nw, ng = form.nlp["x"].shape[0], form.nlp["g"].shape[0]
    p = ca.MX.sym("p", form.nlp["p"].shape[0])
    w, lam_x, lam_g = ca.MX.sym("w", nw), ca.MX.sym("lam_x", nw), ca.MX.sym("lam_g", ng)
    mode = ca.MX.sym("start")

    def shift(vector: ca.MX, block: int) -> ca.MX:
        return ca.vertcat(vector[block:], vector[-block:])

    w0, lam_x0, lam_g0, cost_lam_x0, cost_lam_g0 = form.guess(p)
    cold = [w0, ca.if_else(mode == COLD, lam_x0, cost_lam_x0), ca.if_else(mode == COLD, lam_g0, cost_lam_g0)]
    start = [ca.if_else(mode == WARM, shift(warm, block), cold_k) for cold_k, warm, block in
             zip(cold, (w, lam_x, lam_g), (form.stage, form.stage, form.rows))]
    lbg, ubg = form.bounds_g(p)
    sol = solver(x0=start[0], lam_x0=start[1], lam_g0=start[2], p=p, lbx=form.lbw, ubx=form.ubw, lbg=lbg, ubg=ubg)
    w_opt = sol["x"]
    kkt = _kkt_residuals(form)(w_opt, p, sol["lam_x"], sol["lam_g"])
    total = ca.sum1(w_opt)
    ok = ca.logic_and(ca.logic_and(kkt[0] <= tolerance, kkt[1] <= tolerance),
                      ca.logic_and(kkt[2] <= tolerance, ca.fabs(total) < math.inf))
    q_min, q_max = (p[_Parameters.tank_index(form.N, name)] for name in ("q_min", "q_max"))
    inputs = q_min + (q_max - q_min) * w_opt[form.v::form.stage]
    return ca.Function("tank_nmpc_sqp", [p, w, lam_x, lam_g, mode],
                       [w_opt, sol["f"], sol["lam_x"], sol["lam_g"], kkt, ok, inputs, w_opt[form.x::form.stage]],
                       ["p", "w", "lam_x", "lam_g", "start"],
                       ["w_opt", "f", "lam_x_opt", "lam_g_opt", "kkt", "ok", "u", "x"])


class _InProcess:
    """The buffer interface of :class:`~tank_mpc.compiled.CompiledFunction` around an
    in-process CasADi function."""

    def __init__(self, function: ca.Function) -> None:
        self._function = function
        self.inputs = [np.zeros(function.sparsity_in(i).numel()) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.sparsity_out(i).numel()) for i in range(function.n_out())]

    def __call__(self) -> int:
        for out, value in zip(self.outputs, self._function(*self.inputs)):
            out[:] = np.asarray(value, dtype=float).ravel()
        return 0


class NMPC(RecedingHorizonController):
    """Nonlinear MPC (see the module docstring).

    ``solver`` is the one asked for; ``solver_name`` the one that serves (``fatrop``
    for ``sqp`` beyond :data:`SQP_MAX_HORIZON`, with the reason in ``solver_note``).
    ``max_iterations`` is the iteration limit after the time-budget cap.
    """

    name = "nmpc"

    def __init__(self, params: TankParameters, settings: MPCSettings, solver: str = "sqp") -> None:
        super().__init__(params, settings)
        if solver not in SOLVERS:
            raise ValueError(f"NMPC solver must be one of {SOLVERS}, got {solver!r}")
        self.solver, self.solver_name, self.solver_note = solver, solver, ""
        if solver == "sqp" and settings.N > SQP_MAX_HORIZON:
            self.solver_name = "fatrop"
            self.solver_note = (f"nmpc.solver sqp serves mpc.horizon <= {SQP_MAX_HORIZON}; "
                                f"mpc.horizon = {settings.N} is served by fatrop")
        self.time_budget = settings.time_budget(params)
        self._form = (_optimal_control_form if self.solver_name == "fatrop" else _interleaved)(settings.N)
        self._p = np.concatenate((np.zeros(3 + settings.N), _Parameters.constant(params, settings)))
        self.max_iterations = settings.nmpc_max_iter
        self._build_nlpsol(self.max_iterations)
        self._cap_iterations()
        self._build_function()
        self._cold = True
        self._warm: dict[str, np.ndarray] | None = None

    # -- construction ------------------------------------------------------------------------
    def _build_nlpsol(self, max_iter: int) -> None:
        options = _solver_options(self.solver_name, self.settings, max_iter, self.time_budget)
        self._nlpsol = ca.nlpsol("nmpc", PLUGINS[self.solver_name], self._form.nlp, options)
        self._bounds_g = [np.asarray(b, dtype=float).ravel() for b in self._form.bounds_g(self._p)]

    def _build_function(self) -> None:
        """For sqp: the solver function in-process, and its compiled library loaded from
        the cache or compiled in a background thread (adopted by a later solve)."""
        self._fn: _InProcess | CompiledFunction | None = None
        self._compiling: threading.Thread | None = None
        self._compiled: CompiledFunction | None = None
        if self.solver_name != "sqp":
            return
        function = _sqp_function(self._form, self._nlpsol, KKT_FACTOR * self.settings.nmpc_tol)
        self._fn = _InProcess(function)
        self._fn.inputs[0][:] = self._p
        source = generate(function)
        if source is None:
            return
        if source.library.exists():
            self._compiled = build(source)
            self._adopt(self._compiled)
        else:
            self._compiling = threading.Thread(target=self._compile, args=(source,), daemon=True,
                                               name="tank_nmpc_compile")
            self._compiling.start()

    def _compile(self, source: Source) -> None:
        self._compiled = build(source)

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Wait until the compiled sqp solver is loaded (True) or known unavailable (False)."""
        if self._compiling is not None:
            self._compiling.join(timeout)
            self._adopt_compiled()
        return isinstance(self._fn, CompiledFunction)

    @property
    def compiled(self) -> bool:
        """True once the sqp solver runs compiled."""
        self._adopt_compiled()
        return isinstance(self._fn, CompiledFunction)

    def _adopt_compiled(self) -> None:
        if self._compiling is not None and not self._compiling.is_alive():
            self._compiling = None
            self._adopt(self._compiled)

    def _adopt(self, compiled: CompiledFunction | None) -> None:
        """Solve with ``compiled`` from now on, with the warm start of the present function."""
        if compiled is not None and self._fn is not None:
            for new, old in zip(compiled.inputs, self._fn.inputs):
                new[:] = old
            self._fn = compiled

    def _probe_problem(self) -> tuple[float, float, float, np.ndarray]:
        """A cold transient for the time measurement: a nearly empty tank, no inflow,
        asked to fill to 90 % of the upper level bound."""
        st = self.settings
        return st.h_min + 0.05 * (st.h_max - st.h_min), self.params.q_min, 0.0, \
            np.full(self.N, st.h_min + 0.9 * (st.h_max - st.h_min))

    def _cap_iterations(self) -> None:
        """Measure the time per iteration of a cold solve and cap the iteration limit so
        that it fits :data:`BUDGET_FILL` of the time budget (module docstring)."""
        if self.solver_name == "ipopt":
            return  # IPOPT keeps its own wall-time limit
        x0, u_prev, d, r = self._probe_problem()
        self._set_sample(x0, u_prev, d, r)
        w0, lam_x0, lam_g0 = (np.asarray(v, dtype=float).ravel() for v in self._form.guess(self._p)[:3])
        start = time.perf_counter()
        self._nlpsol(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=self._p, lbx=self._form.lbw, ubx=self._form.ubw,
                     lbg=self._bounds_g[0], ubg=self._bounds_g[1])
        elapsed = time.perf_counter() - start
        iterations = max(int(self._nlpsol.stats().get("iter_count", 1)), 1)
        per_iteration = elapsed / iterations
        self.iteration_time = per_iteration
        cap = int(BUDGET_FILL * self.time_budget / per_iteration)
        if cap < MIN_ITERATIONS:
            raise ValueError(
                f"mpc.horizon = {self.N} with nmpc.solver = {self.solver_name} takes about "
                f"{per_iteration * 1e3:.3g} ms per iteration, so nmpc.time_budget = {self.time_budget:g} s "
                f"leaves fewer than {MIN_ITERATIONS} iterations: choose a shorter mpc.horizon, nmpc.solver "
                f"fatrop or a larger nmpc.time_budget")
        if cap < self.max_iterations:
            self.max_iterations = cap
            self._build_nlpsol(cap)

    # -- solving -----------------------------------------------------------------------------
    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        levels = [x0]
        for u_k in inputs:
            levels.append(float(design_step(levels[-1], float(u_k), d, self.params)))
        return np.array(levels)

    def _reset_solver(self) -> None:
        self._cold = True
        self._warm = None

    def _set_sample(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> None:
        p = self._p
        p[0], p[1], p[2] = x0, u_prev, d
        p[3:3 + self.N] = r

    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        self._set_sample(x0, u_prev, d, r)
        if self._fn is None:
            return self._solve_nlpsol(x0, u_prev)
        self._adopt_compiled()
        fn = self._fn
        p, w, lam_x, lam_g, start_mode = fn.inputs
        p[:3 + self.N] = self._p[:3 + self.N]
        # A warm start from an unrelated plan can mislead, and so can one cold start:
        # the next start is tried after a failure (see _adjoint_guess), time permitting.
        starts = (COLD, COLD_COST) if self._cold else (WARM, COLD, COLD_COST)
        start = time.perf_counter()
        deadline = start + BUDGET_FILL * self.time_budget
        for mode in starts:
            start_mode[0] = mode
            flag = fn()
            ok = flag == 0 and fn.outputs[5][0] == 1.0
            if ok or time.perf_counter() > deadline:
                break
        solve_time = time.perf_counter() - start
        w_opt, f_opt, lam_x_opt, lam_g_opt, kkt, _, inputs, levels = fn.outputs
        self._cold = not ok
        where = "compiled" if isinstance(fn, CompiledFunction) else "in-process"
        if not ok:
            status = (f"not converged ({where} sqp): violation {kkt[0]:.2g}, gradient {kkt[1]:.2g}, "
                      f"complementarity {kkt[2]:.2g}")
            return MPCSolution(u=u_prev, success=False, status="failed", solver_status=status, iterations=-1,
                               cost=math.nan, solve_time=solve_time, levels=np.array([]), inputs=np.array([]))
        w[:], lam_x[:], lam_g[:] = w_opt, lam_x_opt, lam_g_opt
        return self._result(inputs.copy(), np.concatenate(([x0], levels)), u_prev, success=True, status="optimal",
                            solver_status=f"converged ({where} sqp)", iterations=-1, cost=float(f_opt[0]),
                            solve_time=solve_time)

    def _solve_nlpsol(self, x0: float, u_prev: float) -> MPCSolution:
        form = self._form
        if self._cold or self._warm is None:
            w0, lam_x0, lam_g0 = (np.asarray(v, dtype=float).ravel() for v in form.guess(self._p)[:3])
        else:
            w0, lam_x0, lam_g0 = (np.concatenate((v[b:], v[-b:])) for v, b in
                                  ((self._warm["x"], form.stage), (self._warm["lam_x"], form.stage),
                                   (self._warm["lam_g"], form.rows)))
        start = time.perf_counter()
        try:
            sol = self._nlpsol(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=self._p, lbx=form.lbw, ubx=form.ubw,
                               lbg=self._bounds_g[0], ubg=self._bounds_g[1])
            error = ""
        except RuntimeError as exc:  # e.g. an evaluation error raised inside CasADi
            sol, error = None, f"exception: {exc}"
        solve_time = time.perf_counter() - start
        try:
            stats = self._nlpsol.stats()
        except RuntimeError:  # CasADi cannot report a status it never set
            stats = {}
        info = dict(solver_status=str(stats.get("return_status", error or "no status")),
                    iterations=int(stats.get("iter_count", 0)), solve_time=solve_time)
        w = None if sol is None else np.asarray(sol["x"], dtype=float).ravel()
        if w is None or not stats.get("success", False) or not np.all(np.isfinite(w)):
            self._cold, self._warm = True, None
            return MPCSolution(u=u_prev, success=False, status="failed", cost=math.nan,
                               levels=np.array([]), inputs=np.array([]), **info)
        self._warm = {key: np.asarray(sol[key], dtype=float).ravel() for key in ("x", "lam_g", "lam_x")}
        self._cold = False
        return self._packed(w, float(sol["f"]), x0, u_prev, info)

    def _packed(self, w: np.ndarray, cost: float, x0: float, u_prev: float, info: dict[str, Any]) -> MPCSolution:
        form, p = self._form, self.params
        inputs = p.q_min + (p.q_max - p.q_min) * w[form.v::form.stage]
        levels = np.concatenate(([x0], w[form.x::form.stage]))
        return self._result(inputs, levels, u_prev, success=True, status="optimal", cost=cost, **info)


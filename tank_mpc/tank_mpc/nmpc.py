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
matrices); the objective is the sum over the stages of the stage cost
:data:`tank_mpc.cost.STAGE_COST` (one call a stage, :func:`_stage_function`); per
stage the rows (x_{k+1} - x+(x_k, u_k, d) = 0,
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
no compiler, the same function runs in-process. Warm start: the previous primal-dual
solution shifted by one stage. Cold start (after ``reset()``, a failure, or when the
warm start fails): the input moved at the rate limit towards the steady flow of
the reference and rolled out through the design model (:func:`_rollout`), with one
of two sets of multipliers (:func:`_adjoint_guess`): those that make the Lagrangian
stationary there if they satisfy the KKT conditions within the success threshold
(the rollout is the solution: 0 iterations), else the cost's; after a failure the
same point with the other set. Success is decided on the returned point: constraint
violation, Lagrangian gradient and complementarity all within 10x
``nmpc.tolerance``. CasADi's generated SQP does not count its iterations:
``MPCSolution.iterations`` is -1 for sqp. Where the SQP fails from both cold starts
(none of 4000 random cold states of the benchmark's distribution), IPOPT solves the
same NLP from the cold start within the rest of the time budget and the same
iteration limit (``solver_status`` says so), and its solution warm-starts the next
sample's SQP. No solver prints anything. ``sqp`` serves horizons up to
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

import functools
import math
import threading
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.compiled import CompiledFunction, InProcessFunction, Source, build, generate
from tank_mpc.cost import STAGE_COST, WEIGHT_NAMES, weights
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
#: Distance (scaled input) within which the cold start counts an input bound or rate row active.
ACTIVE_TOLERANCE = 1e-12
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
    c: int | None = None  # offset of the copy c_{k+1} = v_k of the optimal-control form

    @property
    def N(self) -> int:
        return self.nlp["x"].shape[0] // self.stage

    def pack(self, v: np.ndarray, levels: np.ndarray, slacks: np.ndarray) -> np.ndarray:
        """w of the scaled inputs v_0..v_{N-1}, the levels x_1..x_N and the slacks s_1..s_N."""
        w = np.zeros(self.nlp["x"].shape[0])
        w[self.v::self.stage], w[self.x::self.stage], w[self.s::self.stage] = v, levels, slacks
        if self.c is not None:
            w[self.c::self.stage] = v
        return w


class _Parameters:
    """The symbols of p = (x_0, u_{-1}, d, r_0..r_{N-1}, const), const = (weights, tank,
    limits) the part that is constant over a run, and its numeric layout."""

    SIZE = len(WEIGHT_NAMES) + len(TANK_FIELDS) + len(LIMIT_FIELDS)

    def __init__(self, N: int) -> None:
        self.N = N
        self.x0, self.u_prev, self.d = ca.SX.sym("x0"), ca.SX.sym("u_prev"), ca.SX.sym("d")
        self.r = ca.SX.sym("r", N)
        self.const = ca.SX.sym("const", self.SIZE)
        self.w, self.tank, self.limits = self.split(self.const)
        self.vector = ca.vertcat(self.x0, self.u_prev, self.d, self.r, self.const)

    @staticmethod
    def split(const: ca.SX) -> tuple[ca.SX, SimpleNamespace, SimpleNamespace]:
        """The weights (a vector), the tank and the limits (namespaces of scalars) in ``const``."""
        n_w, n_t = len(WEIGHT_NAMES), len(TANK_FIELDS)
        tank = SimpleNamespace(**dict(zip(TANK_FIELDS, ca.vertsplit(const[n_w:n_w + n_t]))))
        limits = SimpleNamespace(**dict(zip(LIMIT_FIELDS, ca.vertsplit(const[n_w + n_t:]))))
        return const[:n_w], tank, limits

    @staticmethod
    def tank_index(N: int, field: str) -> int:
        """The index in p of the tank parameter ``field``."""
        return 3 + N + len(WEIGHT_NAMES) + TANK_FIELDS.index(field)

    @staticmethod
    def constant(params: TankParameters, settings: MPCSettings) -> np.ndarray:
        """The numbers of const: weights, tank, limits."""
        return np.concatenate((weights(settings), [getattr(params, f) for f in TANK_FIELDS],
                               [getattr(settings, f) for f in LIMIT_FIELDS]))


@functools.lru_cache(maxsize=None)
def _stage_function() -> ca.Function:
    """One stage: (x_k, c_k, v_k, s_{k+1}, r_k, d, const) -> (stage cost l, predicted level
    f = x+(x_k, u_k, d)) with c_k the scaled previous input (u = q_min + q_span*v). The NLPs
    call it once a stage (building them from CasADi operations in Python took seconds at
    N = 400)."""
    x, c, v, s, r, d = (ca.SX.sym(name) for name in ("x", "c", "v", "s", "r", "d"))
    const = ca.SX.sym("const", _Parameters.SIZE)
    w, tank, _ = _Parameters.split(const)
    q_span = tank.q_max - tank.q_min
    u, u_prev = tank.q_min + q_span * v, tank.q_min + q_span * c
    return ca.Function("nmpc_stage", [x, c, v, s, r, d, const],
                       [STAGE_COST(x, r, u, u_prev, s, w), design_step(x, u, d, tank)],
                       ["x", "c", "v", "s", "r", "d", "const"], ["cost", "f"])


def _rollout(p: _Parameters) -> tuple[list[ca.SX], list[ca.SX]]:
    """The cold start's inputs v_0..v_{N-1} (scaled) and levels x_1..x_N: the input moves
    at the rate limit from u_{-1} towards the steady flow of each reference level,
    k_v*sqrt(r_k) - d (within the input bounds), and the levels follow through the design
    model. Holding u_{-1} instead drove the levels of a long horizon far below the tank
    (x_N = -64 m at N = 400 on a draining tank), where the slack penalty made the Hessian
    strongly indefinite and fatrop crawled for 100 iterations."""
    stage, tank, lim = _stage_function(), p.tank, p.limits
    q_span = tank.q_max - tank.q_min
    inputs, levels, x, u = [], [], p.x0, p.u_prev
    for k in range(p.N):
        target = ca.fmin(ca.fmax(tank.k_v * ca.sqrt(ca.fmax(p.r[k], 0.0)) - p.d, tank.q_min), tank.q_max)
        u = ca.fmin(ca.fmax(u + ca.fmin(ca.fmax(target - u, lim.dq_min), lim.dq_max), tank.q_min), tank.q_max)
        v = (u - tank.q_min) / q_span
        x = stage(x, v, v, 0.0, 0.0, p.d, p.const)[1]
        inputs.append(v)
        levels.append(x)
    return inputs, levels


def _slack_guess(x: Any, lim: SimpleNamespace) -> Any:
    return ca.fmax(0.0, ca.fmax(lim.h_min - x, x - lim.h_max))


def _interleaved(N: int) -> _Formulation:
    """w = (v_k, x_{k+1}, s_{k+1})_k; rows (dynamics, rate, level >=, level <=)_k."""
    p = _Parameters(N)
    lim, stage = p.limits, _stage_function()
    q_span = p.tank.q_max - p.tank.q_min
    v, x, s = ca.SX.sym("v", N), ca.SX.sym("x", N), ca.SX.sym("s", N)
    xs, vs = ca.vertcat(p.x0, x), ca.vertcat((p.u_prev - p.tank.q_min) / q_span, v)
    cost, g = 0, []
    for k in range(N):
        l_k, f_k = stage(xs[k], vs[k], v[k], s[k], p.r[k], p.d, p.const)
        cost += l_k
        g += [x[k] - f_k, v[k] - vs[k], x[k] + s[k], x[k] - s[k]]
    w = ca.vertcat(*[ca.vertcat(v[k], x[k], s[k]) for k in range(N)])
    nlp = {"x": w, "p": p.vector, "f": cost, "g": ca.vertcat(*g)}
    inf = math.inf
    lbg = ca.repmat(ca.vertcat(0.0, lim.dq_min / q_span, lim.h_min, -inf), N)
    ubg = ca.repmat(ca.vertcat(0.0, lim.dq_max / q_span, inf, lim.h_max), N)
    bounds_g = ca.Function("bounds_g", [p.vector], [lbg, ubg])
    return _Formulation(nlp, lbw=np.tile([0.0, -inf, 0.0], N), ubw=np.tile([1.0, inf, inf], N),
                        bounds_g=bounds_g, guess=_adjoint_guess(nlp, p, N), stage=3, rows=4, v=0, x=1, s=2)


def _adjoint_guess(nlp: dict[str, Any], p: _Parameters, N: int) -> ca.Function:
    """Cold starts of the interleaved NLP: the inputs and levels of :func:`_rollout`, s
    at the level violation, with two sets of multipliers (CasADi's
    L = f + lam_g'g + lam_x'w):

    * ``adjoint``: those that make the Lagrangian stationary there, for each stage k
      from the last: the slack's (lam_x(s) = -dl/ds, no level bound violated), the
      dynamics row's from dL/dx_{k+1} = 0, and what dL/dv_k = 0 asks of v_k's input
      bound or rate row, given to the one that is active with that sign (else 0). A
      rollout that is already optimal (a steady state, a saturated fill, an inflow
      cut at the rate limit) is then recognised at once; with zero multipliers the
      SQP stalls there (its step is 0, the line search rejects it and only damps the
      multiplier update).
    * ``cost``: only the slack bounds' (-rho_1), the dynamics rows' 0, so that the
      first Hessian is the cost's (a Gauss-Newton step). From a rollout that is not
      optimal the SQP started with them converged in at most 7 iterations on 996 of
      1000 random cold states (with the adjoint ones: up to 29 iterations, and 8 of
      1000 failed), so they are the first cold start wherever the adjoint ones do not
      already solve the problem (:func:`_sqp_function`).

    Where one set fails the other has succeeded on every random cold state tried. The
    cost's stall on an optimal rollout (above). Otherwise a failure from either set
    looks the same: the QP returns a zero step while the iterate still violates the
    constraints (by 1e-4 to 0.3) and the SQP stops ("search direction becomes too
    small"). Analysed on a nearly empty tank with a strong negative disturbance
    estimate (x_0 = 0.18 m, u_{-1} = 0.014, d = -0.039 m^3/s), which the SQP failed
    from both cold starts when a violated rollout got the cost's multipliers twice:
    the optimal plan drives the design model's level below zero and its dynamics
    multipliers are 700-3000 (the slack penalty carried back through the horizon);
    one SQP step from the cost's raises them to that size while the levels are still
    those of the rollout, the exact Hessian (-lam_dyn*f'' on the levels, f'' =
    d^2x+/dx^2 growing like h^-3/2 as the tank empties) has three negative
    eigenvalues (down to -2.4e4), qrqp meets a singular KKT matrix and cycles between
    adding and dropping one bound up to :data:`QP_MAX_ITERATIONS`; from the adjoint
    ones (consistent with that plan) the SQP converges in 4 iterations.
    """
    lim = p.limits
    inputs, levels = _rollout(p)
    w0 = ca.vertcat(*[ca.vertcat(v_k, x_k, _slack_guess(x_k, lim)) for v_k, x_k in zip(inputs, levels)])
    w = nlp["x"]
    grad, jac = ca.substitute([ca.gradient(nlp["f"], w), ca.jacobian(nlp["g"], w)], [w], [w0])
    lam_x, lam_g = [ca.SX(0)] * (3 * N), [ca.SX(0)] * (4 * N)
    q_span = p.tank.q_max - p.tank.q_min
    rate_low, rate_high = lim.dq_min / q_span, lim.dq_max / q_span
    previous = [(p.u_prev - p.tank.q_min) / q_span, *inputs[:-1]]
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
        rate_next = lam_g[4 * (k + 1) + 1] if k + 1 < N else 0.0
        needed = -(grad[iv] + jac[dyn, iv] * mu - rate_next)  # what lam_x(v_k) + lam_g(rate_k) must be
        v_k, step = inputs[k], inputs[k] - previous[k]
        on_bound = ca.logic_or(ca.logic_and(v_k <= ACTIVE_TOLERANCE, needed <= 0.0),
                               ca.logic_and(v_k >= 1.0 - ACTIVE_TOLERANCE, needed >= 0.0))
        on_rate = ca.logic_or(ca.logic_and(step <= rate_low + ACTIVE_TOLERANCE, needed <= 0.0),
                              ca.logic_and(step >= rate_high - ACTIVE_TOLERANCE, needed >= 0.0))
        lam_x[iv] = ca.if_else(on_bound, needed, 0.0)
        lam_g[4 * k + 1] = ca.if_else(ca.logic_and(on_rate, ca.logic_not(on_bound)), needed, 0.0)
        mu_next = mu
    cost_lam_x = ca.repmat(ca.vertcat(0.0, 0.0, -p.w[WEIGHT_NAMES.index("rho_1")]), N)
    cost_lam_g = ca.DM.zeros(4 * N)
    return ca.Function("cold_start", [p.vector], [w0, ca.vertcat(*lam_x), ca.vertcat(*lam_g), cost_lam_x, cost_lam_g],
                       ["p"], ["w0", "lam_x0", "lam_g0", "cost_lam_x0", "cost_lam_g0"])


def _optimal_control_form(N: int) -> _Formulation:
    """w = (v_k, s_{k+1}, x_{k+1}, c_{k+1})_k, rows (x_{k+1} - f, c_{k+1} - v_k, v_k - c_k,
    f + s_{k+1}, f - s_{k+1})_k with f = x+(x_k, u_k, d), c_0 = v_{-1}: stage 0 has no
    state, every other stage the state (x_k, c_k), the controls (v_k, s_{k+1}) and 3
    stage constraints, as fatrop's structure options say. The previous input in the
    stage cost is the state c_k, so that each stage cost is one stage's."""
    p = _Parameters(N)
    lim, stage = p.limits, _stage_function()
    q_span = p.tank.q_max - p.tank.q_min
    x, c = p.x0, (p.u_prev - p.tank.q_min) / q_span
    w, g, cost = [], [], 0
    for k in range(N):
        v_k, s_k, x_next, c_next = (ca.SX.sym(f"{name}_{k}") for name in ("v", "s", "x", "c"))
        l_k, f_k = stage(x, c, v_k, s_k, p.r[k], p.d, p.const)
        cost += l_k
        w += [v_k, s_k, x_next, c_next]
        g += [x_next - f_k, c_next - v_k, v_k - c, f_k + s_k, f_k - s_k]
        x, c = x_next, c_next
    nlp = {"x": ca.vertcat(*w), "p": p.vector, "f": cost, "g": ca.vertcat(*g)}
    inf = math.inf
    lbg = ca.repmat(ca.vertcat(0.0, 0.0, lim.dq_min / q_span, lim.h_min, -inf), N)
    ubg = ca.repmat(ca.vertcat(0.0, 0.0, lim.dq_max / q_span, inf, lim.h_max), N)
    w0 = ca.vertcat(*[ca.vertcat(v_k, _slack_guess(x_k, lim), x_k, v_k) for v_k, x_k in zip(*_rollout(p))])
    lam_x0 = ca.repmat(ca.vertcat(0.0, -p.w[WEIGHT_NAMES.index("rho_1")], 0.0, 0.0), N)
    lam_g0 = ca.DM.zeros(5 * N)
    guess = ca.Function("cold_start", [p.vector], [w0, lam_x0, lam_g0, lam_x0, lam_g0],
                        ["p"], ["w0", "lam_x0", "lam_g0", "cost_lam_x0", "cost_lam_g0"])
    return _Formulation(nlp, lbw=np.tile([0.0, 0.0, -inf, -inf], N), ubw=np.tile([1.0, inf, inf, inf], N),
                        bounds_g=ca.Function("bounds_g", [p.vector], [lbg, ubg]), guess=guess,
                        stage=4, rows=5, v=0, x=2, s=1, c=3)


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
            "ipopt.tol": settings.nmpc_tol, "ipopt.max_iter": max_iter, "ipopt.max_wall_time": min(budget, 1e20),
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
#: the cold start with the multipliers chosen first, the cold start with the other ones
#: (:func:`_sqp_function`).
WARM, COLD, COLD_OTHER = 0.0, 1.0, 2.0


def _sqp_function(form: _Formulation, solver: ca.Function, tolerance: float) -> ca.Function:
    """The sqp solver function: (p, w, lam_x, lam_g, start) -> (w*, f*, lam_x*, lam_g*, kkt,
    ok, u*, x*) where (w, lam_x, lam_g) is the previous solution, ``start`` one of
    :data:`WARM` (start from it, shifted by one stage), :data:`COLD`, :data:`COLD_OTHER`
    (the cold starts of ``form.guess``: the rollout with the adjoint multipliers where
    they already satisfy the KKT conditions within ``tolerance`` (the rollout is the
    solution), else with the cost's; ``COLD_OTHER`` the rollout with the other set);
    kkt the residuals of :func:`_kkt_residuals` at the solution, ok 1 if they are all
    within ``tolerance`` and w* is finite, u* the inputs u_0..u_{N-1} [m^3/s] and x* the
    levels x_1..x_N [m]."""
    nw, ng = form.nlp["x"].shape[0], form.nlp["g"].shape[0]
    p = ca.MX.sym("p", form.nlp["p"].shape[0])
    w, lam_x, lam_g = ca.MX.sym("w", nw), ca.MX.sym("lam_x", nw), ca.MX.sym("lam_g", ng)
    mode = ca.MX.sym("start")

    def shift(vector: ca.MX, block: int) -> ca.MX:
        return ca.vertcat(vector[block:], vector[-block:])

    w0, lam_x0, lam_g0, cost_lam_x0, cost_lam_g0 = form.guess(p)
    residuals = _kkt_residuals(form)
    rollout_optimal = ca.mmax(residuals(w0, p, lam_x0, lam_g0)) <= tolerance
    adjoint = (mode == COLD) == rollout_optimal  # COLD: adjoint iff optimal; COLD_OTHER: the other
    cold = [w0, ca.if_else(adjoint, lam_x0, cost_lam_x0), ca.if_else(adjoint, lam_g0, cost_lam_g0)]
    start = [ca.if_else(mode == WARM, shift(warm, block), cold_k) for cold_k, warm, block in
             zip(cold, (w, lam_x, lam_g), (form.stage, form.stage, form.rows))]
    lbg, ubg = form.bounds_g(p)
    sol = solver(x0=start[0], lam_x0=start[1], lam_g0=start[2], p=p, lbx=form.lbw, ubx=form.ubw, lbg=lbg, ubg=ubg)
    w_opt = sol["x"]
    kkt = residuals(w_opt, p, sol["lam_x"], sol["lam_g"])
    total = ca.sum1(w_opt)
    ok = ca.logic_and(ca.logic_and(kkt[0] <= tolerance, kkt[1] <= tolerance),
                      ca.logic_and(kkt[2] <= tolerance, ca.fabs(total) < math.inf))
    q_min, q_max = (p[_Parameters.tank_index(form.N, name)] for name in ("q_min", "q_max"))
    inputs = q_min + (q_max - q_min) * w_opt[form.v::form.stage]
    return ca.Function("tank_nmpc_sqp", [p, w, lam_x, lam_g, mode],
                       [w_opt, sol["f"], sol["lam_x"], sol["lam_g"], kkt, ok, inputs, w_opt[form.x::form.stage]],
                       ["p", "w", "lam_x", "lam_g", "start"],
                       ["w_opt", "f", "lam_x_opt", "lam_g_opt", "kkt", "ok", "u", "x"])


class NMPC(RecedingHorizonController):
    """Nonlinear MPC (see the module docstring).

    ``solver`` is the one asked for; ``solver_name`` the one that serves (``fatrop``
    for ``sqp`` beyond :data:`SQP_MAX_HORIZON`, with the reason in ``solver_note``).
    ``max_iterations`` is the iteration limit after the time-budget cap;
    ``time_limited=False`` drops the time budget (for offline references only).
    """

    name = "nmpc"

    def __init__(self, params: TankParameters, settings: MPCSettings, solver: str = "sqp",
                 time_limited: bool = True) -> None:
        super().__init__(params, settings)
        if solver not in SOLVERS:
            raise ValueError(f"NMPC solver must be one of {SOLVERS}, got {solver!r}")
        self.solver, self.solver_name, self.solver_note = solver, solver, ""
        if solver == "sqp" and settings.N > SQP_MAX_HORIZON:
            self.solver_name = "fatrop"
            self.solver_note = (f"nmpc.solver sqp serves mpc.horizon <= {SQP_MAX_HORIZON}; "
                                f"mpc.horizon = {settings.N} is served by fatrop")
        self.time_budget = settings.time_budget(params) if time_limited else math.inf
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
        self._fn: InProcessFunction | CompiledFunction | None = None
        self._compiling: threading.Thread | None = None
        self._compiled: CompiledFunction | None = None
        if self.solver_name != "sqp":
            return
        # The rescue of a solve that the SQP cannot finish from any start (module docstring).
        self._rescue = ca.nlpsol("nmpc_rescue", PLUGINS["ipopt"], self._form.nlp,
                                 _solver_options("ipopt", self.settings, self.max_iterations,
                                                 BUDGET_FILL * self.time_budget))
        function = _sqp_function(self._form, self._nlpsol, KKT_FACTOR * self.settings.nmpc_tol)
        self._fn = InProcessFunction(function)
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
        """Wait until the compiled sqp solver is loaded (True) or known unavailable (False);
        True for fatrop and ipopt, which have nothing to compile."""
        if self._compiling is not None:
            self._compiling.join(timeout)
            self._adopt_compiled()
        return self._fn is None or isinstance(self._fn, CompiledFunction)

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
        self.iteration_time = math.nan
        if self.solver_name == "ipopt" or math.isinf(self.time_budget):
            return  # IPOPT keeps its own wall-time limit
        x0, u_prev, d, r = self._probe_problem()
        self._set_sample(x0, u_prev, d, r)
        w0, lam_x0, lam_g0 = (np.asarray(v, dtype=float).ravel() for v in self._form.guess(self._p)[:3])
        per_iteration = math.inf
        for _ in range(2):  # the first call also allocates and warms the caches
            start = time.perf_counter()
            self._nlpsol(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=self._p, lbx=self._form.lbw, ubx=self._form.ubw,
                         lbg=self._bounds_g[0], ubg=self._bounds_g[1])
            elapsed = time.perf_counter() - start
            per_iteration = min(per_iteration, elapsed / max(int(self._nlpsol.stats().get("iter_count", 1)), 1))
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
    def objective(self, x0: float, u_prev: float, d: float, reference: Any, inputs: np.ndarray,
                  levels: np.ndarray, slacks: np.ndarray) -> float:
        """The NLP's objective at the trajectory ``inputs`` u_0..u_{N-1} [m^3/s], ``levels``
        x_1..x_N [m], ``slacks`` s_1..s_N [m], for the sample's data."""
        p = self.params
        self._set_sample(x0, u_prev, d, np.broadcast_to(np.asarray(reference, dtype=float), (self.N,)))
        v = (np.asarray(inputs, dtype=float) - p.q_min) / (p.q_max - p.q_min)
        f = ca.Function("objective", [self._form.nlp["x"], self._form.nlp["p"]], [self._form.nlp["f"]])
        return float(f(self._form.pack(v, levels, slacks), self._p))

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
        # the next start is tried after a failure (see _adjoint_guess, _sqp_function),
        # time permitting.
        starts = (COLD, COLD_OTHER) if self._cold else (WARM, COLD, COLD_OTHER)
        start = time.perf_counter()
        deadline = start + BUDGET_FILL * self.time_budget
        for mode in starts:
            start_mode[0] = mode
            flag = fn()
            ok = flag == 0 and fn.outputs[5][0] == 1.0
            if ok or time.perf_counter() > deadline:
                break
        w_opt, f_opt, lam_x_opt, lam_g_opt, kkt, _, inputs, levels = fn.outputs
        self._cold = not ok
        where = "compiled" if isinstance(fn, CompiledFunction) else "in-process"
        if not ok:
            rescued = self._solve_nlpsol(x0, u_prev, solver=self._rescue, cold=True)
            if rescued.success:  # the next sample warm-starts the SQP from IPOPT's solution
                w[:], lam_x[:], lam_g[:] = self._warm["x"], self._warm["lam_x"], self._warm["lam_g"]
                self._cold = False
                return replace(rescued, solver_status=f"converged (ipopt rescue of the {where} sqp)",
                               solve_time=time.perf_counter() - start)
        solve_time = time.perf_counter() - start
        if not ok:
            status = (f"not converged ({where} sqp): violation {kkt[0]:.2g}, gradient {kkt[1]:.2g}, "
                      f"complementarity {kkt[2]:.2g}")
            return MPCSolution(u=u_prev, success=False, status="failed", solver_status=status, iterations=-1,
                               cost=math.nan, solve_time=solve_time, levels=np.array([]), inputs=np.array([]))
        w[:], lam_x[:], lam_g[:] = w_opt, lam_x_opt, lam_g_opt
        return self._result(inputs.copy(), np.concatenate(([x0], levels)), u_prev, success=True, status="optimal",
                            solver_status=f"converged ({where} sqp)", iterations=-1, cost=float(f_opt[0]),
                            solve_time=solve_time)

    def _solve_nlpsol(self, x0: float, u_prev: float, solver: ca.Function | None = None,
                      cold: bool = False) -> MPCSolution:
        form, nlpsol = self._form, solver or self._nlpsol
        if cold or self._cold or self._warm is None:
            w0, lam_x0, lam_g0 = (np.asarray(v, dtype=float).ravel() for v in form.guess(self._p)[:3])
        else:
            w0, lam_x0, lam_g0 = (np.concatenate((v[b:], v[-b:])) for v, b in
                                  ((self._warm["x"], form.stage), (self._warm["lam_x"], form.stage),
                                   (self._warm["lam_g"], form.rows)))
        start = time.perf_counter()
        try:
            sol = nlpsol(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=self._p, lbx=form.lbw, ubx=form.ubw,
                         lbg=self._bounds_g[0], ubg=self._bounds_g[1])
            error = ""
        except RuntimeError as exc:  # e.g. an evaluation error raised inside CasADi
            sol, error = None, f"exception: {exc}"
        solve_time = time.perf_counter() - start
        try:
            stats = nlpsol.stats()
        except RuntimeError:  # CasADi cannot report a status it never set
            stats = {}
        solver_name = "ipopt" if nlpsol is not self._nlpsol else self.solver_name
        info = dict(solver_status=f"{solver_name}: {stats.get('return_status', error or 'no status')}",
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


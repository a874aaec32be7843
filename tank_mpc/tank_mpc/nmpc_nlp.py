"""The NMPC's NLP, built once per horizon with CasADi: multiple shooting on the design model
(:mod:`tank_mpc.nmpc_model`) with the input scaled to [0, 1], every number a parameter p (so
one NLP, and one compiled library, serves any weights, bounds and tank), in two layouts (the
interleaved one of the SQP and IPOPT, fatrop's optimal-control form); its cold starts, its KKT
residuals and the SQP's solver function with its warm and cold starts (docs/nmpc.md)."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.cost import STAGE_COST, WEIGHT_NAMES, weights
from tank_mpc.nmpc_model import design_step
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters

#: Tank parameters that enter the NLP as parameters.
TANK_FIELDS = ("k_v", "h_max", "R1", "R2", "q_min", "q_max", "T_s")
#: Settings that enter the NLP as parameters (after the weights).
LIMIT_FIELDS = ("dq_min", "dq_max", "h_min", "h_max")
#: Distance (scaled input) within which the cold start counts an input bound or rate row active.
ACTIVE_TOLERANCE = 1e-12


@dataclass(frozen=True)
class Formulation:
    """An NLP in w with parameters p, its bounds as functions of p, and the layout of w
    (``stage`` variables and ``rows`` constraints a stage; ``v``, ``x``: offsets of the
    scaled input v_k and the level x_{k+1} in a stage).
    ``guess(p) -> (w0, lam_x0, lam_g0, cost_lam_x0, cost_lam_g0)`` the cold starts (see
    :func:`adjoint_guess`)."""

    nlp: dict[str, Any]
    lbw: np.ndarray
    ubw: np.ndarray
    bounds_g: ca.Function
    guess: ca.Function
    stage: int
    rows: int
    v: int
    x: int

    @property
    def N(self) -> int:
        return self.nlp["x"].shape[0] // self.stage


class NLPParameters:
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
def stage_function() -> ca.Function:
    """One stage: (x_k, c_k, v_k, s_{k+1}, r_k, d, const) -> (stage cost l, predicted level
    f = x+(x_k, u_k, d)) with c_k the scaled previous input (u = q_min + q_span*v). The NLPs
    call it once a stage (building them from CasADi operations in Python took seconds at
    N = 400)."""
    x, c, v, s, r, d = (ca.SX.sym(name) for name in ("x", "c", "v", "s", "r", "d"))
    const = ca.SX.sym("const", NLPParameters.SIZE)
    w, tank, _ = NLPParameters.split(const)
    q_span = tank.q_max - tank.q_min
    u, u_prev = tank.q_min + q_span * v, tank.q_min + q_span * c
    return ca.Function("nmpc_stage", [x, c, v, s, r, d, const],
                       [STAGE_COST(x, r, u, u_prev, s, w), design_step(x, u, d, tank)],
                       ["x", "c", "v", "s", "r", "d", "const"], ["cost", "f"])


def rollout(p: NLPParameters) -> tuple[list[ca.SX], list[ca.SX]]:
    """The cold start's inputs v_0..v_{N-1} (scaled) and levels x_1..x_N: the input moves
    at the rate limit from u_{-1} towards the steady flow of each reference level,
    k_v*sqrt(r_k) - d (within the input bounds), and the levels follow through the design
    model. Holding u_{-1} instead drove the levels of a long horizon far below the tank
    (x_N = -64 m at N = 400 on a draining tank), where the slack penalty made the Hessian
    strongly indefinite and fatrop crawled for 100 iterations."""
    stage, tank, lim = stage_function(), p.tank, p.limits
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


def slack_guess(x: Any, lim: SimpleNamespace) -> Any:
    return ca.fmax(0.0, ca.fmax(lim.h_min - x, x - lim.h_max))


def interleaved_form(N: int) -> Formulation:
    """w = (v_k, x_{k+1}, s_{k+1})_k; rows (dynamics, rate, level >=, level <=)_k."""
    p = NLPParameters(N)
    lim, stage = p.limits, stage_function()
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
    return Formulation(nlp, lbw=np.tile([0.0, -inf, 0.0], N), ubw=np.tile([1.0, inf, inf], N),
                        bounds_g=bounds_g, guess=adjoint_guess(nlp, p, N), stage=3, rows=4, v=0, x=1)


def adjoint_guess(nlp: dict[str, Any], p: NLPParameters, N: int) -> ca.Function:
    """Cold starts of the interleaved NLP: the inputs and levels of :func:`rollout`, s
    at the level violation, with two sets of multipliers (CasADi's L = f + lam_g'g +
    lam_x'w): ``adjoint``, those that make the Lagrangian stationary there (stage by
    stage from the last: the slack's, the dynamics row's, then v_k's input bound or rate
    row, whichever is active with that sign), so that a rollout that is already optimal
    is recognised at once; ``cost``, only the slack bounds' (-rho_1), so that the first
    Hessian is the cost's. Why both, and which first: docs/nmpc.md, "Cold starts"."""
    lim = p.limits
    inputs, levels = rollout(p)
    w0 = ca.vertcat(*[ca.vertcat(v_k, x_k, slack_guess(x_k, lim)) for v_k, x_k in zip(inputs, levels)])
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


def optimal_control_form(N: int) -> Formulation:
    """w = (v_k, s_{k+1}, x_{k+1}, c_{k+1})_k, rows (x_{k+1} - f, c_{k+1} - v_k, v_k - c_k,
    f + s_{k+1}, f - s_{k+1})_k with f = x+(x_k, u_k, d), c_0 = v_{-1}: stage 0 has no
    state, every other stage the state (x_k, c_k), the controls (v_k, s_{k+1}) and 3
    stage constraints, as fatrop's structure options say. The previous input in the
    stage cost is the state c_k, so that each stage cost is one stage's."""
    p = NLPParameters(N)
    lim, stage = p.limits, stage_function()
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
    w0 = ca.vertcat(*[ca.vertcat(v_k, slack_guess(x_k, lim), x_k, v_k) for v_k, x_k in zip(*rollout(p))])
    lam_x0 = ca.repmat(ca.vertcat(0.0, -p.w[WEIGHT_NAMES.index("rho_1")], 0.0, 0.0), N)
    lam_g0 = ca.DM.zeros(5 * N)
    guess = ca.Function("cold_start", [p.vector], [w0, lam_x0, lam_g0, lam_x0, lam_g0],
                        ["p"], ["w0", "lam_x0", "lam_g0", "cost_lam_x0", "cost_lam_g0"])
    return Formulation(nlp, lbw=np.tile([0.0, 0.0, -inf, -inf], N), ubw=np.tile([1.0, inf, inf, inf], N),
                        bounds_g=ca.Function("bounds_g", [p.vector], [lbg, ubg]), guess=guess,
                        stage=4, rows=5, v=0, x=2)


def kkt_residuals(form: Formulation) -> ca.Function:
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



#: Start modes of the sqp solver function: the previous solution shifted by one stage,
#: the cold start with the multipliers chosen first, the cold start with the other ones
#: (:func:`sqp_function`).
WARM, COLD, COLD_OTHER = 0.0, 1.0, 2.0


def sqp_function(form: Formulation, solver: ca.Function, tolerance: float) -> ca.Function:
    """The sqp solver function: (p, w, lam_x, lam_g, start) -> (w*, f*, lam_x*, lam_g*, kkt,
    ok, u*, x*) where (w, lam_x, lam_g) is the previous solution, ``start`` one of
    :data:`WARM` (start from it, shifted by one stage), :data:`COLD`, :data:`COLD_OTHER`
    (the cold starts of ``form.guess``: the rollout with the adjoint multipliers where
    they already satisfy the KKT conditions within ``tolerance`` (the rollout is the
    solution), else with the cost's; ``COLD_OTHER`` the rollout with the other set);
    kkt the residuals of :func:`kkt_residuals` at the solution, ok 1 if they are all
    within ``tolerance`` and w* is finite, u* the inputs u_0..u_{N-1} [m^3/s] and x* the
    levels x_1..x_N [m]."""
    nw, ng = form.nlp["x"].shape[0], form.nlp["g"].shape[0]
    p = ca.MX.sym("p", form.nlp["p"].shape[0])
    w, lam_x, lam_g = ca.MX.sym("w", nw), ca.MX.sym("lam_x", nw), ca.MX.sym("lam_g", ng)
    mode = ca.MX.sym("start")

    def shift(vector: ca.MX, block: int) -> ca.MX:
        return ca.vertcat(vector[block:], vector[-block:])

    w0, lam_x0, lam_g0, cost_lam_x0, cost_lam_g0 = form.guess(p)
    residuals = kkt_residuals(form)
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
    q_min, q_max = (p[NLPParameters.tank_index(form.N, name)] for name in ("q_min", "q_max"))
    inputs = q_min + (q_max - q_min) * w_opt[form.v::form.stage]
    return ca.Function("tank_nmpc_sqp", [p, w, lam_x, lam_g, mode],
                       [w_opt, sol["f"], sol["lam_x"], sol["lam_g"], kkt, ok, inputs, w_opt[form.x::form.stage]],
                       ["p", "w", "lam_x", "lam_g", "start"],
                       ["w_opt", "f", "lam_x_opt", "lam_g_opt", "kkt", "ok", "u", "x"])

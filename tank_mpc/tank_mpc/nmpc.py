r"""Nonlinear MPC at run time: the NLP of :mod:`tank_mpc.nmpc_nlp` solved each sample within a
time budget, warm-started from the previous solution.

``sqp`` (default): CasADi's SQP with qrqp, its solver function compiled with the machine's C
compiler (:mod:`tank_mpc.compiled`; in-process until then, or without a compiler); warm start,
then the two cold starts; where all fail, IPOPT rescues the sample within the rest of the
budget. It serves horizons up to :data:`SQP_MAX_HORIZON`; longer ones are served by
``fatrop`` (structure-exploiting interior point). ``ipopt``: the tightly converged reference.
The iteration limit is capped at construction so that the measured iterations fit
:data:`BUDGET_FILL` of the time budget (``nmpc.time_budget``, default T_s/2); a configuration
that cannot run :data:`MIN_ITERATIONS` within it is refused. Why, and what was measured:
docs/nmpc.md.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.compiled import CompiledFunction, InProcessFunction, Source, build, compiler, generate, load
from tank_mpc.nmpc_model import design_step
from tank_mpc.nmpc_nlp import (
    COLD, COLD_OTHER, WARM, NLPParameters, interleaved_form, optimal_control_form, sqp_function,
)
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_mpc.solver_options import PLUGINS, nmpc_solver_options
from tank_plant.model import TankParameters

#: Solvers that :class:`NMPC` can be built with.
SOLVERS = tuple(PLUGINS)
#: Longest horizon that ``sqp`` serves; a longer one is served by ``fatrop``
#: (qrqp's sparse QR refactorisations and the size of the generated code grow
#: faster than N: the compiled SQP takes about as long as fatrop at N = 40).
SQP_MAX_HORIZON = 40
#: Fewest iterations a solve must be able to run within the time budget.
MIN_ITERATIONS = 3
#: Fraction of the time budget that the measured iterations may fill (the rest is
#: the margin for a loaded machine).
BUDGET_FILL = 0.5
#: Success threshold of the KKT residuals, as a multiple of ``nmpc.tolerance``.
KKT_FACTOR = 10.0


@dataclass(frozen=True)
class _Solvers:
    """What an NMPC builds from its solver, parameters, settings and time budget, shared by
    the NMPCs of one process built from the same ones (a fleet child builds 350 alike): the
    NLP's form, its solver, the iteration limit after the time-budget cap, the rescue
    solver, the SQP solver function and its generated code (:class:`tank_mpc.compiled.Source`)."""

    form: Any
    nlpsol: ca.Function
    max_iterations: int
    iteration_time: float
    rescue: ca.Function | None
    function: ca.Function | None
    source: Source | None


#: The solvers of the NMPCs built in this process, by (solver, params, settings, time budget, C compiler).
_SHARED: dict[tuple, _Solvers] = {}


class NMPC(RecedingHorizonController):
    """Nonlinear MPC (see the module docstring and docs/nmpc.md).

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
        self._p = np.concatenate((np.zeros(3 + settings.N), NLPParameters.constant(params, settings)))
        key = (self.solver_name, params, settings, self.time_budget, compiler())
        shared = _SHARED.get(key)
        if shared is None:
            self._form = (optimal_control_form if self.solver_name == "fatrop" else interleaved_form)(settings.N)
            self.max_iterations = settings.nmpc_max_iter
            self._build_nlpsol(self.max_iterations)
            self._cap_iterations()
        else:
            self._form, self._nlpsol = shared.form, shared.nlpsol
            self.max_iterations, self.iteration_time = shared.max_iterations, shared.iteration_time
            if not math.isnan(self.iteration_time):
                self._set_sample(*self._probe_problem())  # as the cap's probe leaves it
            self._bounds_g = [np.asarray(b, dtype=float).ravel() for b in self._form.bounds_g(self._p)]
        self._build_function(shared)
        if shared is None:
            _SHARED[key] = _Solvers(self._form, self._nlpsol, self.max_iterations, self.iteration_time,
                                    getattr(self, "_rescue", None), self._function, self._source)
        self._cold = True
        self._warm: dict[str, np.ndarray] | None = None

    # -- construction ------------------------------------------------------------------------
    def _build_nlpsol(self, max_iter: int) -> None:
        options = nmpc_solver_options(self.solver_name, self.settings, max_iter, self.time_budget)
        self._nlpsol = ca.nlpsol("nmpc", PLUGINS[self.solver_name], self._form.nlp, options)
        self._bounds_g = [np.asarray(b, dtype=float).ravel() for b in self._form.bounds_g(self._p)]

    def _build_function(self, shared: _Solvers | None = None) -> None:
        """For sqp: the solver function in-process, and its compiled library loaded from
        the cache or compiled in a background thread (adopted by a later solve). With
        ``shared`` (an NMPC of this process built from the same inputs), its functions and,
        once compiled, its library: the same code, with buffers and memory of its own."""
        self._fn: InProcessFunction | CompiledFunction | None = None
        self._compiling: threading.Thread | None = None
        self._compiled: CompiledFunction | None = None
        self._function: ca.Function | None = None
        self._source: Source | None = None
        if self.solver_name != "sqp":
            return
        if shared is None:
            # The rescue of a solve that the SQP cannot finish from any start (docs/nmpc.md, "Solvers").
            self._rescue = ca.nlpsol("nmpc_rescue", PLUGINS["ipopt"], self._form.nlp,
                                     nmpc_solver_options("ipopt", self.settings, self.max_iterations,
                                                         BUDGET_FILL * self.time_budget, pass_through=False))
            function = sqp_function(self._form, self._nlpsol, KKT_FACTOR * self.settings.nmpc_tol)
        else:
            self._rescue, function = shared.rescue, shared.function
        self._function = function
        self._fn = InProcessFunction(function)
        self._fn.inputs[0][:] = self._p
        if shared is not None and shared.source is not None and shared.source.library.exists():
            self._source = shared.source
            self._compiled = load(shared.source)
            self._adopt(self._compiled)
            return
        source = self._source = generate(function)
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
        that it fits :data:`BUDGET_FILL` of the time budget (docs/nmpc.md, "Time budget")."""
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
        # the next start is tried after a failure (see adjoint_guess, sqp_function),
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

"""The same NMPC problem set up in do-mpc with its default IPOPT, for comparison.

Model: ``do_mpc.model.Model('discrete')`` with the NMPC's design model,
:func:`tank_mpc.nmpc_model.design_step` (Euler with the same smooth level floor), states ``h`` and
``u_last`` (the previous input, so the rate bounds can be written; do-mpc's
constraints cannot see ``u_prev``), input ``q``, time-varying parameters ``r``
(the reference preview) and ``d`` (the disturbance estimate, held over the
horizon). Same cost: lterm ``Q_x*(h - r)^2`` and ``set_rterm(q=Q_u)`` (do-mpc's
rate term, ``u_{-1}`` taken from ``mpc.u0``, set to u_prev before each step), no
terminal cost. Same bounds: ``q`` in [q_min, q_max] as input bounds, the rates as
hard ``set_nl_cons``. Level bounds: **soft** ``set_nl_cons`` on the predicted
level x_{k+1} = design_step(x_k, u_k, d) for k = 0..N-1 (i.e. x_1..x_N, as ours),
``soft_constraint=True`` with ``penalty_term_cons = rho_1``: do-mpc's slack is
penalised linearly only, so the quadratic weight rho_2 of ours has no
counterpart; both are exact penalties, so wherever no slack is needed the two
problems have the same solution. Horizon and step: ``n_horizon = N``,
``t_step = T_s``. Solver: do-mpc's default (IPOPT with CasADi's defaults),
output silenced with ``settings.supress_ipopt_output()``; ``record_time`` on so
that IPOPT's own time is reported beside the time of ``make_step``.
"""
from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from bench.problems import Problem
from tank_mpc.settings import MPCSettings
from tank_mpc.nmpc_model import design_step
from tank_plant.model import TankParameters

with warnings.catch_warnings():
    # do-mpc announces at import that its optional features (ONNX, OPC UA, torch) are absent.
    warnings.simplefilter("ignore", UserWarning)
    import do_mpc

#: casadi 3.8 notes (once) that do-mpc calls numpy functions on casadi values (legacy behaviour, as intended).
_CASADI_NUMPY_NOTICE = r"\s*casadi: a numpy function was called on a casadi value"


@contextlib.contextmanager
def _casadi_numpy_notice_silenced() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_CASADI_NUMPY_NOTICE, category=FutureWarning)
        yield


@dataclass(frozen=True)
class StepResult:
    """``u0`` [m^3/s]; ``wall`` [s] around ``make_step``; ``solver`` [s] IPOPT's
    ``t_wall_total``; ``success`` IPOPT's."""

    u0: float
    wall: float
    solver: float
    success: bool


class DoMpcNMPC:
    """The NMPC problem in do-mpc (see the module docstring)."""

    def __init__(self, params: TankParameters, settings: MPCSettings) -> None:
        self._problem: Problem | None = None
        self.mpc = self._build(self._model(params), params, settings)
        self._fresh = True

    @staticmethod
    def _model(params: TankParameters) -> do_mpc.model.Model:
        model = do_mpc.model.Model("discrete")
        h = model.set_variable("_x", "h")
        model.set_variable("_x", "u_last")
        q = model.set_variable("_u", "q")
        model.set_variable("_tvp", "r")
        d = model.set_variable("_tvp", "d")
        model.set_expression("h_next", design_step(h, q, d, params))
        model.set_rhs("h", model.aux["h_next"])
        model.set_rhs("u_last", q)
        model.setup()
        return model

    def _build(self, model: do_mpc.model.Model, params: TankParameters, st: MPCSettings) -> do_mpc.controller.MPC:
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = st.N
        mpc.settings.t_step = params.T_s
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        mpc.settings.nlpsol_opts["record_time"] = True  # only adds t_wall_total to the stats
        mpc.set_objective(lterm=st.Q_x * (model.x["h"] - model.tvp["r"]) ** 2, mterm=0 * model.x["h"])
        mpc.set_rterm(q=st.Q_u)
        self._constrain(mpc, model, params, st)
        mpc.set_tvp_fun(self._tvp_function(mpc, st.N))
        with _casadi_numpy_notice_silenced():
            mpc.setup()
        return mpc

    @staticmethod
    def _constrain(mpc: do_mpc.controller.MPC, model: do_mpc.model.Model, params: TankParameters,
                   st: MPCSettings) -> None:
        """Input bounds, hard rate bounds, soft level bounds on the predicted level."""
        q, u_last, h_next = model.u["q"], model.x["u_last"], model.aux["h_next"]
        mpc.bounds["lower", "_u", "q"] = params.q_min
        mpc.bounds["upper", "_u", "q"] = params.q_max
        mpc.set_nl_cons("rate_up", q - u_last, ub=st.dq_max)
        mpc.set_nl_cons("rate_down", u_last - q, ub=-st.dq_min)
        mpc.set_nl_cons("level_max", h_next, ub=st.h_max, soft_constraint=True, penalty_term_cons=st.rho_1)
        mpc.set_nl_cons("level_min", -h_next, ub=-st.h_min, soft_constraint=True, penalty_term_cons=st.rho_1)

    def _tvp_function(self, mpc: do_mpc.controller.MPC, N: int):
        """tvp_fun giving the current problem's preview r_k (r_{N-1} again at k = N) and d."""
        template = mpc.get_tvp_template()

        def tvp_fun(t_now: float):
            p = self._problem
            if p is not None:
                for k in range(N + 1):
                    template["_tvp", k, "r"] = p.r[min(k, N - 1)]
                    template["_tvp", k, "d"] = p.d
            return template

        return tvp_fun

    def reset(self) -> None:
        """Start the next solve from the initial guess (the current state held) instead
        of do-mpc's own warm start (its previous solution)."""
        self._fresh = True

    def solve(self, problem: Problem) -> StepResult:
        """One ``make_step`` on ``problem``; its history is cleared (untimed) so it never grows."""
        mpc = self.mpc
        self._problem = problem
        x0 = np.array([[problem.x0], [problem.u_prev]])
        mpc.x0 = x0
        mpc.u0 = np.array([[problem.u_prev]])
        if self._fresh:
            mpc.set_initial_guess()
            self._fresh = False
        mpc.reset_history()
        with _casadi_numpy_notice_silenced():
            start = time.perf_counter()
            u = mpc.make_step(x0)
            wall = time.perf_counter() - start
        stats = mpc.solver_stats
        return StepResult(float(np.asarray(u).ravel()[0]), wall, float(stats.get("t_wall_total", np.nan)),
                          bool(stats.get("success", False)))

r"""Linear MPC on the zero-order-hold linearisation, a QP built once for OSQP.

Sparse formulation in deviation variables dx = h - h_L with absolute inputs at
the interface: v = (u_0, dx_1, s_1, ..., u_{N-1}, dx_N, s_N)::

    min 1/2 v' P v + q' v    s.t.  l <= A v <= u

* dynamics rows   dx_{k+1} - a_d dx_k - b_d u_k = b_d (d - q_L)   (k = 0: + a_d dx_0)
* rate rows       dq_min <= u_k - u_{k-1} <= dq_max              (k = 0: u_{-1} = u_prev)
* soft level rows dx_k + s_k >= h_min - h_L,  dx_k - s_k <= h_max - h_L
* bound rows      q_min <= u_k <= q_max,  s_k >= 0

The input is scaled, u_k = q_span * v_u (q_span = q_max - q_min), so that all
variables are O(1) and OSQP converges in few iterations.

The cost is the stage cost :data:`tank_mpc.cost.STAGE_COST` summed over the horizon
(:func:`tank_mpc.cost.horizon_cost`) on the levels h_L + dx_k, written on these
variables in CasADi; at build time automatic differentiation gives its Hessian
P = d^2J/dv^2 (constant) and its gradient at v = 0, q = q_0 + G*pp, affine in the
sample's parameters pp = (dx_0, u_{-1}, r_0..r_{N-1}) (q_0 and G constant), so that
J(v) = 1/2 v'Pv + q'v + J(0) exactly.
P and A are constant (they hold only a_d, b_d and the weights) and are
factorised once; each sample only q, l and u change (x_0, u_{-1}, d, r_k), and
only their entries that depend on the sample are written (into copies of
constant templates). The solution is polished (exact active set) and OSQP
warm-starts from the previous one.
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from tank_mpc.base import RecedingHorizonController
from tank_mpc.cost import horizon_cost, weights
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_mpc.solver_options import osqp_options
from tank_plant.model import LinearModel, TankParameters, linearise


class LMPC(RecedingHorizonController):
    """Linear MPC (see the module docstring)."""

    name = "lmpc"

    def __init__(self, params: TankParameters, settings: MPCSettings, model: LinearModel | None = None) -> None:
        super().__init__(params, settings)
        self.model = linearise(params) if model is None else model
        N, m, st = settings.N, self.model, settings
        n = 3 * N
        iu, ix, isl = np.arange(0, n, 3), np.arange(1, n, 3), np.arange(2, n, 3)
        self._iu, self._ix, self._isl = iu, ix, isl
        scale = np.ones(n)
        scale[iu] = params.q_max - params.q_min
        self._scale = scale
        P, self._q0, self._q_gain = self._quadratic_cost(scale)
        rows: list[dict[int, float]] = []
        for k in range(N):
            dyn = {ix[k]: 1.0, iu[k]: -m.b_d}
            if k >= 1:
                dyn[ix[k - 1]] = -m.a_d
            rate = {iu[k]: 1.0}
            if k >= 1:
                rate[iu[k - 1]] = -1.0
            rows += [dyn, rate, {ix[k]: 1.0, isl[k]: 1.0}, {ix[k]: 1.0, isl[k]: -1.0}, {iu[k]: 1.0}, {isl[k]: 1.0}]
        A = sp.lil_matrix((len(rows), n))
        for i, row in enumerate(rows):
            for j, value in row.items():
                A[i, j] = value
        self._rows_per_stage = 6
        self._P = sp.triu(P, format="csc")
        self._A = (A.tocsc() @ sp.diags(scale)).tocsc()
        self._osqp_options = osqp_options(st)
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P, np.zeros(n), self._A, np.zeros(len(rows)), np.zeros(len(rows)),
            **self._osqp_options,
        )
        self._templates(params)

    def _quadratic_cost(self, scale: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray, tuple[np.ndarray, ...]]:
        """P, q_0 and the nonzeros (rows, columns, values) of G of the module docstring, by
        automatic differentiation of the horizon cost on the scaled variables v."""
        N, m = self.N, self.model
        v = ca.SX.sym("v", 3 * N)
        pp = ca.SX.sym("pp", N + 2)  # dx_0, u_{-1}, r_0..r_{N-1}
        dx0, u_prev, r = pp[0], pp[1], pp[2:]
        x = v[self._ix]
        levels = [m.h_L + dx0] + [m.h_L + x[k] for k in range(N - 1)]
        inputs = [scale[i] * v[i] for i in self._iu]
        cost = horizon_cost(levels, ca.vertsplit(r), inputs, u_prev, ca.vertsplit(v[self._isl]), weights(self.settings))
        hessian, gradient = ca.hessian(cost, v)
        gradient_at_0 = ca.substitute(gradient, v, ca.DM.zeros(3 * N))
        derivatives = ca.Function("lmpc_cost_derivatives", [pp], [hessian, gradient_at_0, ca.jacobian(gradient_at_0, pp)])
        P, q0, G = derivatives(ca.DM.zeros(N + 2))
        G = sp.csc_matrix(G.sparse())
        G.eliminate_zeros()
        coo = G.tocoo()
        return sp.csc_matrix(P.sparse()), np.asarray(q0, dtype=float).ravel(), (coo.row, coo.col, coo.data)

    def _templates(self, p: TankParameters) -> None:
        """The constant parts of l, u and the indices of the entries that change."""
        N, m, st, inf = self.N, self.model, self.settings, np.inf
        self._pp = np.zeros(N + 2)
        self._l_template = np.tile([0.0, st.dq_min, st.h_min - m.h_L, -inf, p.q_min, 0.0], N)
        self._u_template = np.tile([0.0, st.dq_max, inf, st.h_max - m.h_L, p.q_max, inf], N)
        self._dyn_rows = np.arange(0, self._rows_per_stage * N, self._rows_per_stage)

    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        m = self.model
        dx = [x0 - m.h_L]
        for u_k in inputs:
            dx.append(m.step(dx[-1], float(u_k) - m.q_L, d))
        return np.array(dx) + m.h_L

    def _reset_solver(self) -> None:
        self._solver.update_settings(rho=self._osqp_options["rho"])  # forget the rho adapted to earlier problems
        self._solver.warm_start(x=np.zeros(3 * self.N), y=np.zeros(self._A.shape[0]))

    def _vectors(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> tuple[np.ndarray, ...]:
        """q (scaled) = q_0 + G*pp, l, u of this sample: dynamics rows b_d*(d - q_L)
        (+ a_d*dx_0 at k = 0), the k = 0 rate row shifted by u_prev."""
        m, pp = self.model, self._pp
        pp[0], pp[1], pp[2:] = x0 - m.h_L, u_prev, r
        rows, columns, values = self._q_gain
        q = self._q0 + np.bincount(rows, weights=values * pp[columns], minlength=self._q0.size)
        l, u = self._l_template.copy(), self._u_template.copy()
        l[self._dyn_rows] = u[self._dyn_rows] = m.b_d * (d - m.q_L)
        l[0] = u[0] = l[0] + m.a_d * (x0 - m.h_L)
        l[1] += u_prev
        u[1] += u_prev
        return q, l, u

    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        q, l, u = self._vectors(x0, u_prev, d, r)
        start = time.perf_counter()
        self._solver.update(q=q, l=l, u=u)
        res = self._solver.solve(raise_error=False)
        solve_time = time.perf_counter() - start
        status = res.info.status
        info = dict(solver_status=str(status), iterations=int(res.info.iter), solve_time=solve_time)
        v = None if res.x is None else np.asarray(res.x, dtype=float) * self._scale
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED or v is None or not np.all(np.isfinite(v)):
            return MPCSolution(u=u_prev, success=False, status="failed", cost=float("nan"),
                               levels=np.array([]), inputs=np.array([]), **info)
        levels = np.concatenate(([x0], v[self._ix] + self.model.h_L))
        return self._result(v[self._iu], levels, u_prev, success=True, status="optimal",
                            cost=float(res.info.obj_val), **info)

r"""Successive-linearisation MPC (linear time-varying), one sparse QP a sample for OSQP.

SPEC section 7. At sample t, with x_0 = h_hat(t), u_{-1} = u(t - T_s) and d = d_hat(t):

1. Nominal inputs: the previous optimal inputs shifted by one sample,
   ubar = (u*_1, ..., u*_{N-1}, u*_{N-1}); at the first sample, after a failure
   and after :meth:`reset`, u_{-1} held: ubar_k = u_{-1}.
2. Nominal levels by the Euler design model f = :func:`tank_plant.model.euler_step`:
   xbar_0 = x_0, xbar_{k+1} = f(xbar_k, ubar_k, d).
3. Linearisation of that same f along (xbar, ubar) by automatic differentiation,
   A_k = df/dx (xbar_k, ubar_k, d) [-], B_k = df/du (xbar_k, ubar_k, d) [s/m^2]::

       x_{k+1} = f_k + A_k (x_k - xbar_k) + B_k (u_k - ubar_k),   f_k = f(xbar_k, ubar_k, d)

   One CasADi function (:attr:`LTVMPC.linearisation`, a ``mapaccum`` of the stage
   function over N stages) returns xbar_1..xbar_N, A_0..A_{N-1}, B_0..B_{N-1} at once.
4. One QP with the cost and constraints of :mod:`tank_mpc.settings` (the NMPC's and
   LMPC's: tracking, input-rate, soft level bounds with slacks s_k and weights
   rho_1, rho_2, input and rate bounds). No iteration within a sample.

QP in absolute units, v = (u_0, x_1, s_1, ..., u_{N-1}, x_N, s_N), the inputs scaled,
u_k = q_span * v_u (q_span = q_max - q_min), as in the LMPC::

    min 1/2 v' P v + q' v    s.t.  l <= A v <= u

* dynamics rows   x_{k+1} - A_k x_k - B_k u_k = f_k - A_k xbar_k - B_k ubar_k
                  (k = 0: x_0 = xbar_0 is fixed, the row is x_1 - B_0 u_0 = f_0 - B_0 ubar_0)
* rate rows       dq_min <= u_k - u_{k-1} <= dq_max              (k = 0: u_{-1} = u_prev)
* soft level rows x_k + s_k >= h_min,  x_k - s_k <= h_max        (k = 1..N)
* bound rows      q_min <= u_k <= q_max,  s_k >= 0

P is constant (the weights only). The sparsity of A is fixed when the controller is
built (``setup`` once): every sample only the 2N - 1 entries that hold A_k and B_k
and the vectors q, l, u change.

Steps 1-3 and the QP data are one CasADi function of the sample,
:meth:`LTVMPC.qp_data_function`: (x_0, u_{-1}, d, r_0..r_{N-1}, the last plan) ->
(all values of A in OSQP's order ``Ax``, q, l, u, the linearisation, the part of the
cost that does not depend on v, whether the linearisation is finite). It calls
:attr:`LTVMPC.linearisation` (so the linear model stays the AD derivative of
:func:`euler_step`) and is compiled with the machine's C compiler
(:mod:`tank_mpc.compiled`, cached per user; in-process where there is no compiler),
with input and output buffers allocated once: a sample writes x_0, u_{-1}, d, r into
the input buffer, calls it and hands the output buffers to OSQP as they are. The new
A forces one refactorisation of OSQP's KKT matrix a sample. The solution is polished
and OSQP is warm-started from the previous primal-dual solution shifted by one stage.
Solver limits are the LMPC's (``lmpc.max_iterations``, ``lmpc.tolerance``).
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from tank_mpc.base import RecedingHorizonController
from tank_mpc.compiled import CompiledFunction, InProcessFunction, load_shared
from tank_mpc.settings import MPCSettings, MPCSolution
from tank_mpc.solver_options import osqp_options
from tank_plant.model import TankParameters, euler_step

#: Rows of the QP per stage: dynamics, rate, level >=, level <=, input bound, slack >= 0.
ROWS_PER_STAGE = 6
#: Variables of the QP per stage: u_k (scaled), x_{k+1}, s_{k+1}.
VARIABLES_PER_STAGE = 3
#: Leading entries of the QP data function's input: x_0, u_{-1}, d (then r_0..r_{N-1}, the plan).
SAMPLE_DATA = 3
#: The largest finite double: |z| <= FLOAT_MAX is false exactly for z = +-inf and NaN.
FLOAT_MAX = float(np.finfo(float).max)


def euler_linearisation(params: TankParameters, N: int) -> ca.Function:
    r"""``(x_0, ubar[N], d) -> (xbar[N], A[N], B[N])`` (row vectors): the Euler design
    model rolled out from x_0 under ubar, xbar_{k+1} = f(xbar_k, ubar_k, d) (k = 0..N-1,
    so xbar holds xbar_1..xbar_N), and its Jacobians A_k = df/dx, B_k = df/du at
    (xbar_k, ubar_k, d) by automatic differentiation of :func:`euler_step`."""
    x, u, d = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("d")
    f = euler_step(x, u, d, params)
    stage = ca.Function("euler_stage", [x, u, d], [f, ca.jacobian(f, x), ca.jacobian(f, u)],
                        ["x", "u", "d"], ["f", "A", "B"])
    rollout = stage.mapaccum("euler_rollout", N)  # f feeds back into x; A, B are stacked
    x0, ubar, d_sym = ca.SX.sym("x0"), ca.SX.sym("ubar", 1, N), ca.SX.sym("d")
    xbar, A, B = rollout(x0, ubar, ca.repmat(d_sym, 1, N))
    return ca.Function("euler_linearisation", [x0, ubar, d_sym], [xbar, A, B],
                       ["x0", "ubar", "d"], ["xbar", "A", "B"])


class LTVMPC(RecedingHorizonController):
    """Successive-linearisation (LTV) MPC (see the module docstring)."""

    name = "ltv"

    def __init__(self, params: TankParameters, settings: MPCSettings) -> None:
        super().__init__(params, settings)
        N = settings.N
        n = VARIABLES_PER_STAGE * N
        self._iu, self._ix, self._isl = (np.arange(j, n, VARIABLES_PER_STAGE) for j in range(3))
        self.linearisation = euler_linearisation(params, N)
        self._q_span = params.q_max - params.q_min
        scale = np.ones(n)
        scale[self._iu] = self._q_span
        self._scale = scale
        self._P = self._cost_matrix()
        self._A, self._iA, self._iB = self._constraint_matrix()
        self._templates()
        # built once per process for these params and settings (a fleet child has 350 alike)
        self._fn: CompiledFunction | InProcessFunction = load_shared(("ltv", params, settings),
                                                                     self.qp_data_function)
        self._data = self._fn.inputs[0]  # x_0, u_{-1}, d, r_0..r_{N-1}, the last plan
        self._r = slice(SAMPLE_DATA, SAMPLE_DATA + N)
        self._plan = self._data[SAMPLE_DATA + N:]  # a view: the plan is written in place
        self._Ax, self._qv, self._lv, self._uv, self._lin, self._scalars = self._fn.outputs
        self._osqp_options = osqp_options(settings)
        self._setup_solver()
        self._planned = False  # the plan buffer holds the optimal inputs of the last successful solve
        self._linearised = False  # the linearisation buffer holds a sample's
        self._warm = False  # the warm-start buffers hold the last solution, shifted
        self._x_warm = np.zeros(n)
        self._y_warm = np.zeros(ROWS_PER_STAGE * N)

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """The QP data function is compiled (or found in the cache) at construction."""
        return isinstance(self._fn, CompiledFunction)

    # -- constant structure ----------------------------------------------------------------
    def _cost_matrix(self) -> sp.csc_matrix:
        """Upper triangle of P (scaled): 2*Q_x on x_1..x_{N-1}, 2*Q_u on the input
        differences (u_{-1} is data), 2*rho_2 on the slacks (OSQP minimises 1/2 v'Pv)."""
        N, st = self.N, self.settings
        iu, ix, isl = self._iu, self._ix, self._isl
        P = sp.lil_matrix((VARIABLES_PER_STAGE * N,) * 2)
        for k in range(N):
            if k + 1 <= N - 1:
                P[ix[k], ix[k]] += 2.0 * st.Q_x
            P[isl[k], isl[k]] += 2.0 * st.rho_2
            P[iu[k], iu[k]] += 2.0 * st.Q_u
            if k >= 1:
                P[iu[k - 1], iu[k - 1]] += 2.0 * st.Q_u
                P[iu[k], iu[k - 1]] -= 2.0 * st.Q_u
                P[iu[k - 1], iu[k]] -= 2.0 * st.Q_u
        D = sp.diags(self._scale)
        return sp.triu((D @ P.tocsc() @ D).tocsc(), format="csc")

    def _constraint_matrix(self) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
        """A (scaled) with its fixed sparsity, and the indices into ``A.data`` of the
        entries -A_k (k = 1..N-1, column of x_k) and -B_k*q_span (k = 0..N-1, column of
        u_k) of the dynamics rows. The placeholders are non-zero, so that no entry is
        dropped from the structure whatever A_k, B_k become."""
        N = self.N
        iu, ix, isl = self._iu, self._ix, self._isl
        rows, cols, vals, tags = [], [], [], []  # tag: 0 constant, k+1 for A_k, -(k+1) for B_k

        def entry(r: int, c: int, v: float, tag: int = 0) -> None:
            rows.append(r)
            cols.append(c)
            vals.append(v)
            tags.append(tag)

        for k in range(N):
            r = ROWS_PER_STAGE * k
            entry(r, ix[k], 1.0)
            entry(r, iu[k], -self._q_span, -(k + 1))
            if k >= 1:
                entry(r, ix[k - 1], -1.0, k)
            entry(r + 1, iu[k], self._q_span)
            if k >= 1:
                entry(r + 1, iu[k - 1], -self._q_span)
            entry(r + 2, ix[k], 1.0)
            entry(r + 2, isl[k], 1.0)
            entry(r + 3, ix[k], 1.0)
            entry(r + 3, isl[k], -1.0)
            entry(r + 4, iu[k], self._q_span)
            entry(r + 5, isl[k], 1.0)
        shape = (ROWS_PER_STAGE * N, VARIABLES_PER_STAGE * N)
        A = sp.csc_matrix((vals, (rows, cols)), shape=shape)
        # The position in A.data of each triplet: the same triplets with values 1..nnz.
        order = sp.csc_matrix((np.arange(1, len(vals) + 1, dtype=float), (rows, cols)), shape=shape)
        if A.nnz != len(vals) or not np.array_equal(A.indices, order.indices):
            raise RuntimeError("LTV QP: duplicate entries in the constraint matrix")
        position = np.empty(len(vals), dtype=int)
        position[order.data.astype(int) - 1] = np.arange(len(vals))
        tags_arr = np.array(tags)
        iA = np.array([position[np.flatnonzero(tags_arr == k)[0]] for k in range(1, N)], dtype=int)
        iB = np.array([position[np.flatnonzero(tags_arr == -(k + 1))[0]] for k in range(N)], dtype=int)
        return A, iA, iB

    def _templates(self) -> None:
        """The constant parts of q, l, u."""
        N, st, p, inf = self.N, self.settings, self.params, np.inf
        q = np.zeros(VARIABLES_PER_STAGE * N)
        q[self._isl] = st.rho_1
        self._q_template = q * self._scale
        self._q_ref_gain = -2.0 * st.Q_x  # times r_k, on x_k (k = 1..N-1)
        self._q_rate_gain = -2.0 * st.Q_u * self._q_span  # times u_{-1}, on u_0
        self._l_template = np.tile([0.0, st.dq_min, st.h_min, -inf, p.q_min, 0.0], N)
        self._u_template = np.tile([0.0, st.dq_max, inf, st.h_max, p.q_max, inf], N)
        self._dyn_rows = np.arange(0, ROWS_PER_STAGE * N, ROWS_PER_STAGE)

    def qp_data_function(self) -> ca.Function:
        r"""``(x_0, u_{-1}, d, r_0..r_{N-1}, plan_0..plan_{N-1}) -> (Ax, q, l, u, lin, scalars)``:
        the QP data of a sample (module docstring) from its data and the last plan (the
        clipped optimal inputs [m^3/s] of the last solve, or u_{-1} N times), with
        ubar = (plan_1, ..., plan_{N-1}, plan_{N-1}) and the linearisation of
        :attr:`linearisation` along it:

        * ``Ax``: the values of A (scaled) in the order of ``A.data``, -A_k and -B_k*q_span
          in the dynamics rows, the constant entries elsewhere;
        * ``q``: 0 but -2*Q_x*r_k on x_k (k = 1..N-1), -2*Q_u*q_span*u_{-1} on u_0, rho_1 on s_k;
        * ``l``, ``u``: c_k = f_k - A_k xbar_k - B_k ubar_k (c_0 = f_0 - B_0 ubar_0) on the
          dynamics rows, dq_min + u_{-1}, dq_max + u_{-1} on the k = 0 rate row, the bounds elsewhere;
        * ``lin``: xbar_0..xbar_N [m], ubar [m^3/s], A_0..A_{N-1} [-], B_0..B_{N-1} [s/m^2];
        * ``scalars``: the cost terms without v, Q_x*(x_0 - r_0)^2 + Q_x*sum_{k=1}^{N-1} r_k^2
          + Q_u*u_{-1}^2, and 1 if all A_k, B_k, c_k are finite, else 0.
        """
        N, st = self.N, self.settings
        data = ca.SX.sym("data", SAMPLE_DATA + 2 * N)
        x0, u_prev, d = data[0], data[1], data[2]
        r, plan = data[SAMPLE_DATA:SAMPLE_DATA + N], data[SAMPLE_DATA + N:]
        ubar = ca.vertcat(plan[1:], plan[N - 1])
        xbar, A_k, B_k = (v.T for v in self.linearisation(x0, ubar.T, d))  # xbar_1..xbar_N
        c = xbar - A_k * ca.vertcat(x0, xbar[:N - 1]) - B_k * ubar
        c[0] += A_k[0] * x0  # x_0 = xbar_0 is data: c_0 = f_0 - B_0 ubar_0
        Ax = [ca.SX(value) for value in self._A.data]
        for k in range(1, N):
            Ax[self._iA[k - 1]] = -A_k[k]
        for k in range(N):
            Ax[self._iB[k]] = -B_k[k] * self._q_span
        q = [ca.SX(value) for value in self._q_template]
        for k in range(N - 1):
            q[self._ix[k]] = self._q_ref_gain * r[k + 1]
        q[self._iu[0]] = self._q_rate_gain * u_prev
        lower = [ca.SX(value) for value in self._l_template]
        upper = [ca.SX(value) for value in self._u_template]
        for k, row in enumerate(self._dyn_rows):
            lower[row] = upper[row] = c[k]
        lower[1] = st.dq_min + u_prev
        upper[1] = st.dq_max + u_prev
        constant = st.Q_x * ((x0 - r[0]) ** 2 + ca.sumsqr(r[1:])) + st.Q_u * u_prev ** 2
        finite = ca.logic_all(ca.fabs(ca.vertcat(A_k, B_k, c)) <= FLOAT_MAX)
        return ca.Function("ltv_qp_data", [data],
                           [ca.vertcat(*Ax), ca.vertcat(*q), ca.vertcat(*lower), ca.vertcat(*upper),
                            ca.vertcat(x0, xbar, ubar, A_k, B_k), ca.vertcat(constant, finite)],
                           ["data"], ["Ax", "q", "l", "u", "lin", "scalars"])

    # -- per sample ------------------------------------------------------------------------
    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        levels = [x0]
        for u_k in inputs:
            levels.append(float(euler_step(levels[-1], float(u_k), d, self.params)))
        return np.array(levels)

    def _setup_solver(self) -> None:
        """A new OSQP solver on the constant structure (its data is updated every sample)."""
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P, self._q_template.copy(), self._A, self._l_template.copy(), self._u_template.copy(),
            **self._osqp_options,
        )

    def _reset_solver(self) -> None:
        """Forget the plan and the warm start. The solver is set up anew: its matrix, scaling and
        step size adapted to the last sample's linearisation are gone, as in a new controller."""
        self._planned = False
        self._warm = False
        self._setup_solver()

    @property
    def last_linearisation(self) -> dict[str, np.ndarray]:
        """The linearisation of the last sample (empty before the first): xbar_0..xbar_N,
        ubar, A_k, B_k (copies)."""
        if not self._linearised:
            return {}
        N, lin = self.N, self._lin
        return {"xbar": lin[:N + 1].copy(), "ubar": lin[N + 1:2 * N + 1].copy(),
                "A": lin[2 * N + 1:3 * N + 1].copy(), "B": lin[3 * N + 1:].copy()}

    def constraint_matrix(self) -> sp.csc_matrix:
        """The QP's constraint matrix of the last sample, unscaled (inputs in m^3/s)."""
        A = self._A.copy()
        return (A @ sp.diags(1.0 / self._scale)).tocsc()

    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        start = time.perf_counter()
        data = self._data
        data[0], data[1], data[2] = x0, u_prev, d
        data[self._r] = r
        if not self._planned:
            self._plan[:] = u_prev
        flag = self._fn()
        self._linearised = True
        if flag != 0 or not self._scalars[1]:
            return MPCSolution(u=u_prev, success=False, status="failed", solver_status="non-finite linearisation",
                               iterations=0, cost=float("nan"), solve_time=time.perf_counter() - start,
                               levels=np.array([]), inputs=np.array([]))
        self._A.data[:] = self._Ax
        self._solver.update(Ax=self._Ax, q=self._qv, l=self._lv, u=self._uv)
        if self._warm:
            self._solver.warm_start(x=self._x_warm, y=self._y_warm)
        res = self._solver.solve(raise_error=False)
        solve_time = time.perf_counter() - start
        info = dict(solver_status=str(res.info.status), iterations=int(res.info.iter), solve_time=solve_time)
        x = None if res.x is None else np.asarray(res.x, dtype=float)
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED or x is None or not np.isfinite(x).all():
            return MPCSolution(u=u_prev, success=False, status="failed", cost=float("nan"),
                               levels=np.array([]), inputs=np.array([]), **info)
        inputs = x[::VARIABLES_PER_STAGE] * self._q_span
        np.clip(inputs, self.params.q_min, self.params.q_max, out=self._plan)
        self._planned = True
        self._shift_into_warm_start(x, np.asarray(res.y, dtype=float))
        levels = np.empty(self.N + 1)
        levels[0] = x0
        levels[1:] = x[1::VARIABLES_PER_STAGE]
        cost = float(res.info.obj_val) + float(self._scalars[0])
        return self._result(inputs, levels, u_prev, success=True, status="optimal", cost=cost, **info)

    def _shift_into_warm_start(self, x: np.ndarray, y: np.ndarray) -> None:
        """The next sample's warm start: the solution ``x``, ``y`` shifted by one stage,
        its last stage repeated."""
        nv, nr = VARIABLES_PER_STAGE, ROWS_PER_STAGE
        self._x_warm[:-nv], self._x_warm[-nv:] = x[nv:], x[-nv:]
        self._y_warm[:-nr], self._y_warm[-nr:] = y[nr:], y[-nr:]
        self._warm = True

"""Core: one stage cost (tank_mpc.cost) from which the NMPC builds its NLP and the LMPC its
QP (P and q by automatic differentiation); all three equal the formula of SPEC section 3
with the soft level bounds (settings docstring) on random points."""
import numpy as np
import pytest

from tank_mpc.cost import STAGE_COST, weights
from tank_mpc.lmpc import LMPC
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters

PARAMS = load_tank_parameters()
SETTINGS = load_mpc_settings().replace(Q_x=1.7, Q_u=83.0, rho_1=900.0, rho_2=120.0)  # distinct weights
N = SETTINGS.N
RNG_SEED = 11


def spec_cost(x0, u_prev, r, inputs, levels, slacks, st=SETTINGS):
    """SPEC section 3: sum_{k=0}^{N-1} Q_x (x_k - r_k)^2 + Q_u (u_k - u_{k-1})^2, plus the
    soft-bound terms sum_{k=1}^{N} rho_1 s_k + rho_2 s_k^2 (settings docstring)."""
    x = np.concatenate(([x0], levels[:-1]))
    du = np.diff(np.concatenate(([u_prev], inputs)))
    return float(np.sum(st.Q_x * (x - r) ** 2 + st.Q_u * du ** 2) + np.sum(st.rho_1 * slacks + st.rho_2 * slacks ** 2))


def random_sample(rng):
    """x0, u_prev, d, r of a sample."""
    return rng.uniform(0.05, 1.95), rng.uniform(0, 0.1), rng.uniform(-0.02, 0.02), rng.uniform(0, 2, N)


def violation(levels, st=SETTINGS):
    """The slacks s_1..s_N that the optimum has: the levels' violation of the soft bounds."""
    levels = np.asarray(levels)
    return np.maximum(0.0, np.maximum(st.h_min - levels, levels - st.h_max))


def test_stage_cost_is_the_spec_formula():
    rng = np.random.default_rng(RNG_SEED)
    w = weights(SETTINGS)
    for _ in range(200):
        x, r, u, u_prev, s = rng.uniform(-1, 3), rng.uniform(0, 2), rng.uniform(0, 0.1), rng.uniform(0, 0.1), rng.uniform(0, 1)
        expected = SETTINGS.Q_x * (x - r) ** 2 + SETTINGS.Q_u * (u - u_prev) ** 2 + SETTINGS.rho_1 * s + SETTINGS.rho_2 * s ** 2
        assert float(STAGE_COST(x, r, u, u_prev, s, w)) == pytest.approx(expected, rel=1e-14, abs=1e-14)


@pytest.mark.parametrize("solver", ["sqp", "fatrop"])
def test_nmpc_objective_is_the_spec_formula(solver):
    """The optimal cost each NLP form reports (interleaved for sqp and ipopt, optimal-control
    form for fatrop) is the SPEC cost of its plan. fatrop's interior point returns slacks
    down to -1e-8 (within its bound tolerance), worth rho_1*N*1e-8 in the cost."""
    nmpc = NMPC(PARAMS, SETTINGS, solver=solver)
    slack_error = {"sqp": 1e-10, "fatrop": SETTINGS.rho_1 * N * 1e-8}[solver]
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(30):
        x0, u_prev, d, r = random_sample(rng)
        nmpc.reset()
        solution = nmpc.solve(x0, u_prev, d, r)
        assert solution.success, solution.solver_status
        levels = solution.levels[1:]
        assert solution.cost == pytest.approx(spec_cost(x0, u_prev, r, solution.inputs, levels, violation(levels)),
                                              rel=1e-8, abs=slack_error)


def test_lmpc_quadratic_program_is_the_spec_formula():
    """1/2 v'Pv + q'v (OSQP's optimal objective) is the SPEC cost of the plan less that of
    v = 0 (levels h_L, inputs 0, no slack): J(v) - J(0), for any sample."""
    lmpc = LMPC(PARAMS, SETTINGS)
    rng = np.random.default_rng(RNG_SEED)
    zero = (np.zeros(N), np.full(N, PARAMS.h_L), np.zeros(N))
    for _ in range(30):
        x0, u_prev, d, r = random_sample(rng)
        solution = lmpc.solve(x0, u_prev, d, r)
        assert solution.success, solution.solver_status
        levels = solution.levels[1:]
        spec = spec_cost(x0, u_prev, r, solution.inputs, levels, violation(levels)) - spec_cost(x0, u_prev, r, *zero)
        assert solution.cost == pytest.approx(spec, rel=1e-8, abs=1e-9)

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
    """x0, u_prev, d, r and a trajectory (inputs, levels, slacks), not necessarily feasible."""
    return (rng.uniform(0, 2), rng.uniform(0, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0, 2, N),
            rng.uniform(0, 0.1, N), rng.uniform(-0.2, 2.2, N), rng.uniform(0, 0.3, N))


def test_stage_cost_is_the_spec_formula():
    rng = np.random.default_rng(RNG_SEED)
    w = weights(SETTINGS)
    for _ in range(200):
        x, r, u, u_prev, s = rng.uniform(-1, 3), rng.uniform(0, 2), rng.uniform(0, 0.1), rng.uniform(0, 0.1), rng.uniform(0, 1)
        expected = SETTINGS.Q_x * (x - r) ** 2 + SETTINGS.Q_u * (u - u_prev) ** 2 + SETTINGS.rho_1 * s + SETTINGS.rho_2 * s ** 2
        assert float(STAGE_COST(x, r, u, u_prev, s, w)) == pytest.approx(expected, rel=1e-14, abs=1e-14)


@pytest.mark.parametrize("solver", ["sqp", "fatrop"])
def test_nmpc_objective_is_the_spec_formula(solver):
    """The objective of each NLP form (interleaved for sqp and ipopt, optimal-control form for fatrop)."""
    nmpc = NMPC(PARAMS, SETTINGS, solver=solver)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        x0, u_prev, d, r, inputs, levels, slacks = random_sample(rng)
        assert nmpc.objective(x0, u_prev, d, r, inputs, levels, slacks) == pytest.approx(
            spec_cost(x0, u_prev, r, inputs, levels, slacks), rel=1e-12)


def test_lmpc_quadratic_program_is_the_spec_formula():
    """1/2 v'Pv + q'v is the SPEC cost up to a constant of the sample: equal differences
    between any two trajectories, for any sample."""
    lmpc = LMPC(PARAMS, SETTINGS)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        x0, u_prev, d, r, *a = random_sample(rng)
        b = random_sample(rng)[4:]
        qp = lmpc.qp_objective(x0, u_prev, d, r, *a) - lmpc.qp_objective(x0, u_prev, d, r, *b)
        spec = spec_cost(x0, u_prev, r, *a) - spec_cost(x0, u_prev, r, *b)
        assert qp == pytest.approx(spec, rel=1e-10, abs=1e-9)

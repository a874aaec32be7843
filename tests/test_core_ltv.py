"""Core: the successive-linearisation (LTV) MPC of SPEC section 7: its linearisation,
its QP of fixed structure, its moves, and its closed loop on the paper's scenario."""
import math

import casadi as ca
import numpy as np
import pytest

from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.metrics import compute_metrics
from tank_bringup_scripts.scenario import paper_scenario
from tank_estimator.filters import load_estimator_tuning
from tank_mpc.ltv import LTVMPC, euler_linearisation
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import feasible_interval, load_mpc_settings
from tank_plant.model import euler_step, load_tank_parameters

RATE_TOL = 1e-9


@pytest.fixture(scope='module')
def config():
    return load_tank_parameters(), load_mpc_settings(), load_estimator_tuning()


@pytest.fixture(scope='module')
def params(config):
    return config[0]


@pytest.fixture(scope='module')
def settings(config):
    return config[1]


def euler_jacobians(params):
    """df/dx and df/du of the Euler model, by CasADi, independently of the controller."""
    x, u, d = ca.SX.sym('x'), ca.SX.sym('u'), ca.SX.sym('d')
    f = euler_step(x, u, d, params)
    return ca.Function('euler_jacobians', [x, u, d], [ca.jacobian(f, x), ca.jacobian(f, u)])


# -- the linearisation -----------------------------------------------------------------

@pytest.mark.parametrize('x0, d', [(0.4, 0.0), (0.05, -0.003), (1.6, 0.01), (1.95, -0.02), (0.0, 0.0)])
def test_linearisation_is_the_euler_model_and_its_jacobians(params, settings, x0, d):
    N = settings.N
    rng = np.random.default_rng(int(1000 * x0))
    ubar = rng.uniform(params.q_min, params.q_max, N)
    xbar_1, A, B = (np.asarray(v).ravel() for v in euler_linearisation(params, N)(x0, ubar, d))
    lin = {"xbar": np.concatenate(([x0], xbar_1)), "A": A, "B": B}
    xbar = [x0]
    for u in ubar:
        xbar.append(float(euler_step(xbar[-1], float(u), d, params)))
    assert lin['xbar'] == pytest.approx(xbar, rel=1e-13, abs=1e-15)
    jac = euler_jacobians(params)
    for k in range(N):
        A_k, B_k = (float(v) for v in jac(xbar[k], ubar[k], d))
        assert lin['A'][k] == pytest.approx(A_k, rel=1e-12)
        assert lin['B'][k] == pytest.approx(B_k, rel=1e-12)
        # and the derivative itself, by central differences of the plain float model
        if xbar[k] > 1e-3:
            eps = 1e-6
            fd_x = (euler_step(xbar[k] + eps, ubar[k], d, params) - euler_step(xbar[k] - eps, ubar[k], d, params)) / (2 * eps)
            assert lin['A'][k] == pytest.approx(fd_x, rel=1e-6)
        fd_u = (euler_step(xbar[k], ubar[k] + 1e-6, d, params) - euler_step(xbar[k], ubar[k] - 1e-6, d, params)) / 2e-6
        assert lin['B'][k] == pytest.approx(fd_u, rel=1e-6)


def test_linearisation_is_one_function_over_all_stages(params, settings):
    F = euler_linearisation(params, settings.N)
    assert F.n_in() == 3 and F.n_out() == 3
    assert [F.size_out(i) for i in range(3)] == [(1, settings.N)] * 3


# -- the QP ------------------------------------------------------------------------------

def dynamics_entries(controller, N):
    """(-A_k for k = 1..N-1, -B_k for k = 0..N-1) read from the QP's constraint matrix."""
    A = controller.constraint_matrix().toarray()
    rows = 6 * np.arange(N)
    iu, ix = 3 * np.arange(N), 3 * np.arange(N) + 1
    return np.array([A[rows[k], ix[k - 1]] for k in range(1, N)]), np.array([A[rows[k], iu[k]] for k in range(N)])


def test_qp_structure_is_fixed_and_values_are_the_jacobians(params, settings):
    N = settings.N
    c = LTVMPC(params, settings)
    solver = c._solver
    A0 = c.constraint_matrix()
    pattern = (A0.indptr.copy(), A0.indices.copy())
    P0 = c._P.copy()
    jac = euler_jacobians(params)
    samples = [(0.4, params.q_L, 0.0, 1.6), (0.7, 0.06, 0.002, 1.6), (1.55, 0.1, -0.004, 0.4),
               (0.08, 0.0, 0.0, 0.4), (0.4, 0.05, 0.0, np.linspace(0.4, 0.05, N))]
    for x0, u_prev, d, r in samples:
        solution = c.solve(x0, u_prev, d, r)
        assert solution.success, solution.solver_status
        A = c.constraint_matrix()
        assert np.array_equal(A.indptr, pattern[0]) and np.array_equal(A.indices, pattern[1])
        assert A.nnz == A0.nnz
        assert c._solver is solver  # set up once, only updated
        assert (c._P != P0).nnz == 0  # the cost does not depend on the linearisation
        lin = c.last_linearisation
        minus_A, minus_B = dynamics_entries(c, N)
        for k in range(N):
            A_k, B_k = (float(v) for v in jac(lin['xbar'][k], lin['ubar'][k], d))
            assert -minus_B[k] == pytest.approx(B_k, rel=1e-12)
            if k >= 1:
                assert -minus_A[k - 1] == pytest.approx(A_k, rel=1e-12)


def test_nominal_inputs_shift_the_last_plan_and_hold_after_reset(params, settings):
    """ubar as the sample linearised along it (last_linearisation): u_{-1} held at the first
    sample and after reset(), else the last plan shifted by one sample."""
    N = settings.N
    c = LTVMPC(params, settings)
    assert c.last_linearisation == {}
    solution = c.solve(0.4, 0.03, 0.0, 1.6)
    assert solution.success
    assert np.array_equal(c.last_linearisation['ubar'], np.full(N, 0.03))  # first sample: u_{-1} held
    c.solve(0.41, solution.u, 0.0, 1.6)
    ubar = c.last_linearisation['ubar']
    assert ubar[:-1] == pytest.approx(solution.inputs[1:], abs=1e-12)
    assert ubar[-1] == pytest.approx(solution.inputs[-1], abs=1e-12)
    c.reset()
    c.solve(0.41, 0.02, 0.0, 1.6)
    assert np.array_equal(c.last_linearisation['ubar'], np.full(N, 0.02))


def test_a_failed_solve_falls_back_and_holds_the_nominal(params, settings):
    N = settings.N
    c = LTVMPC(params, settings.replace(lmpc_max_iter=1))
    solution = c.solve(0.4, params.q_L, 0.0, 1.6)
    assert not solution.success and solution.status.startswith('fallback')
    assert 'maximum iterations' in solution.solver_status
    lo, hi = feasible_interval(params.q_L, params, settings)
    assert lo <= solution.u <= hi
    c.solve(0.4, 0.01, 0.0, 1.6)
    assert np.array_equal(c.last_linearisation['ubar'], np.full(N, 0.01))  # no plan after the failure: held


def test_first_move_within_input_and_rate_bounds(params, settings):
    """Over a grid of levels, previous inputs, disturbances and references (with empty and
    full tanks and disturbances no input can make up), warm-started from sample to sample."""
    c = LTVMPC(params, settings)
    for x0 in (0.0, 0.02, 0.4, 1.2, 1.99, 2.0):
        for u_prev in (0.0, 0.05, 0.1):
            for d in (-0.05, 0.0, 0.03):
                lo, hi = feasible_interval(u_prev, params, settings)
                for r in (0.05, 0.4, 1.6, 2.0):
                    solution = c.solve(x0, u_prev, d, r)
                    case = (x0, u_prev, d, r, solution.solver_status)
                    assert solution.success, case
                    assert math.isfinite(solution.u) and lo <= solution.u <= hi, case
                    assert params.q_min <= solution.u <= params.q_max
                    assert settings.dq_min - RATE_TOL <= solution.u - u_prev <= settings.dq_max + RATE_TOL
                    # the rest of the plan within the ADMM tolerance (lmpc.tolerance 1e-6) of its bounds
                    plan = solution.inputs
                    assert np.all(plan >= params.q_min - 1e-5) and np.all(plan <= params.q_max + 1e-5), case
                    assert np.all(np.abs(np.diff(np.concatenate(([u_prev], plan)))) <= settings.dq_max + 1e-5)


@pytest.mark.parametrize('h', [0.05, 0.4, 1.6])
def test_holds_a_steady_state(params, settings, h):
    c = LTVMPC(params, settings)
    q = params.k_v * math.sqrt(h)
    for _ in range(5):
        solution = c.solve(h, q, 0.0, h)
        assert solution.success and solution.u == pytest.approx(q, abs=1e-8)
        # at a steady state the linearisation is exact along the plan: QP levels = Euler levels
        assert solution.levels == pytest.approx(c.predict(h, solution.inputs, 0.0), abs=1e-8)


def test_bad_input_is_rejected(params, settings):
    c = LTVMPC(params, settings)
    with pytest.raises(ValueError, match='level estimate'):
        c.solve(math.nan, 0.05, 0.0, 0.4)
    with pytest.raises(ValueError, match='reference preview'):
        c.solve(0.4, 0.05, 0.0, np.ones(3))
    assert c.last_linearisation == {}  # nothing changed: no sample linearised


# -- closed loop on the paper's scenario ---------------------------------------------------

@pytest.fixture(scope='module')
def paper(config):
    params, settings, tuning = config
    return {mode: run_closed_loop(mode, paper_scenario(), params, settings, tuning) for mode in ('nmpc', 'ltv')}


def metrics_of(result, config):
    params, settings, _ = config
    return compute_metrics(result.t, result.reference, result.level, result.inlet_flow, result.solve_time,
                           params, settings, result.initial_flow)


def test_paper_ltv_tracks_about_as_well_as_nmpc(config, paper):
    ltv, nmpc = metrics_of(paper['ltv'], config), metrics_of(paper['nmpc'], config)
    assert paper['ltv'].success.all(), set(paper['ltv'].status)
    assert ltv.violations == 0
    assert ltv.iae <= nmpc.iae + 0.5  # measured: 40.76 vs 40.69 m s
    assert ltv.lowest_level_after_step_down >= nmpc.lowest_level_after_step_down - 5e-3  # 0.3724 both
    assert ltv.undershoot <= nmpc.undershoot + 5e-3


def test_paper_ltv_acts_ahead_and_settles_at_the_steady_state_flows(config, paper):
    params = config[0]
    r = paper['ltv']
    u = r.inlet_flow
    assert np.all(np.abs(u[:16] - r.initial_flow) <= 1e-12)
    assert abs(u[16] - u[15]) > 1e-4  # 9 samples (18 s) ahead of the step at 50 s
    assert u[140] == pytest.approx(params.k_v * math.sqrt(1.6), abs=2e-5)
    assert u[-1] == pytest.approx(params.k_v * math.sqrt(0.4), abs=1e-6)


def test_ltv_offset_free_with_the_ekf(config):
    """d = -0.005 m^3/s from t = 0. The paper's 250 s at 1.6 m are too short for any
    controller to get there (the inflow is at q_max all along), so the 1.6 m plateau lasts
    550 s here; each plateau ends within 1 mm, measured before the preview sees the next step."""
    params, settings, tuning = config
    scenario = paper_scenario().with_overrides(
        reference=ReferenceProfile([0.0, 50.0, 600.0], [0.4, 1.6, 0.4]), duration=700.0,
        disturbance=-0.005, disturbance_start=0.0)
    r = run_closed_loop('ltv', scenario, params, settings, tuning)
    assert r.success.all()
    for k, level in ((15, 0.4), (290, 1.6), (349, 0.4)):  # t = 30, 580, 698 s
        assert abs(r.level[k] - level) <= 1e-3, (k, r.level[k])
    assert r.disturbance_estimate[-1] == pytest.approx(-0.005, abs=1e-6)
    assert r.inlet_flow[-1] - 0.005 == pytest.approx(params.k_v * math.sqrt(r.level[-1]), abs=1e-6)


def test_ltvs_built_alike_share_their_qp_data_function_and_compute_as_one_built_alone(params, settings, monkeypatch):
    """The LTV MPCs of one process built from the same params and settings share the compiled
    QP data function (tank_mpc.compiled.load_shared), each with buffers of its own: two of them
    solving different samples in turn give, bit for bit, the moves of one built alone."""
    import tank_mpc.compiled as compiled_module

    monkeypatch.setattr(compiled_module, "_SHARED", {})
    first, second = LTVMPC(params, settings), LTVMPC(params, settings)
    assert first.wait_compiled() and second.wait_compiled(), "no compiled QP data function (a C compiler?)"
    assert second._fn.path == first._fn.path and second._fn.inputs[0] is not first._fn.inputs[0]
    monkeypatch.setattr(compiled_module, "_SHARED", {})
    alone = LTVMPC(params, settings)
    rng = np.random.default_rng(7)
    N = settings.N
    for _ in range(15):
        sample = (rng.uniform(0.1, 1.9), rng.uniform(0.0, 0.1), rng.uniform(-0.02, 0.02), rng.uniform(0.1, 1.9, N))
        other = (rng.uniform(0.1, 1.9), rng.uniform(0.0, 0.1), rng.uniform(-0.02, 0.02), rng.uniform(0.1, 1.9, N))
        got = first.solve(*sample).u
        second.solve(*other)
        assert got == alone.solve(*sample).u

"""Core: property tests of both controllers on random data (hypothesis, derandomised).

Whatever the level estimate, previous input, disturbance estimate and reference,
NMPC and LMPC return a finite flow within the input bounds and the rate bounds
(SPEC section 3), and the NMPC's SQP agrees with a tightly converged IPOPT on every
problem, the nearly empty tank included.
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tank_mpc.lmpc import LMPC
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSolution, load_mpc_settings
from tank_plant.model import load_tank_parameters

PARAMS = load_tank_parameters()
SETTINGS = load_mpc_settings()
N = SETTINGS.N
RATE_TOL = 1e-9

PROPERTY = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

levels = st.floats(0.0, PARAMS.h_max, allow_nan=False, allow_infinity=False)
flows = st.floats(PARAMS.q_min, PARAMS.q_max, allow_nan=False, allow_infinity=False)
disturbances = st.floats(-0.05, 0.05, allow_nan=False, allow_infinity=False)
references = st.one_of(levels, st.lists(levels, min_size=N, max_size=N).map(np.array))


@pytest.fixture(scope='module')
def nmpc():
    # Correctness from any state, not the deadline (tests/test_core_nmpc.py times the budget):
    # on a loaded machine a time-limited solve may be cut off before it converges.
    return NMPC(PARAMS, SETTINGS, time_limited=False)


@pytest.fixture(scope='module')
def lmpc():
    return LMPC(PARAMS, SETTINGS)


@pytest.fixture(scope='module')
def ipopt():
    return NMPC(PARAMS, SETTINGS.replace(nmpc_tol=1e-12, nmpc_max_iter=3000), solver='ipopt', time_limited=False)


def check_admissible(sol: MPCSolution, u_prev: float) -> None:
    assert isinstance(sol, MPCSolution)
    assert math.isfinite(sol.u), sol
    assert PARAMS.q_min <= sol.u <= PARAMS.q_max, sol
    assert SETTINGS.dq_min - RATE_TOL <= sol.u - u_prev <= SETTINGS.dq_max + RATE_TOL, (sol.u, u_prev)
    # The predicted trajectories are finite too (no NaN from sqrt of a negative level).
    assert sol.inputs.shape == (N,) and np.all(np.isfinite(sol.inputs))
    assert sol.levels.shape == (N + 1,) and np.all(np.isfinite(sol.levels))
    # The plan's first move is the applied one, up to the clipping of solver round-off.
    assert sol.inputs[0] == pytest.approx(sol.u, abs=1e-6) or not sol.success


@PROPERTY
@given(x0=levels, u_prev=flows, d=disturbances, reference=references)
def test_nmpc_returns_admissible_flow(nmpc, x0, u_prev, d, reference):
    nmpc.reset()
    sol = nmpc.solve(x0, u_prev, d, reference)
    check_admissible(sol, u_prev)
    # Solved, not the fallback: a failed solve returns a held or shifted input, admissible whatever broke.
    assert sol.success and sol.status == 'optimal', sol


@PROPERTY
@given(x0=levels, u_prev=flows, d=disturbances, reference=references)
def test_lmpc_returns_admissible_flow(lmpc, x0, u_prev, d, reference):
    lmpc.reset()
    sol = lmpc.solve(x0, u_prev, d, reference)
    check_admissible(sol, u_prev)
    assert sol.success, sol  # a convex QP with soft level bounds is always feasible


@PROPERTY
@given(x0=levels, u_prev=flows, d=disturbances, reference=references)
def test_controllers_admissible_without_reset(nmpc, lmpc, x0, u_prev, d, reference):
    """Warm-started from an unrelated previous problem (as after a jump of the data): solved,
    not the fallback (which is admissible whatever broke the warm start)."""
    for controller in (nmpc, lmpc):
        sol = controller.solve(x0, u_prev, d, reference)
        check_admissible(sol, u_prev)
        assert sol.success and sol.status == 'optimal', (controller.name, sol)


def compare_with_ipopt(nmpc, ipopt, level_strategy, reference_strategy, max_examples, disturbance_strategy=disturbances):
    """Solve the same random problems, from a cold start, with the SQP and with IPOPT."""
    outcomes = []

    @settings(max_examples=max_examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(x0=level_strategy, u_prev=flows, d=disturbance_strategy, reference=reference_strategy)
    def compare(x0, u_prev, d, reference):
        nmpc.reset()
        ipopt.reset()
        a = nmpc.solve(x0, u_prev, d, reference)
        b = ipopt.solve(x0, u_prev, d, reference)
        check_admissible(a, u_prev)
        check_admissible(b, u_prev)
        outcomes.append(((x0, u_prev, d, np.round(reference, 4).tolist()), a, b))

    compare()
    both = [(data, a, b) for data, a, b in outcomes if a.success and b.success]
    mismatches = [f'x0={data[0]!r} u_prev={data[1]!r} d={data[2]!r} r={data[3]}: sqp u={a.u:.8g} '
                  f'(cost {a.cost:.6g}), ipopt u={b.u:.8g} (cost {b.cost:.6g})'
                  for data, a, b in both if abs(a.u - b.u) > 1e-6]
    sqp_ok = sum(1 for _, a, _ in outcomes if a.success)
    return outcomes, both, mismatches, sqp_ok


def test_nmpc_first_move_equals_ipopt(nmpc, ipopt):
    """Whole domain of the other property tests: x0, r in [0, h_max], u_prev in [q_min, q_max],
    d in [-0.05, 0.05], empty tank included. (With the hard level floor of the Euler
    model the nearly empty tank's NLP had optima on the floor's kink, where IPOPT hit
    its iteration limit and the two solvers returned different points; the smooth floor
    of tank_mpc.nmpc_model.design_level removed both.)"""
    outcomes, both, mismatches, sqp_ok = compare_with_ipopt(nmpc, ipopt, levels, references, 250)
    failed = [f'x0={data[0]!r} u_prev={data[1]!r} d={data[2]!r} r={data[3]}: sqp {a.solver_status}, ipopt {b.solver_status}'
              for data, a, b in outcomes if not (a.success and b.success)]
    assert not failed, f'{len(failed)} of {len(outcomes)} not solved:\n' + '\n'.join(failed)
    assert not mismatches, f'{len(mismatches)} of {len(both)} differ by > 1e-6:\n' + '\n'.join(mismatches)


def test_nmpc_first_move_equals_ipopt_on_cold_states(nmpc, ipopt):
    """The benchmark's random cold states: x0 in [0.02, 2] m, u_prev in [0, 0.1],
    d in [-0.04, 0.04], r_k in [0.02, 1.98], reset before each solve."""
    cold_levels = st.floats(0.02, 2.0, allow_nan=False)
    cold_references = st.lists(st.floats(0.02, 1.98, allow_nan=False), min_size=N, max_size=N).map(np.array)
    outcomes, both, mismatches, sqp_ok = compare_with_ipopt(
        nmpc, ipopt, cold_levels, cold_references, 250, st.floats(-0.04, 0.04, allow_nan=False))
    assert len(both) == len(outcomes), (len(both), len(outcomes))
    assert not mismatches, f'{len(mismatches)} of {len(both)} differ by > 1e-6:\n' + '\n'.join(mismatches)


def test_reset_forgets_everything(nmpc):
    """After reset() the controller answers like a freshly built one, whatever came before."""
    rng = np.random.default_rng(5)
    for _ in range(30):
        x0, u_prev, d = rng.uniform(0, PARAMS.h_max), rng.uniform(PARAMS.q_min, PARAMS.q_max), rng.uniform(-0.05, 0.05)
        r = rng.uniform(0, PARAMS.h_max, N)
        nmpc.solve(x0, u_prev, d, r)  # leave some state behind
        nmpc.reset()
        x0, u_prev, d = rng.uniform(0, PARAMS.h_max), rng.uniform(PARAMS.q_min, PARAMS.q_max), rng.uniform(-0.05, 0.05)
        r = rng.uniform(0, PARAMS.h_max, N)
        a = nmpc.solve(x0, u_prev, d, r)
        b = NMPC(PARAMS, SETTINGS).solve(x0, u_prev, d, r)
        assert (a.success, a.status) == (b.success, b.status)
        assert a.u == pytest.approx(b.u, abs=1e-12)


@pytest.mark.parametrize('controller', ['nmpc', 'lmpc'])
@pytest.mark.parametrize('bad', [dict(x0=math.nan), dict(u_prev=math.inf), dict(d=math.nan),
                                 dict(reference=[0.4] * (N - 1)), dict(reference=[math.nan] * N)])
def test_bad_data_rejected(request, controller, bad):
    c = request.getfixturevalue(controller)
    data = {**dict(x0=0.4, u_prev=PARAMS.q_L, d=0.0, reference=0.4), **bad}
    with pytest.raises(ValueError):
        c.solve(data['x0'], data['u_prev'], data['d'], data['reference'])


@pytest.mark.parametrize('controller', ['nmpc', 'lmpc'])
def test_at_rest_at_a_steady_state(request, controller):
    """Already at the reference with its steady flow: hold the flow."""
    c = request.getfixturevalue(controller)
    c.reset()
    h = PARAMS.h_L
    sol = c.solve(h, PARAMS.q_L, 0.0, h)
    assert sol.success and sol.u == pytest.approx(PARAMS.q_L, abs=1e-7)

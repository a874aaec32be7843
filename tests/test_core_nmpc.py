"""Core: the NMPC's design model near empty, its compiled and in-process solvers, its
silence on stdout, and its time budget (nmpc.time_budget, default T_s/2): a long
horizon is served by fatrop within it, a budget too small is refused at construction,
IPOPT is cut off at it."""
import math
import time

import numpy as np
import pytest

from tank_mpc.compiled import COMPILER_ENV
from tank_mpc.nmpc import BUDGET_FILL, NMPC, SQP_MAX_HORIZON
from tank_mpc.nmpc_model import design_level, design_step, stable_level
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import euler_step, load_tank_parameters

PARAMS = load_tank_parameters()
SETTINGS = load_mpc_settings()
N = SETTINGS.N
RATE_TOL = 1e-9


def random_cold_states(n, seed):
    """The benchmark's random cold states (x0, u_prev, d, r)."""
    rng = np.random.default_rng(seed)
    return [(rng.uniform(0.02, 2.0), rng.uniform(0.0, 0.1), rng.uniform(-0.04, 0.04), rng.uniform(0.02, 1.98, N))
            for _ in range(n)]


def test_design_model_is_euler_above_the_smooth_floor_and_stable_below():
    h_s = stable_level(PARAMS)
    assert h_s == pytest.approx(0.00557, abs=1e-5)  # the instability limit of the Euler model (5.6 mm)
    for x in np.linspace(1.5 * h_s, PARAMS.h_max, 50):
        for u in (0.0, 0.05, 0.1):
            assert design_step(x, u, 0.01, PARAMS) == pytest.approx(float(euler_step(x, u, 0.01, PARAMS)), rel=1e-14)
    # C1: the floored level and its slope are continuous at h_s/2 and 3/2*h_s.
    eps = 1e-9
    for edge in (0.5 * h_s, 1.5 * h_s):
        below, at, above = (design_level(edge + e, PARAMS) for e in (-eps, 0.0, eps))
        assert below == pytest.approx(at, abs=2 * eps) and above == pytest.approx(at, abs=2 * eps)
        assert (at - below) / eps == pytest.approx((above - at) / eps, abs=1e-5)
    # The outflow part of the map is stable everywhere: |dx+/dx| <= 1 with no inflow.
    x = np.linspace(-0.05, 0.1, 3001)
    step = np.array([design_step(v, 0.0, 0.0, PARAMS) for v in x])
    slope = np.diff(step) / np.diff(x)
    assert np.all(np.abs(slope) <= 1.0 + 1e-6), slope.min()


def test_solves_print_nothing(capfd):
    """No solver line on stdout (qpOASES printed its banner and 'ERROR: ...' lines here)."""
    nmpc = NMPC(PARAMS, SETTINGS)
    for x0, u_prev, d, r in random_cold_states(60, seed=3):
        nmpc.reset()
        nmpc.solve(x0, u_prev, d, r)
        nmpc.solve(x0, u_prev, d, r)  # and warm
    out, _ = capfd.readouterr()
    assert "qpOASES" not in out
    assert out == ""


def test_compiled_and_in_process_sqp_agree(monkeypatch):
    """The compiled library (built by the machine's C compiler, cached per user) and the
    in-process CasADi function are one solver: the same first moves, cold and warm."""
    compiled = NMPC(PARAMS, SETTINGS)
    assert compiled.wait_compiled(timeout=600), "no compiled sqp solver (is there a C compiler?)"
    monkeypatch.setenv(COMPILER_ENV, "none")
    in_process = NMPC(PARAMS, SETTINGS)
    assert not in_process.wait_compiled(timeout=0)
    for x0, u_prev, d, r in random_cold_states(40, seed=4):
        for nmpc in (compiled, in_process):
            nmpc.reset()
        a, b = compiled.solve(x0, u_prev, d, r), in_process.solve(x0, u_prev, d, r)
        assert a.success and b.success, (a.solver_status, b.solver_status)
        assert "compiled" in a.solver_status and "in-process" in b.solver_status
        assert a.u == pytest.approx(b.u, abs=1e-9)
        a, b = compiled.solve(x0, u_prev, d, r), in_process.solve(x0, u_prev, d, r)  # warm
        assert a.u == pytest.approx(b.u, abs=1e-9)


def test_long_horizon_is_served_by_fatrop_within_the_budget():
    """mpc.horizon = 400 with nmpc.solver sqp (the SQP took 132 s for its first solve):
    built and served by fatrop, every solve, cold and warm, within T_s/2."""
    settings = SETTINGS.replace(N=400)
    budget = settings.time_budget(PARAMS)
    assert budget == PARAMS.T_s / 2
    nmpc = NMPC(PARAMS, settings)
    assert nmpc.solver == "sqp" and nmpc.solver_name == "fatrop" and 400 > SQP_MAX_HORIZON
    assert "mpc.horizon" in nmpc.solver_note and "fatrop" in nmpc.solver_note
    assert nmpc.max_iterations == min(settings.nmpc_max_iter, int(BUDGET_FILL * budget / nmpc.iteration_time))
    x, u, times = 0.4, PARAMS.q_L, []
    for k in range(8):  # a step of the reference: cold first, then warm on the design model
        start = time.perf_counter()
        solution = nmpc.solve(x, u, 0.0, 1.6)
        times.append(time.perf_counter() - start)
        assert math.isfinite(solution.u) and abs(solution.u - u) <= SETTINGS.dq_max + RATE_TOL
        x, u = float(nmpc.predict(x, [solution.u], 0.0)[1]), solution.u
    assert max(times) <= budget, times
    assert u > PARAMS.q_L + 0.05  # it acts: the flow rose at the rate limit


def test_budget_too_small_is_refused_at_construction():
    with pytest.raises(ValueError, match=r"mpc\.horizon = 10 with nmpc\.solver = sqp.*nmpc\.time_budget"):
        NMPC(PARAMS, SETTINGS.replace(nmpc_time_budget=1e-7))
    with pytest.raises(ValueError, match=r"nmpc\.time_budget .* must be <= sample_time"):
        NMPC(PARAMS, SETTINGS.replace(nmpc_time_budget=2 * PARAMS.T_s))


def test_ipopt_is_cut_off_at_the_budget_and_the_fallback_applies():
    nmpc = NMPC(PARAMS, SETTINGS.replace(nmpc_time_budget=1e-5), solver="ipopt")
    solution = nmpc.solve(0.4, PARAMS.q_L, 0.0, 1.6)
    assert not solution.success and solution.status.startswith("fallback")
    assert "WallTime" in solution.solver_status
    assert solution.u == pytest.approx(PARAMS.q_L)  # the previous input held


def test_sqp_solves_nearly_empty_draining_tank_without_rescue():
    """Random cold states (the benchmark's distribution, seed 1) with the nearly empty,
    strongly draining tank whose optimal plan drives the design model's level below zero
    (state 990: x_0 = 0.18 m, d = -0.039 m^3/s): its violated rollout got the cost's
    multipliers at both cold starts and IPOPT had to rescue it; the cold start with the
    other multipliers solves it. Every state is solved by the SQP itself, with the first
    move of IPOPT at tol 1e-12 within 1e-6 m^3/s."""
    states = random_cold_states(1000, seed=1)
    sample = [states[990]] + states[:40]
    nmpc = NMPC(PARAMS, SETTINGS)
    reference = NMPC(PARAMS, SETTINGS.replace(nmpc_tol=1e-12, nmpc_max_iter=3000), solver="ipopt",
                     time_limited=False)
    for x0, u_prev, d, r in sample:
        nmpc.reset()
        reference.reset()
        solution, exact = nmpc.solve(x0, u_prev, d, r), reference.solve(x0, u_prev, d, r)
        assert solution.success and exact.success
        assert "rescue" not in solution.solver_status and "sqp" in solution.solver_status
        assert solution.u == pytest.approx(exact.u, abs=1e-6)
    assert sample[0][0] == pytest.approx(0.1829, abs=1e-4) and sample[0][2] == pytest.approx(-0.0393, abs=1e-4)


def test_nmpcs_built_alike_share_their_solvers_and_compute_as_one_built_alone(monkeypatch):
    """The NMPCs of one process built from the same inputs share the solver functions and the
    compiled library (a fleet child builds 350 alike), each with buffers and memory of its own:
    two of them solving different samples in turn give, bit for bit, the moves of one built
    alone (nothing shared) on the same samples."""
    import tank_mpc.nmpc as nmpc_module

    monkeypatch.setattr(nmpc_module, "_SHARED", {})
    first = NMPC(PARAMS, SETTINGS)
    assert first.wait_compiled(timeout=600), "no compiled sqp solver (is there a C compiler?)"
    second = NMPC(PARAMS, SETTINGS)
    assert second._nlpsol is first._nlpsol and second._function is first._function
    assert second.compiled, "the library the first one loaded, at once"
    assert second._fn is not first._fn and second._fn.inputs[1] is not first._fn.inputs[1]
    monkeypatch.setattr(nmpc_module, "_SHARED", {})
    alone = NMPC(PARAMS, SETTINGS)
    assert alone._nlpsol is not first._nlpsol and alone.wait_compiled(timeout=600)
    assert alone.max_iterations == first.max_iterations, "the same iteration cap (an unloaded machine)"
    samples, others = random_cold_states(20, seed=5), random_cold_states(20, seed=6)
    for (x0, u_prev, d, r), other in zip(samples, others):
        moves = []
        for _ in range(2):  # cold, then warm
            moves.append(first.solve(x0, u_prev, d, r).u)
            second.solve(*other)
        for expected, got in zip((alone.solve(x0, u_prev, d, r).u, alone.solve(x0, u_prev, d, r).u), moves):
            assert got == expected

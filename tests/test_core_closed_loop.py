"""Core: the offline closed loop reproduces the paper (SPEC section 5), is offset-free
(SPEC section 4) and NMPC ~ LMPC near the linearisation point."""
import math

import numpy as np
import pytest

from tank_bringup_scripts.closed_loop import CSV_COLUMNS, ClosedLoopResult, run_closed_loop
from tank_bringup_scripts.metrics import compute_metrics
from tank_bringup_scripts.scenario import paper_scenario
from tank_estimator.filters import load_estimator_tuning
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters
from support.limits import PAPER_MODES as MODES

RATE_TOL = 1e-9
PARAMS, SETTINGS, SCENARIO = load_tank_parameters(), load_mpc_settings(), paper_scenario()
SAMPLES = SCENARIO.samples(PARAMS)
#: The paper's reference: low, up at K_UP, down at K_DOWN (samples).
(_, T_UP, T_DOWN), (LOW, HIGH, _) = SCENARIO.reference.times, SCENARIO.reference.levels
K_UP, K_DOWN = round(T_UP / PARAMS.T_s), round(T_DOWN / PARAMS.T_s)
#: The first samples whose preview r(t + j*T_s), j < N, sees a step.
K_FIRST_UP, K_FIRST_DOWN = K_UP - (SETTINGS.N - 1), K_DOWN - (SETTINGS.N - 1)


@pytest.fixture(scope='module')
def config():
    return PARAMS, SETTINGS, load_estimator_tuning()


@pytest.fixture(scope='module')
def paper(offline_paper):
    """The paper's scenario, each controller run once for the session (conftest.py)."""
    return offline_paper


@pytest.fixture(scope='module')
def metrics(config, paper):
    params, settings, _ = config
    return {mode: compute_metrics(r.t, r.reference, r.level, r.inlet_flow, r.solve_time, params, settings,
                                  r.initial_flow) for mode, r in paper.items()}


def rates(result):
    return np.diff(np.concatenate(([result.initial_flow], result.inlet_flow)))


def longest_run(mask):
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


# -- the paper's scenario -------------------------------------------------------------

def test_paper_scenario_definition(config):
    params, _, _ = config
    s = paper_scenario()
    assert s.initial_level == 0.4 and s.duration == 400.0 and s.samples(params) == 200
    assert s.reference.times == [0.0, 50.0, 300.0] and s.reference.levels == [0.4, 1.6, 0.4]
    assert s.disturbance == 0.0 and s.noise_std == 0.0


@pytest.mark.parametrize('mode', MODES)
def test_paper_samples(config, paper, mode):
    params, _, _ = config
    r = paper[mode]
    assert len(r.t) == SAMPLES
    assert np.array_equal(r.t, np.arange(SAMPLES) * params.T_s)
    assert r.level[0] == SCENARIO.initial_level
    assert r.initial_flow == pytest.approx(params.k_v * math.sqrt(SCENARIO.initial_level), rel=1e-15)
    expected_reference = np.where((r.t >= T_UP) & (r.t < T_DOWN), HIGH, LOW)
    assert np.array_equal(r.reference, expected_reference)


@pytest.mark.parametrize('mode', MODES)
def test_paper_all_samples_solved(paper, mode):
    r = paper[mode]
    assert r.success.dtype == bool and r.success.shape == (SAMPLES,)
    assert r.success.all(), [(k, s) for k, s in enumerate(r.status) if s != 'optimal']
    assert set(r.status) == {'optimal'}


@pytest.mark.parametrize('mode', MODES)
def test_paper_constraints(config, paper, metrics, mode):
    params, settings, _ = config
    r = paper[mode]
    u, h = r.inlet_flow, r.level
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(h))
    assert np.all(u >= params.q_min) and np.all(u <= params.q_max)
    assert np.all(rates(r) >= settings.dq_min - RATE_TOL) and np.all(rates(r) <= settings.dq_max + RATE_TOL)
    assert np.all(h >= settings.h_min) and np.all(h <= settings.h_max)
    assert metrics[mode].violations == 0


@pytest.mark.parametrize('mode', MODES)
def test_paper_acts_nine_samples_ahead_of_the_step_up(paper, mode):
    r = paper[mode]
    u = r.inlet_flow
    assert np.all(np.abs(u[:K_FIRST_UP] - r.initial_flow) <= 1e-12), u[:K_FIRST_UP] - r.initial_flow
    assert abs(u[K_FIRST_UP] - u[K_FIRST_UP - 1]) > 1e-4


@pytest.mark.parametrize('mode', MODES)
def test_paper_acts_nine_samples_ahead_of_the_step_down(paper, mode):
    u = paper[mode].inlet_flow
    du = np.diff(u)  # du[k-1] = u[k] - u[k-1]
    # On the upper plateau the flow has settled: the ten moves before K_FIRST_DOWN are tiny...
    assert np.all(np.abs(du[K_FIRST_DOWN - 11:K_FIRST_DOWN - 1]) < 1e-4)
    # ...and at K_FIRST_DOWN (N - 1 samples before the step down) the flow clearly moves.
    assert abs(u[K_FIRST_DOWN] - u[K_FIRST_DOWN - 1]) > 1e-3


@pytest.mark.parametrize('mode', MODES)
def test_paper_step_down_is_the_cause_of_the_move_at_141(config, paper, mode):
    """Counterfactual: without the step down the inputs are identical up to K_FIRST_DOWN - 1
    and differ from K_FIRST_DOWN on, so the move there comes from the preview of the step."""
    params, settings, tuning = config
    no_down = SCENARIO.with_overrides(reference=ReferenceProfile([0.0, T_UP], [LOW, HIGH]))
    r = run_closed_loop(mode, no_down, params, settings, tuning)
    u = paper[mode].inlet_flow
    np.testing.assert_allclose(r.inlet_flow[:K_FIRST_DOWN], u[:K_FIRST_DOWN], rtol=0.0, atol=1e-12)
    assert abs(r.inlet_flow[K_FIRST_DOWN] - u[K_FIRST_DOWN]) > 1e-3


@pytest.mark.parametrize('mode', MODES)
def test_paper_moves_at_the_rate_limit(paper, mode):
    d = rates(paper[mode])
    up = np.abs(d[K_FIRST_UP:K_UP + 10] - SETTINGS.dq_max) <= 1e-12
    down = np.abs(d[K_FIRST_DOWN:K_DOWN + 10] - SETTINGS.dq_min) <= 1e-12
    assert longest_run(up) >= 4, d[K_FIRST_UP:K_UP + 10]
    assert longest_run(down) >= 8, d[K_FIRST_DOWN:K_DOWN + 10]


@pytest.mark.parametrize('mode', MODES)
def test_paper_saturates_at_q_max_while_filling(paper, mode):
    r = paper[mode]
    at_max = np.abs(r.inlet_flow - PARAMS.q_max) <= 1e-12
    assert not at_max[:K_FIRST_UP].any() and not at_max[K_DOWN:].any()
    assert longest_run(at_max[K_FIRST_UP:K_DOWN]) >= 40  # NMPC 55 samples, LMPC 57 (from k = 22)
    k = np.flatnonzero(at_max)
    assert np.all(np.diff(r.level[k[0]:k[-1] + 2]) > 0.0)  # filling throughout
    # The lower bound is reached (q_min = 0) while draining after the step down.
    assert np.any(r.inlet_flow[K_DOWN:] == PARAMS.q_min)


def test_nmpc_settles_at_exact_steady_state_flows(config, paper):
    params, _, _ = config
    u = paper['nmpc'].inlet_flow
    assert abs(u[K_FIRST_DOWN - 1] - params.k_v * math.sqrt(HIGH)) < 1e-4  # the last sample on the plateau
    assert abs(u[-1] - params.k_v * math.sqrt(LOW)) < 1e-4  # the last sample
    assert abs(u[K_FIRST_DOWN - 1] - 0.094868) < 1e-4 and abs(u[-1] - 0.047434) < 1e-4  # SPEC section 5's numbers
    level = paper['nmpc'].level
    assert abs(level[K_FIRST_DOWN - 1] - HIGH) < 1e-4 and abs(level[-1] - LOW) < 1e-4


def test_lmpc_undershoots_more_than_nmpc_on_the_step_down(paper, metrics):
    lowest = {mode: float(np.min(paper[mode].level[K_DOWN:])) for mode in MODES}
    assert lowest['lmpc'] <= lowest['nmpc'] - 0.02, lowest  # measured 0.316 vs 0.372 m
    for mode in MODES:
        assert metrics[mode].lowest_level_after_step_down == pytest.approx(lowest[mode], abs=1e-15)
    assert metrics['lmpc'].undershoot >= metrics['nmpc'].undershoot + 0.02


def test_nmpc_tracks_better(metrics):
    iae = {mode: metrics[mode].iae for mode in MODES}
    assert iae['nmpc'] < iae['lmpc'], iae
    # The figures of the README's results table (40.689, 42.880 m s), to 1 %: a run cut short
    # by a slow solve may move them a little, a changed formula (a trapezoid, a missing T_s) more.
    assert iae == pytest.approx({'nmpc': 40.689, 'lmpc': 42.880}, rel=0.01)


def test_metrics_of_a_hand_computed_trajectory(config):
    """Five samples, worked out by hand: the reference steps from 0.4 to 0.8 m at the third,
    the level lags: |r - h| = 0, 0.1, 0.3, 0.1, 0.1 m."""
    params, settings, _ = config
    t = np.arange(5) * params.T_s
    reference = np.array([0.4, 0.4, 0.8, 0.8, 0.8])
    level = np.array([0.4, 0.5, 0.5, 0.7, 0.9])
    flow = np.full(5, params.q_L)
    m = compute_metrics(t, reference, level, flow, np.array([1e-3, 2e-3, 4e-3, 3e-3, 5e-3]), params, settings,
                        params.q_L)
    assert m.iae == pytest.approx(0.6 * params.T_s, rel=1e-12)  # sum |r - h| * T_s
    assert m.ise == pytest.approx(0.12 * params.T_s, rel=1e-12)  # sum (r - h)^2 * T_s
    assert m.overshoot == pytest.approx(0.1, abs=1e-12) and m.undershoot == 0.0
    assert m.violations == 0 and (m.solve_time_median, m.solve_time_max) == (3e-3, 5e-3)


def test_csv_round_trip(tmp_path, paper):
    r = paper['nmpc']
    path = tmp_path / 'nmpc.csv'
    r.write_csv(path)
    assert path.read_text().splitlines()[0] == ','.join(CSV_COLUMNS)
    back = ClosedLoopResult.read_csv(path, mode='nmpc')
    for a, b in zip(r.columns(), back.columns()):
        assert np.array_equal(a, b)  # repr(float) round-trips exactly


# -- offset-free ------------------------------------------------------------------------

D_TRUE = -0.005


@pytest.fixture(scope='module')
def offset_free(config):
    params, settings, tuning = config
    scenario = SCENARIO.with_overrides(
        reference=ReferenceProfile.constant(0.8), duration=600.0, disturbance=D_TRUE, disturbance_start=0.0)
    return {mode: run_closed_loop(mode, scenario, params, settings, tuning) for mode in MODES}


@pytest.mark.parametrize('mode', MODES)
def test_offset_free_with_constant_inflow_disturbance(offset_free, mode):
    r = offset_free[mode]
    assert r.level[0] == SCENARIO.initial_level and np.all(r.reference == 0.8)
    assert r.success.all()
    last = r.t >= 400.0  # the last 200 s
    assert np.all(np.abs(r.level[last] - 0.8) < 1e-3), np.max(np.abs(r.level[last] - 0.8))
    assert abs(r.level[-1] - 0.8) < 1e-4
    # At rest, the applied flow balances the valve and the disturbance.
    assert r.inlet_flow[-1] + D_TRUE == pytest.approx(PARAMS.k_v * math.sqrt(r.level[-1]), abs=1e-5)


def test_ekf_disturbance_estimate_converges(offset_free):
    d_hat = offset_free['nmpc'].disturbance_estimate
    assert d_hat[-1] == pytest.approx(D_TRUE, abs=1e-6)
    assert np.all(np.abs(d_hat[-50:] - D_TRUE) < 1e-5)


# -- near the linearisation point -------------------------------------------------------

def test_nmpc_and_lmpc_agree_near_linearisation_point(config):
    params, settings, tuning = config
    h_L = params.h_L
    scenario = SCENARIO.with_overrides(initial_level=h_L, reference=ReferenceProfile([0.0, 50.0], [h_L, h_L + 0.02]),
                                       duration=200.0)
    un, ul = (run_closed_loop(mode, scenario, params, settings, tuning).inlet_flow for mode in MODES)
    move = float(np.max(np.abs(un - params.q_L)))
    assert move > 1e-3  # the flow did move (about 2.2e-3 m^3/s)
    assert np.max(np.abs(un - ul)) <= 0.05 * move  # measured 2.5 % of the move

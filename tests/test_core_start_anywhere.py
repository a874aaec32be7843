"""Core: the stack starts bumplessly at any level (SPEC section 4, initial state from the
first measurement), and from an empty tank it fills without more overshoot than in the
paper's scenario."""
import numpy as np
import pytest

from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.metrics import compute_metrics
from tank_bringup_scripts.scenario import paper_scenario
from tank_estimator.filters import load_estimator_tuning, make_filter
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters, steady_state_flow
from support.limits import PAPER_MODES
from tank_plant.modes import MODES
from tank_plant.process import resting_flow

#: Levels the stack is started at [m], across the whole tank.
START_LEVELS = (0.05, 0.2, 1.0, 1.6, 1.9)
#: A start at rest may move the level by at most this much [m].
BUMP_LIMIT = 1e-3
HOLD_DURATION = 200.0  # s


def resting_disturbance(h, params):
    """An inflow disturbance [m^3/s] that lets the valve hold ``h`` at rest: none where
    k_v*sqrt(h) is within the valve's range, else what the valve lacks plus 10 % of q_max
    (so the valve is not at its bound)."""
    need = float(steady_state_flow(h, params))
    return 0.0 if need <= params.q_max else need - 0.9 * params.q_max


def hold_scenario(h, params):
    return paper_scenario().with_overrides(initial_level=h, reference=ReferenceProfile([0.0], [h]),
                                           duration=HOLD_DURATION, disturbance=resting_disturbance(h, params))


@pytest.fixture(scope='module')
def config():
    return load_tank_parameters(), load_mpc_settings(), load_estimator_tuning()


def test_resting_flow_holds_the_level_with_the_disturbance(config):
    params, _, _ = config
    for h in START_LEVELS:
        d = resting_disturbance(h, params)
        u = resting_flow(h, d, params)
        assert params.q_min <= u <= params.q_max
        assert u + d == pytest.approx(float(steady_state_flow(h, params)), abs=1e-15)
    # where no valve flow can hold the level, the nearest one
    assert resting_flow(params.h_max, 0.0, params) == params.q_max


@pytest.mark.parametrize('design_model', ['nonlinear', 'linear'])
def test_filter_starts_at_the_first_measurement_as_a_steady_state(config, design_model):
    params, _, tuning = config
    for h in START_LEVELS:
        f = make_filter(design_model, params, tuning)
        u = resting_flow(h, resting_disturbance(h, params), params)
        f.correct(h, applied_flow=u)
        assert f.level == pytest.approx(h, abs=1e-15)
        before = f.level
        f.propagate(u)  # a steady state of the design model: the prediction stays put
        assert f.level == pytest.approx(before, abs=1e-12)


def test_filter_without_known_flow_starts_with_the_tuned_disturbance(config):
    params, _, tuning = config
    f = make_filter('nonlinear', params, tuning.__class__(**{**tuning.__dict__, 'd0': 0.002}))
    f.correct(1.0)
    assert (f.level, f.disturbance) == (1.0, 0.002)


@pytest.mark.parametrize('mode', MODES)
@pytest.mark.parametrize('h0', START_LEVELS)
def test_start_at_rest_anywhere_is_bumpless_offline(config, mode, h0):
    params, settings, tuning = config
    r = run_closed_loop(mode, hold_scenario(h0, params), params, settings, tuning)
    assert np.max(np.abs(r.level - h0)) <= BUMP_LIMIT
    assert np.all(r.success)


@pytest.mark.parametrize('mode', PAPER_MODES)
def test_filling_an_empty_tank_overshoots_no_more_than_the_paper(config, offline_paper, mode):
    """From an empty tank with the inlet closed to the paper's upper level: the overshoot is
    the paper's step-up overshoot (both arrive saturated at q_max from below) within 0.01 mm."""
    params, settings, tuning = config
    paper = paper_scenario()
    top = max(paper.reference.levels)
    r = offline_paper[mode]
    paper_overshoot = compute_metrics(r.t, r.reference, r.level, r.inlet_flow, r.solve_time, params, settings,
                                      r.initial_flow).overshoot
    empty = paper.with_overrides(initial_level=0.0, initial_flow=params.q_min,
                                 reference=ReferenceProfile([0.0], [top]), duration=paper.duration)
    e = run_closed_loop(mode, empty, params, settings, tuning)
    assert e.level[0] == 0.0 and e.initial_flow == params.q_min
    assert abs(e.level[-1] - top) <= BUMP_LIMIT  # it gets there
    assert np.max(e.level) - top <= paper_overshoot + 1e-5
    assert np.all(e.success)

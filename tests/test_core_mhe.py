"""Core: the moving-horizon estimator of SPEC section 7: settings, the filter interface,
start-up, bounds, fallback, and its estimates against the EKF's in closed loop."""
import math
import time

import numpy as np
import pytest

from tank_bringup_scripts.scenario import paper_scenario
from tank_estimator.filters import EstimatorTuning, ExtendedKalmanFilter, load_estimator_tuning
from tank_estimator.mhe import MHESettings, MovingHorizonEstimator
from tank_mpc.nmpc import NMPC
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters
from tank_plant.process import resting_flow
from tank_plant.simulator import TankSimulator


@pytest.fixture(scope='module')
def params():
    return load_tank_parameters()


@pytest.fixture(scope='module')
def tuning():
    return load_estimator_tuning()


@pytest.fixture(scope='module')
def mhe(params, tuning):
    """One estimator for the tests that reset it first (the NLP is built once)."""
    return MovingHorizonEstimator(params, tuning)


# -- settings --------------------------------------------------------------------------

@pytest.mark.parametrize('changes, message', [
    ({'window': 0}, 'estimator.mhe.window'),
    ({'window': 2.5}, 'estimator.mhe.window'),
    ({'window': True}, 'estimator.mhe.window'),
    ({'d_max': -0.01}, 'estimator.mhe.disturbance_max'),
    ({'d_max': math.inf}, 'estimator.mhe.disturbance_max'),
    ({'arrival': 'guess'}, 'estimator.mhe.arrival_cost'),
    ({'max_iter': 0}, 'estimator.mhe.max_iterations'),
    ({'tol': 0.0}, 'estimator.mhe.tolerance'),
])
def test_settings_reject_bad_values_naming_the_parameter(changes, message):
    with pytest.raises(ValueError, match=message):
        MHESettings(**changes)


def test_settings_defaults_and_mapping(params):
    s = MHESettings()
    assert s.window == 10 and s.arrival == 'filter' and s.disturbance_bound(params) == params.q_max
    assert MHESettings.from_mapping({}) == s
    t = MHESettings.from_mapping({'estimator.mhe.window': 5, 'estimator.mhe.disturbance_max': 0.02})
    assert t.window == 5 and t.disturbance_bound(params) == 0.02
    assert MHESettings.from_mapping(t.to_mapping()) == t


# -- the filter interface ----------------------------------------------------------------

def test_starts_from_the_first_measurement(mhe, params, tuning):
    mhe.reset()
    assert mhe.design_model == 'nonlinear'
    assert mhe.level == params.h_L and mhe.disturbance == tuning.d0  # nothing measured yet
    mhe.correct(1.9)
    assert mhe.level == pytest.approx(1.9, abs=1e-9) and mhe.disturbance == pytest.approx(0.0, abs=1e-9)
    assert mhe.window_length == 1 and mhe.failures == 0
    mhe.reset(level=0.3, disturbance=0.001)  # a given prior is kept
    mhe.correct(0.3)
    assert mhe.level == pytest.approx(0.3, abs=1e-9) and mhe.disturbance == pytest.approx(0.001, abs=1e-9)


@pytest.mark.parametrize('h', [0.05, 0.4, 1.6])
def test_stays_put_at_a_steady_state(mhe, params, h):
    mhe.reset()
    q = params.k_v * math.sqrt(h)
    for k in range(2 * mhe.M + 5):
        mhe.correct(h)
        assert mhe.window_length == min(k + 1, mhe.M + 1)
        assert abs(mhe.level - h) < 1e-8 and abs(mhe.disturbance) < 1e-8
        mhe.propagate(q)
        assert abs(mhe.level - h) < 1e-8
    assert mhe.failures == 0 and mhe.last_status == 'Solve_Succeeded'


def test_follows_the_ekf_without_active_bounds(params, tuning):
    """Away from the bounds, with the EKF's arrival cost, the MHE is the EKF up to the
    nonlinearity of one sample: a step of the true disturbance, noise-free."""
    mhe, ekf = MovingHorizonEstimator(params, tuning), ExtendedKalmanFilter(params, tuning)
    plant = TankSimulator(params, 0.8, disturbance=lambda t: 0.004 if t >= 20.0 else 0.0)
    ekf.reset(level=0.8)
    u = params.k_v * math.sqrt(0.8)
    for _ in range(60):
        y = plant.measure()
        mhe.correct(y)
        ekf.correct(y)
        assert abs(mhe.level - ekf.level) < 2e-4 and abs(mhe.disturbance - ekf.disturbance) < 2e-4
        plant.step(u, params.T_s)
        mhe.propagate(u)
        ekf.propagate(u)
    assert mhe.disturbance == pytest.approx(0.004, abs=1e-4) and mhe.failures == 0


def test_a_sample_without_a_measurement_is_predicted(mhe, params):
    mhe.reset()
    q = params.k_v * math.sqrt(0.4)
    for _ in range(4):
        mhe.correct(0.4)
        mhe.propagate(q)
    mhe.propagate(q + 0.01)  # no measurement in between
    predicted = mhe.level
    assert predicted > 0.4
    mhe.correct(predicted)
    assert mhe.level == pytest.approx(predicted, abs=1e-6) and mhe.failures == 0
    assert mhe.window_length == 6


def test_bad_input_is_rejected_and_changes_nothing(mhe):
    mhe.reset()
    mhe.correct(0.5)
    before = (mhe.level, mhe.disturbance, mhe.window_length)
    with pytest.raises(ValueError, match='measured level'):
        mhe.correct(math.nan)
    with pytest.raises(ValueError, match='applied inlet flow'):
        mhe.propagate(math.inf)
    assert (mhe.level, mhe.disturbance, mhe.window_length) == before


def noisy_run(estimators, params, samples, rng, retune=None, at=None):
    """Feed every estimator the same noisy readings of a resting tank at 0.4 m (2 cm noise),
    replacing the tuning of ``retune`` (a list) by ``at`` after half the samples; per sample and
    estimator the distance |estimate - reading| [m] after the correction."""
    q = params.k_v * math.sqrt(0.4)
    gaps = []
    for k in range(samples):
        if k == samples // 2:
            for estimator in retune or []:
                estimator.tuning = at
        y = 0.4 + 0.02 * rng.normal()
        for estimator in estimators:
            estimator.correct(y)
        gaps.append([abs(e.level - y) for e in estimators])
        for estimator in estimators:
            estimator.propagate(q)
    return np.array(gaps)


TRUST_READINGS = EstimatorTuning(q_h=1e-2, q_d=1e-4, R=1e-8, p0_h=1e-4, p0_d=1e-4)


def test_tuning_replaced_at_run_time_changes_the_estimate(params, tuning):
    """After a retune to a tiny measurement noise R the MHE's estimate follows the readings
    (it smoothed 2 cm of noise before), while an MHE kept on the old tuning goes on smoothing."""
    kept, retuned = MovingHorizonEstimator(params, tuning), MovingHorizonEstimator(params, tuning)
    gaps = noisy_run([kept, retuned], params, 24, np.random.default_rng(7), retune=[retuned], at=TRUST_READINGS)
    before, after = gaps[:12], gaps[-6:]  # after: the window holds only readings weighted by the new R
    assert np.array_equal(before[:, 0], before[:, 1])
    assert after[:, 0].mean() > 1e-3, after  # the old tuning smooths the noise (measured: 2.8 mm)
    assert after[:, 1].max() < 1e-5, after  # the new one trusts the readings (measured: < 3e-8 m)
    assert retuned.tuning is TRUST_READINGS and kept.failures == retuned.failures == 0


def test_tuning_replaced_at_run_time_reaches_the_fallback(params, tuning):
    """A failing MHE (one iteration) falls back to its EKF: after the retune that is an EKF
    retuned at the same sample, not one on the old tuning."""
    mhe = MovingHorizonEstimator(params, tuning, MHESettings(max_iter=1))
    ekf, old = ExtendedKalmanFilter(params, tuning), ExtendedKalmanFilter(params, tuning)
    noisy_run([mhe, ekf, old], params, 12, np.random.default_rng(8), retune=[mhe, ekf], at=TRUST_READINGS)
    assert mhe.last_status == 'Maximum_Iterations_Exceeded'
    assert mhe.level == pytest.approx(ekf.level, abs=1e-12) and mhe.disturbance == pytest.approx(ekf.disturbance, abs=1e-12)
    assert abs(mhe.level - old.level) > 1e-3, (mhe.level, old.level)


def test_bounds_hold_in_the_whole_window(params, tuning):
    """An empty tank read with 1 cm noise (about half the readings clipped at 0) and a true
    disturbance beyond d_max: level in [0, h_max] and |d| <= d_max at every sample."""
    d_max = 0.003
    mhe = MovingHorizonEstimator(params, tuning, MHESettings(d_max=d_max))
    rng = np.random.default_rng(3)
    lowest = 0.0
    for k in range(40):
        mhe.correct(max(0.01 * rng.normal(), 0.0) if k < 20 else 0.5 + 0.01 * rng.normal())
        x = mhe._warm['x']
        assert np.all(x[0::4] >= 0.0) and np.all(x[0::4] <= params.h_max)
        assert np.all(np.abs(x[1::4]) <= d_max + 1e-12)
        assert 0.0 <= mhe.level <= params.h_max and abs(mhe.disturbance) <= d_max
        lowest = min(lowest, float(np.min(x[1::4])))
        mhe.propagate(0.0 if k < 20 else 0.08)  # then 0.08 m^3/s with the level far too high
    assert lowest == pytest.approx(-d_max, abs=1e-9)  # the bound was active
    assert mhe.failures == 0


def test_a_failed_solve_falls_back_to_the_ekf(params, tuning):
    mhe = MovingHorizonEstimator(params, tuning, MHESettings(max_iter=1))
    ekf = ExtendedKalmanFilter(params, tuning)
    rng = np.random.default_rng(0)
    fell_back = 0
    for k in range(15):
        y = 0.4 + 0.02 * rng.normal()
        failures = mhe.failures
        mhe.correct(y)
        ekf.correct(y)
        if mhe.failures > failures:
            fell_back += 1
            assert mhe.last_status == 'Maximum_Iterations_Exceeded'
            assert mhe.level == pytest.approx(ekf.level, abs=1e-12)
            assert mhe.disturbance == pytest.approx(ekf.disturbance, abs=1e-12)
        mhe.propagate(0.05)
        ekf.propagate(0.05)
    assert fell_back >= 10 and mhe.solves == 15


# -- closed loop: the MHE against the EKF ----------------------------------------------------

def closed_loop(estimator, scenario, params, settings):
    """NMPC with ``estimator`` on ``scenario``: true levels, estimates, estimation times [s]."""
    controller = NMPC(params, settings)
    plant = TankSimulator(params, scenario.initial_level, disturbance=scenario.total_disturbance,
                          noise_std=scenario.noise_std, seed=scenario.seed)
    n = scenario.samples(params)
    level, estimate, times = np.empty(n), np.empty(n), np.empty(n)
    u_prev = resting_flow(scenario.initial_level, scenario.disturbance_at(0.0), params)
    for k in range(n):
        y = plant.measure()
        start = time.perf_counter()
        estimator.correct(y, applied_flow=u_prev)
        times[k] = time.perf_counter() - start
        level[k], estimate[k] = plant.h, estimator.level
        solution = controller.solve(estimator.level, u_prev, estimator.disturbance,
                                    scenario.reference.preview(k * params.T_s, settings.N, params.T_s))
        plant.step(solution.u, params.T_s)
        estimator.propagate(solution.u)
        u_prev = solution.u
    return level, estimate, times


SCENARIOS = {
    'paper': {},
    'down_to_0.05_noise_5mm': {'reference': ReferenceProfile([0.0, 50.0], [0.4, 0.05]), 'noise_std': 0.005,
                               'seed': 1},
}


@pytest.mark.parametrize('name', SCENARIOS)
def test_rmse_within_ten_percent_of_the_ekf(params, tuning, name):
    settings = load_mpc_settings()
    scenario = paper_scenario().with_overrides(**SCENARIOS[name])
    mhe = MovingHorizonEstimator(params, tuning)
    rmse = {}
    for label, estimator in (('ekf', ExtendedKalmanFilter(params, tuning)), ('mhe', mhe)):
        estimator.reset(level=scenario.initial_level)
        level, estimate, _ = closed_loop(estimator, scenario, params, settings)
        rmse[label] = float(np.sqrt(np.mean((estimate - level) ** 2)))
        assert np.all(estimate >= 0.0) and np.all(estimate <= params.h_max)
    # measured: paper 0.0537 mm both; 0.05 m with 5 mm noise 4.350 (EKF) vs 4.352 mm (MHE)
    assert rmse['mhe'] <= 1.1 * rmse['ekf'], rmse
    assert mhe.failures == 0
    # the estimation time is a benchmark figure (make bench), not a unit-test assertion

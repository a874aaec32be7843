"""Core: the offset-free estimators (EKF on the Euler model, KF on the linear model)."""
import math

import numpy as np
import pytest

from tank_estimator.filters import (
    EstimatorTuning,
    ExtendedKalmanFilter,
    LinearKalmanFilter,
    load_estimator_tuning,
    make_filter,
)
from tank_plant.model import linearise, load_tank_parameters
from tank_plant.simulator import TankSimulator


PARAMS = load_tank_parameters()


@pytest.fixture(scope='module')
def params():
    return PARAMS


@pytest.fixture(scope='module')
def tuning():
    return load_estimator_tuning()


def test_make_filter(params, tuning):
    assert isinstance(make_filter('nonlinear', params, tuning), ExtendedKalmanFilter)
    assert isinstance(make_filter('linear', params, tuning), LinearKalmanFilter)
    with pytest.raises(ValueError, match='design model'):
        make_filter('quadratic', params, tuning)


def retuned(tuning):
    """A tuning other than ``tuning`` in every value."""
    return tuning.replace(q_h=3 * tuning.q_h + 1e-6, q_d=2 * tuning.q_d + 1e-5, R=0.25 * tuning.R,
                          p0_h=10 * tuning.p0_h + 1e-6, p0_d=20 * tuning.p0_d + 1e-6, d0=tuning.d0 + 0.004)


@pytest.mark.parametrize('design', ['nonlinear', 'linear'])
@pytest.mark.parametrize('which', ['package', 'retuned'])
def test_initial_state_and_first_step_follow_the_tuning(params, tuning, design, which):
    """The filter starts at (h_L, d_0) with P_0 = diag(p0_h, p0_d) of its tuning (SPEC section 4),
    and its first correction and prediction use that tuning's R and Q_w: the Kalman update
    written out by hand, whatever the numbers of the tuning are."""
    t = {'package': tuning, 'retuned': retuned(tuning)}[which]
    f = make_filter(design, params, t)
    assert f.level == params.h_L and f.disturbance == t.d0
    assert np.array_equal(f.P, np.diag([t.p0_h, t.p0_d])) and np.array_equal(t.Q_w, np.diag([t.q_h, t.q_d]))
    f.reset(level=params.h_L)  # started (not started by the first measurement)
    assert f.level == params.h_L and f.disturbance == t.d0 and np.array_equal(f.P, np.diag([t.p0_h, t.p0_d]))
    P0, y = f.P.copy(), params.h_L + 0.01
    f.correct(y)
    gain = P0[:, 0] / (P0[0, 0] + t.R)  # H = (1, 0): the level is measured
    assert f.level == pytest.approx(params.h_L + gain[0] * 0.01, rel=1e-9)
    assert f.disturbance == pytest.approx(t.d0 + gain[1] * 0.01, rel=1e-9)
    assert f.P[0, 0] == pytest.approx(P0[0, 0] * t.R / (P0[0, 0] + t.R), rel=1e-9)
    P1 = f.P.copy()
    f.propagate(params.q_L)
    assert f.P[1, 1] == pytest.approx(P1[1, 1] + t.q_d, rel=1e-9)  # d is a random walk: F[1] = (0, 1)


@pytest.mark.parametrize('h', [0.05, 0.4, 1.0, 1.6, PARAMS.h_max])
def test_ekf_stays_put_at_a_steady_state(params, tuning, h):
    f = make_filter('nonlinear', params, tuning)
    f.reset(level=h)
    q = params.k_v * math.sqrt(h)
    for _ in range(200):
        f.correct(h)
        assert abs(f.level - h) < 1e-12 and abs(f.disturbance) < 1e-12
        f.propagate(q)
        assert abs(f.level - h) < 1e-12 and abs(f.disturbance) < 1e-12
    assert abs(f.innovation) < 1e-12


def test_kf_stays_put_at_the_linearisation_point(params, tuning):
    f = make_filter('linear', params, tuning)
    for _ in range(200):
        f.correct(params.h_L)
        f.propagate(params.q_L)
        assert abs(f.level - params.h_L) < 1e-12 and abs(f.disturbance) < 1e-12


@pytest.mark.parametrize('h', [0.2, 1.0, 1.6])
def test_kf_stays_put_with_its_matching_disturbance(params, tuning, h):
    """Away from h_L the linear model needs a disturbance to hold h at q = k_v*sqrt(h):
    with that one, the estimate stays put too."""
    m = linearise(params)
    q = params.k_v * math.sqrt(h)
    dx, du = h - m.h_L, q - m.q_L
    d_match = (1.0 - m.a_d) * dx / m.b_d - du
    f = make_filter('linear', params, tuning)
    f.reset(level=h, disturbance=d_match)
    for _ in range(200):
        f.correct(h)
        f.propagate(q)
    assert f.level == pytest.approx(h, abs=1e-12)
    assert f.disturbance == pytest.approx(d_match, abs=1e-12)


def test_ekf_and_kf_agree_near_h_L(params, tuning):
    ekf, kf = make_filter('nonlinear', params, tuning), make_filter('linear', params, tuning)
    plant = TankSimulator(params, params.h_L)
    amplitude = 0.001
    inputs = params.q_L + amplitude * np.sin(np.arange(150) / 7.0)
    levels, dl, dd = [], [], []
    for u in inputs:
        y = plant.measure()
        ekf.correct(y)
        kf.correct(y)
        levels.append(y)
        dl.append(abs(ekf.level - kf.level))
        dd.append(abs(ekf.disturbance - kf.disturbance))
        assert abs(ekf.level - y) < 1e-3 and abs(kf.level - y) < 1e-3
        ekf.propagate(float(u))
        kf.propagate(float(u))
        plant.step(float(u), params.T_s)
    assert max(levels) - min(levels) > 0.02  # the level did move (about +-1.2 cm)
    assert max(dl) < 1e-5  # m
    assert max(dd) < 0.1 * amplitude  # m^3/s
    # Similar covariances: the Euler Jacobian (1 + a*T_s, b*T_s) = (0.860, 2.354) differs
    # from the ZOH model (a_d, b_d) = (0.870, 2.197) by up to 7 %.
    assert np.allclose(ekf.P, kf.P, rtol=0.15, atol=0.0)


def test_ekf_estimates_a_constant_inflow_disturbance(params, tuning):
    """Open loop, constant input and disturbance: d_hat converges to the true d."""
    d = -0.005
    h0 = 1.0
    q = params.k_v * math.sqrt(h0)
    plant = TankSimulator(params, h0, disturbance=d)
    f = make_filter('nonlinear', params, tuning)
    f.reset(level=h0)
    for _ in range(600):
        f.correct(plant.measure())
        f.propagate(q)
        plant.step(q, params.T_s)
    f.correct(plant.measure())
    assert f.disturbance == pytest.approx(d, abs=1e-5)
    assert f.level == pytest.approx(plant.h, abs=1e-6)


@pytest.mark.parametrize('design', ['nonlinear', 'linear'])
@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_and_input_rejected(params, tuning, design, bad):
    f = make_filter(design, params, tuning)
    z, P = f.z.copy(), f.P.copy()
    with pytest.raises(ValueError, match='measured level must be finite'):
        f.correct(bad)
    with pytest.raises(ValueError, match='applied inlet flow must be finite'):
        f.propagate(bad)
    assert np.array_equal(f.z, z) and np.array_equal(f.P, P)  # untouched


@pytest.mark.parametrize('design', ['nonlinear', 'linear'])
def test_level_estimate_stays_in_tank(params, tuning, design):
    f = make_filter(design, params, tuning)
    for _ in range(50):
        f.correct(-0.5)
        f.propagate(0.0)
        assert 0.0 <= f.level <= params.h_max
    for _ in range(50):
        f.correct(params.h_max + 0.5)
        f.propagate(params.q_max)
        assert 0.0 <= f.level <= params.h_max
    assert np.all(np.isfinite(f.z)) and np.all(np.isfinite(f.P))
    assert np.allclose(f.P, f.P.T) and np.all(np.linalg.eigvalsh(f.P) > 0.0)


def test_tuning_validation():
    with pytest.raises(ValueError, match='measurement_noise'):
        EstimatorTuning(q_h=1e-6, q_d=1e-4, R=0.0, p0_h=1e-4, p0_d=1e-4)
    with pytest.raises(ValueError, match='process_noise_level'):
        EstimatorTuning(q_h=-1.0, q_d=1e-4, R=1e-4, p0_h=1e-4, p0_d=1e-4)
    with pytest.raises(ValueError, match='finite'):
        EstimatorTuning(q_h=math.nan, q_d=1e-4, R=1e-4, p0_h=1e-4, p0_d=1e-4)

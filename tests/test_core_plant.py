"""Core: tank parameters, the plant ODE, the accurate simulator with its physical
limits and the linearised design model (SPEC sections 1 and 2)."""
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tank_plant.model import (
    area,
    euler_step,
    level_rate,
    linearise,
    load_tank_parameters,
    outflow,
    steady_state_flow,
    steady_state_level,
)
from tank_plant.simulator import DisturbanceProfile, IntegratorSettings, TankSimulator


PARAMS = load_tank_parameters()


@pytest.fixture(scope='module')
def params():
    return PARAMS


def spec_area(h, p=PARAMS):
    """A(h) = pi*(R2 + (R1 - R2)*h/h_max)^2 [m^2] (SPEC section 1), written out independently of tank_plant.model."""
    return math.pi * (p.R2 + (p.R1 - p.R2) * h / p.h_max) ** 2


def spec_level_rate(h, q, p=PARAMS):
    """dh/dt = (q - k_v*sqrt(h))/A(h) [m/s] (SPEC section 1), written out independently of tank_plant.model."""
    return (q - p.k_v * math.sqrt(max(h, 0.0))) / spec_area(h, p)


# -- parameters -------------------------------------------------------------------------

def test_parameters_are_the_spec_table(params):
    assert params.k_v == 0.075
    assert params.h_max == 2.0
    assert params.R1 == 1.0  # top
    assert params.R2 == 0.4  # bottom
    assert (params.q_min, params.q_max) == (0.0, 0.1)
    assert params.h_L == 0.4
    assert params.T_s == 2.0


def test_q_L_is_computed_from_h_L(params):
    assert params.q_L == pytest.approx(0.0474342, abs=1e-7)
    assert params.q_L == pytest.approx(params.k_v * math.sqrt(params.h_L), rel=1e-15)
    # It follows the linearisation level; it is never a parameter of its own.
    assert params.replace(h_L=1.0).q_L == pytest.approx(params.k_v, rel=1e-15)
    assert params.replace(h_L=1.6).q_L == pytest.approx(0.0948683, abs=1e-7)
    assert not any('q_L' in name or 'flow_l' in name.lower() for name in params.to_mapping())


def test_area_and_outflow(params):
    assert area(0.0, params) == pytest.approx(math.pi * params.R2 ** 2, rel=1e-15)  # bottom
    assert area(params.h_max, params) == pytest.approx(math.pi * params.R1 ** 2, rel=1e-15)  # top
    assert area(1.0, params) == pytest.approx(spec_area(1.0), rel=1e-15)
    assert outflow(1.6, params) == pytest.approx(params.k_v * math.sqrt(1.6), rel=1e-15)
    assert outflow(0.0, params) == 0.0
    assert outflow(-0.5, params) == 0.0  # an empty tank has no outflow, never sqrt(<0)


@pytest.mark.parametrize('h', [0.0, 0.05, 0.4, 1.0, 1.6, PARAMS.h_max])
@pytest.mark.parametrize('q', [PARAMS.q_min, 0.03, PARAMS.q_max])
def test_level_rate_is_the_spec_ode(params, h, q):
    assert level_rate(h, q, params) == pytest.approx(spec_level_rate(h, q), rel=1e-13, abs=1e-16)


def test_euler_design_model(params):
    x, u, d = 0.7, 0.08, -0.004
    expected = x + params.T_s * spec_level_rate(x, u + d)
    assert euler_step(x, u, d, params) == pytest.approx(expected, rel=1e-14)
    # Defined for every real level (no sqrt of a negative number, no NaN).
    assert math.isfinite(euler_step(-0.3, 0.05, 0.0, params))


@pytest.mark.parametrize('h', [0.0, 0.4, 1.6, PARAMS.h_max])
def test_steady_state_flow_and_level_are_inverse(params, h):
    q = steady_state_flow(h, params)
    assert q == pytest.approx(params.k_v * math.sqrt(h), rel=1e-15, abs=1e-18)
    assert steady_state_level(q, params) == pytest.approx(h, rel=1e-14, abs=1e-15)
    assert level_rate(h, q, params) == pytest.approx(0.0, abs=1e-16)


# -- linear model -----------------------------------------------------------------------

def test_linear_model_reference_numbers(params):
    m = linearise(params)
    assert m.h_L == params.h_L
    assert m.q_L == pytest.approx(0.0474342, abs=1e-7)
    assert m.a == pytest.approx(-0.0697983, abs=1e-6)
    assert m.b == pytest.approx(1.177182, abs=1e-6)
    assert m.a_d == pytest.approx(0.869709, abs=1e-6)
    assert m.b_d == pytest.approx(2.197420, abs=1e-6)
    assert m.T_s == params.T_s


@pytest.mark.parametrize('h_L', [0.2, 0.4, 1.0, 1.6])
def test_linear_model_formulas(params, h_L):
    m = linearise(params.replace(h_L=h_L))
    A = spec_area(h_L)
    a = -params.k_v / (2.0 * math.sqrt(h_L) * A)
    b = 1.0 / A
    T_s = params.T_s
    assert m.q_L == pytest.approx(params.k_v * math.sqrt(h_L), rel=1e-14)
    assert m.a == pytest.approx(a, rel=1e-12)
    assert m.b == pytest.approx(b, rel=1e-12)
    assert m.a_d == pytest.approx(math.exp(a * T_s), rel=1e-12)
    assert m.b_d == pytest.approx((math.exp(a * T_s) - 1.0) * b / a, rel=1e-12)
    # Same as linearise(p, h_L) with an explicit point.
    assert linearise(params, h_L).a == pytest.approx(m.a, rel=1e-15)


def test_linear_model_step_is_exact_zoh(params):
    """The discrete model equals the exact solution of the continuous linear ODE."""
    m = linearise(params)
    dx0, du, d = 0.05, 0.004, -0.001
    sol = solve_ivp(lambda t, y: [m.a * y[0] + m.b * (du + d)], (0.0, m.T_s), [dx0],
                    method='DOP853', rtol=1e-13, atol=1e-15)
    assert m.step(dx0, du, d) == pytest.approx(sol.y[0, -1], abs=1e-12)


@pytest.mark.parametrize('h_L', [0.0, PARAMS.h_max, -0.1, PARAMS.h_max + 0.5])
def test_linearisation_point_outside_tank_rejected(params, h_L):
    with pytest.raises(ValueError, match='linearisation level'):
        linearise(params, h_L)


# -- simulator --------------------------------------------------------------------------

@pytest.mark.parametrize('h0', [0.4, 1.6])
def test_steady_state_holds_level(params, h0):
    sim = TankSimulator(params, h0)
    q = params.k_v * math.sqrt(h0)
    for _ in range(100):  # 200 s
        sim.step(q, params.T_s)
        assert abs(sim.h - h0) < 1e-9
    assert sim.t == pytest.approx(200.0)
    assert sim.measure() == pytest.approx(h0, abs=1e-9)


def _input_sequence():
    # Fill, hold, drain, random: covers rising and falling levels over most of the tank.
    rng = np.random.default_rng(20240611)
    q_max = PARAMS.q_max
    return np.concatenate([np.full(40, q_max), np.full(10, 0.6 * q_max), np.full(40, 0.1 * q_max),
                           rng.uniform(PARAMS.q_min, q_max, 40)])


def _run(params, inputs, integrator=None):
    h0 = params.h_L
    sim = TankSimulator(params, h0) if integrator is None else TankSimulator(params, h0, integrator=integrator)
    levels = []
    for q in inputs:
        levels.append(sim.step(float(q), params.T_s))
    return np.array(levels)


def test_default_integrator_matches_tight_reference(params):
    inputs = _input_sequence()
    default = _run(params, inputs)
    assert default.max() - default.min() > 0.8  # the sequence really sweeps the tank
    assert 0.0 < default.min() and default.max() < params.h_max
    for method in ('DOP853', 'Radau'):
        reference = _run(params, inputs, IntegratorSettings(rtol=1e-13, atol=1e-15, method=method))
        assert np.max(np.abs(default - reference)) < 1e-8, method


def test_simulator_integrates_the_spec_ode_not_euler(params):
    """One sample of a large transient against an independent integration of SPEC's ODE."""
    h0, q = params.h_L, params.q_max
    sim = TankSimulator(params, h0)
    h = sim.step(q, params.T_s)
    exact = solve_ivp(lambda t, y: [spec_level_rate(y[0], q)], (0.0, params.T_s), [h0],
                      method='Radau', rtol=1e-13, atol=1e-15).y[0, -1]
    assert h == pytest.approx(exact, abs=1e-9)
    # The Euler design model is visibly different over one sample.
    assert abs(euler_step(h0, q, 0.0, params) - h) > 1e-3


def test_integrator_settings_are_validated():
    with pytest.raises(ValueError, match='rtol'):
        IntegratorSettings(rtol=1e-6)  # SPEC: 1e-8 or better
    with pytest.raises(ValueError, match='atol'):
        IntegratorSettings(atol=0.0)


def test_drains_to_empty_and_stays_empty(params):
    sim = TankSimulator(params, 0.4)
    levels = [sim.step(0.0, params.T_s) for _ in range(30)]
    assert min(levels) == 0.0
    assert all(h >= 0.0 for h in levels)
    first_empty = levels.index(0.0)
    assert first_empty < 10  # the valve empties 0.4 m within seconds
    assert all(h == 0.0 for h in levels[first_empty:])
    assert sim.measure() == 0.0
    # A net outflow (negative disturbance larger than the inflow) keeps it empty.
    sim = TankSimulator(params, 0.05, disturbance=-0.02)
    for _ in range(50):
        assert sim.step(0.01, params.T_s) >= 0.0
    assert sim.h == 0.0
    # ...and it refills as soon as the net inflow is positive.
    assert sim.step(0.05, params.T_s) > 0.0


def test_overflow_stays_full_and_spills(params):
    d = 0.02
    q_full = params.k_v * math.sqrt(params.h_max)
    assert params.q_max < q_full < params.q_max + d  # only the disturbance makes it overflow
    sim = TankSimulator(params, 1.9, disturbance=d)
    levels = [sim.step(params.q_max, params.T_s) for _ in range(30)]
    assert max(levels) == params.h_max
    assert all(h <= params.h_max for h in levels)
    first_full = levels.index(params.h_max)
    assert all(h == params.h_max for h in levels[first_full:])
    assert sim.spilled_volume > 0.0
    assert sim.measure() == params.h_max
    # While full, exactly the excess inflow spills.
    before = sim.spilled_volume
    for _ in range(10):
        sim.step(params.q_max, params.T_s)
    assert sim.h == params.h_max
    assert sim.spilled_volume - before == pytest.approx((params.q_max + d - q_full) * 20.0, rel=1e-9)
    # Below the overflow flow, the level falls again and nothing more spills.
    spilled = sim.spilled_volume
    assert sim.step(0.0, params.T_s) < params.h_max
    assert sim.spilled_volume == spilled


def test_no_overflow_without_excess_inflow(params):
    """q_max alone holds the level below h_max: steady state (q_max/k_v)^2 = 1.78 m
    (time constant about 100 s there, so 1200 s to settle to 1e-6 m)."""
    sim = TankSimulator(params, 1.9)
    levels = [sim.step(params.q_max, params.T_s) for _ in range(600)]
    assert np.all(np.diff(levels) < 0.0)
    assert levels[-1] == pytest.approx((params.q_max / params.k_v) ** 2, abs=1e-6)
    assert sim.spilled_volume == 0.0


def test_time_varying_disturbance(params):
    h0, T_s = params.h_L, params.T_s
    sim = TankSimulator(params, h0, disturbance=lambda t: 0.01 if t >= 2 * T_s else 0.0)
    q = params.q_L
    assert sim.step(q, T_s) == pytest.approx(h0, abs=1e-9)
    assert sim.step(q, T_s) == pytest.approx(h0, abs=1e-9)
    assert sim.step(q, T_s) > h0 + 1e-3


def test_measurement_noise_is_seeded(params):
    a = TankSimulator(params, 1.0, noise_std=0.01, seed=7)
    b = TankSimulator(params, 1.0, noise_std=0.01, seed=7)
    ya = np.array([a.measure() for _ in range(2000)])
    yb = np.array([b.measure() for _ in range(2000)])
    assert np.array_equal(ya, yb)
    assert np.std(ya) == pytest.approx(0.01, rel=0.1)
    assert np.mean(ya) == pytest.approx(1.0, abs=1e-3)
    assert np.all((ya >= 0.0) & (ya <= params.h_max))


@pytest.mark.parametrize('q', [math.nan, math.inf, -math.inf])
def test_non_finite_flow_rejected(params, q):
    sim = TankSimulator(params, 0.4)
    with pytest.raises(ValueError, match='inlet flow must be finite'):
        sim.step(q, params.T_s)
    assert sim.h == 0.4 and sim.t == 0.0  # nothing happened


@pytest.mark.parametrize('h0', [-1e-6, -0.1, PARAMS.h_max + 1e-6, PARAMS.h_max + 1.0, math.nan, math.inf])
def test_initial_level_outside_tank_rejected(params, h0):
    with pytest.raises(ValueError, match=r'initial level must lie in \[0, h_max\]'):
        TankSimulator(params, h0)


@pytest.mark.parametrize('h0', [0.0, PARAMS.h_max])
def test_initial_level_at_limits_accepted(params, h0):
    assert TankSimulator(params, h0).h == h0


def test_bad_duration_and_noise_rejected(params):
    sim = TankSimulator(params, 0.4)
    with pytest.raises(ValueError, match='duration'):
        sim.step(0.05, -1.0)
    with pytest.raises(ValueError, match='duration'):
        sim.step(0.05, math.nan)
    with pytest.raises(ValueError, match='noise_std'):
        TankSimulator(params, 0.4, noise_std=-0.1)


def test_profile_plus_step_is_the_sum_and_knows_its_changes():
    profile = DisturbanceProfile((4.0, 8.0), (0.01, -0.005))
    total = profile.plus_step(0.002, 6.0)
    for t in (0.0, 3.9, 4.0, 5.0, 6.0, 7.9, 8.0, 100.0):
        assert total(t) == (0.002 if t >= 6.0 else 0.0) + profile(t), t
    assert [total.next_change(t) for t in (0.0, 4.0, 5.0, 8.0)] == [4.0, 6.0, 6.0, math.inf]
    assert DisturbanceProfile().plus_step(0.0, 0.0)(1.0) == 0.0


def test_interior_samples_do_not_load_scipy():
    """Away from the limits, CVODES (CasADi) integrates; scipy, 0.7 s to import, stays unloaded:
    a plant node starts that much faster. At a limit, scipy's DOP853 with events takes over."""
    code = ("import sys\n"
            "from tank_plant.model import load_tank_parameters\n"
            "from tank_plant.simulator import TankSimulator\n"
            "p = load_tank_parameters()\n"
            "sim = TankSimulator(p, 0.4)\n"
            "for q in (0.1, 0.0, 0.05): sim.step(q, p.T_s)\n"
            "print('scipy.integrate' in sys.modules)\n"
            "empty = TankSimulator(p, 0.01)\n"
            "empty.step(0.0, 10 * p.T_s)\n"
            "print('scipy.integrate' in sys.modules, empty.h)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True", "0.0"], out

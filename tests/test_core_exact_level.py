"""The closed-form level of tank_plant.exact_level (the fleet's plants): as a DOP853
integration at rtol 2.3e-14 to 1e-12 m, rising, falling, at rest, draining and over long
stretches; None where a limit is met; and the simulator with it gives the level, spill and
empty tank of the CVODES simulator."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tank_plant.exact_level import level_after
from tank_plant.model import level_rate, load_tank_parameters
from tank_plant.simulator import CVODES, EXACT, IntegratorSettings, TankSimulator

P = load_tank_parameters()
AT_REST = P.k_v * math.sqrt(0.4)  # the flow that holds 0.4 m


def reference(h0: float, q: float, dt: float) -> float:
    sol = solve_ivp(lambda _t, y: [float(level_rate(y[0], q, P))], (0.0, dt), [h0], method="DOP853",
                    rtol=2.3e-14, atol=1e-16)
    return float(sol.y[0, -1])


CASES = [(h0, q, dt) for h0 in (0.05, 0.4, 1.0, 1.9) for q in (0.0, -0.01, 0.01, AT_REST, 0.06)
         for dt in (1e-3, 2.0, 30.0)]


@pytest.mark.parametrize("h0, q, dt", CASES)
def test_level_as_a_fine_integration(h0, q, dt):
    h = level_after(h0, q, dt, P)
    expected = reference(h0, q, dt)
    if h is None:  # a limit within dt: the fine integration gets there too
        assert expected <= 1e-9 or expected >= P.h_max - 1e-9, (h0, q, dt, expected)
    else:
        assert abs(h - expected) < 1e-12, (h0, q, dt, h, expected)


def test_at_rest_and_near_it():
    assert level_after(0.4, AT_REST, 2.0, P) == 0.4
    h = level_after(0.4 + 1e-9, AT_REST, 2.0, P)
    assert 0.4 < h < 0.4 + 1e-9 and abs(h - reference(0.4 + 1e-9, AT_REST, 2.0)) < 1e-15


def test_limits_are_none():
    assert level_after(1.9, 0.12, 60.0, P) is None  # overflows (rest above the top, k_v*sqrt(2) = 0.106)
    assert level_after(0.01, 0.0, 60.0, P) is None  # drains empty
    assert level_after(0.01, -0.01, 60.0, P) is None  # a negative net inflow empties it too
    assert level_after(1.0, 0.05, 0.0, P) == 1.0


@pytest.mark.parametrize("flows, h0, d", [([0.1] * 40, 1.8, 0.03), ([0.0] * 40, 0.05, -0.005),
                                          ([0.02, 0.08, 0.0, 0.1, 0.04] * 8, 0.3, 0.001)])
def test_simulator_exact_as_cvodes(flows, h0, d):
    """Over 80 s, filling up to overflow, draining empty, and back and forth: the same levels
    and spilled volume as CVODES (the stretches that meet a limit go to DOP853 with events)."""
    tanks = {m: TankSimulator(P, h0, disturbance=d, integrator=IntegratorSettings(method=m)) for m in (CVODES, EXACT)}
    levels = {m: [t.step(q, 2.0) for q in flows] for m, t in tanks.items()}
    assert np.max(np.abs(np.subtract(levels[CVODES], levels[EXACT]))) < 1e-9
    assert abs(tanks[CVODES].spilled_volume - tanks[EXACT].spilled_volume) < 1e-9
    limits = {0.0, P.h_max} & set(levels[EXACT])
    assert limits == ({P.h_max} if d > 0.005 else {0.0} if d < 0 else set()), limits
    assert tanks[EXACT]._cvodes is None  # no CVODES integrator built for it

"""Core: manual mode (the operator's AUTO/MAN) in the controller's supervisor and in the offline
loop: entering manual holds the applied flow, the operator's flow is reached at the rate limit
and within the valve's bounds, leaving manual is bumpless, and a scenario's scheduled operator
actions apply at their samples. Every number follows from the packages' YAML files."""
import math

import numpy as np
import pytest

from support.limits import DQ_MAX, MPC, Q_MAX, Q_MIN, T_S, TANK, TOL, steady_flow
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.scenario import paper_scenario, scenario_from_mapping
from tank_estimator.filters import load_estimator_tuning
from tank_mpc.operator import OperatorAction, operator_schedule
from tank_mpc.reference import ReferenceProfile
from tank_mpc.supervisor import OK, WARN, ControllerSupervisor
from tank_plant.estimate import StateEstimate

LEVEL = 1.0
TARGET = 0.03  # m^3/s: the operator's flow of the tests


def estimate(flow, level=LEVEL):
    return StateEstimate({"nonlinear": level, "linear": level}, {"nonlinear": 0.0, "linear": 0.0}, flow)


def supervisor(**options):
    sup = ControllerSupervisor(TANK, MPC, "nmpc", **options)
    sup.set_reference(ReferenceProfile.constant(1.6))
    return sup


def run(sup, flow, samples, start=0):
    """``samples`` samples from ``flow``, each applying the flow returned before; the flows."""
    flows = []
    for k in range(start, start + samples):
        decision = sup.step(k * T_S, estimate(flow))
        flows.append(decision.u)
        flow = decision.u
    return flows


def test_auto_to_manual_holds_the_applied_flow_then_moves_at_the_rate_limit():
    sup = supervisor()
    auto = run(sup, steady_flow(LEVEL), 3)
    assert sup.switch("manual") == "switched nmpc -> manual"
    held = run(sup, auto[-1], 2, start=3)
    assert held == [auto[-1], auto[-1]]  # no bump: the operator's flow starts as the applied one
    assert sup.manual_flow == auto[-1]
    sup.set_manual_flow(TARGET)
    flows = run(sup, held[-1], 12, start=5)
    steps = np.diff([held[-1], *flows])
    assert np.all(np.abs(steps) <= DQ_MAX + TOL), steps
    assert flows[-1] == pytest.approx(TARGET, abs=TOL)
    decision = sup.step(17 * T_S, estimate(flows[-1]))
    assert decision.solution.status == "manual" and decision.severity == OK and decision.u == TARGET


def test_manual_to_auto_is_bumpless_from_the_applied_flow():
    sup = supervisor()
    sup.switch("manual")
    sup.set_manual_flow(TARGET)
    flows = run(sup, TARGET, 3)
    assert sup.switch("lmpc") == "switched manual -> lmpc"
    after = run(sup, flows[-1], 5, start=3)
    assert abs(after[0] - TARGET) <= DQ_MAX + TOL  # from the applied flow, at most one rate-limit step
    assert after[0] > TARGET  # the MPC fills towards 1.6 m again
    assert sup.auto_mode == "lmpc"


@pytest.mark.parametrize("flow", [Q_MIN - 1e-3, Q_MAX + 1e-3, math.nan, math.inf, "0.03"])
def test_a_manual_flow_outside_the_valve_is_refused_and_changes_nothing(flow):
    sup = supervisor()
    sup.switch("manual")
    sup.set_manual_flow(TARGET)
    with pytest.raises(ValueError, match="manual_flow"):
        sup.set_manual_flow(flow)
    assert sup.manual_flow == TARGET


def test_manual_without_an_estimate_still_applies_the_operators_flow():
    sup = supervisor()
    sup.switch("manual")
    sup.set_manual_flow(TARGET)
    decision = sup.step(0.0, None)
    assert decision.severity == WARN and decision.solution.status == "manual (estimate stale)"
    assert Q_MIN <= decision.u <= Q_MAX


def test_unknown_mode_refused():
    with pytest.raises(ValueError, match="bogus"):
        supervisor().switch("bogus")
    with pytest.raises(ValueError, match="manual_flow"):
        OperatorAction(1.0, "manual")
    with pytest.raises(ValueError, match="same length"):
        operator_schedule([1.0], ["manual", "nmpc"], [0.03])
    with pytest.raises(ValueError, match="must not decrease"):
        operator_schedule([2.0, 1.0], ["manual", "nmpc"], [0.03, 0.0])


def test_scheduled_actions_apply_at_their_samples_offline():
    values = {
        "scenario.initial_level": 0.4, "scenario.reference_times": [0.0, 50.0], "scenario.reference_levels": [0.4, 1.6],
        "scenario.duration": 140.0, "scenario.disturbance": 0.0, "scenario.disturbance_start": 0.0,
        "scenario.noise_std": 0.0, "scenario.seed": 0, "scenario.operator.times": [60.0, 100.0],
        "scenario.operator.modes": ["manual", "nmpc"], "scenario.operator.manual_flows": [TARGET, 0.0]}
    scenario = scenario_from_mapping(values)
    assert scenario.operator == (OperatorAction(60.0, "manual", TARGET), OperatorAction(100.0, "nmpc", 0.0))
    result = run_closed_loop("nmpc", scenario, TANK, MPC, load_estimator_tuning())
    k_manual, k_auto = round(60.0 / T_S), round(100.0 / T_S)
    assert result.status[k_manual - 1] == "optimal" and result.status[k_manual] == "manual"
    assert result.status[k_auto - 1] == "manual" and result.status[k_auto] == "optimal"
    assert result.inlet_flow[k_auto - 1] == pytest.approx(TARGET, abs=TOL)
    steps = np.abs(np.diff(result.inlet_flow))
    assert np.all(steps <= DQ_MAX + TOL)
    print(f"largest flow step at AUTO->MAN {steps[k_manual - 1]:.6f}, at MAN->AUTO {steps[k_auto - 1]:.6f} m^3/s")
    without = run_closed_loop("nmpc", paper_scenario().with_overrides(duration=140.0), TANK, MPC, load_estimator_tuning())
    assert np.max(np.abs(without.inlet_flow[k_manual:] - result.inlet_flow[k_manual:])) > 0.01

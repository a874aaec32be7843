"""The ROS graph computes what the offline loop computes, also when the solver fails:
with ``nmpc.max_iterations: 1`` in a parameter file given to both ``simulate`` and
``run --clock lockstep``, every sample's flow agrees (the fallback chain and the safe
input are the same ControllerSupervisor in both), and with a scenario's scheduled operator
actions (manual mode, two manual flows, back to automatic)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from support.limits import T_S
from support.processes import NodeProcess, ros_environment
from tank_bringup_scripts.closed_loop import ClosedLoopResult

pytestmark = pytest.mark.ros

DURATION = 120.0  # s: the step up at 50 s, where one SQP iteration is not enough


def _offline_and_ros(tmp_path: Path, common: list[str], simulate_timeout: float,
                     run_timeout: float) -> tuple[ClosedLoopResult, ClosedLoopResult]:
    """``simulate COMMON`` and ``run COMMON --clock lockstep`` (bag in tmp_path/bag) side by
    side, each within its timeout [s] and exiting 0; their closed loops read from the CSVs."""
    env = ros_environment()
    offline_csv, ros_csv = tmp_path / "offline.csv", tmp_path / "ros.csv"
    simulate = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.simulate", *common, "--csv", str(offline_csv)],
                           env, tmp_path / "simulate.log")
    run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", *common, "--clock", "lockstep", "--quiet",
                       "--bag", str(tmp_path / "bag"), "--csv", str(ros_csv), "--domain-id", env["ROS_DOMAIN_ID"]],
                      env, tmp_path / "run.log")
    try:
        assert simulate.wait(simulate_timeout) == 0, simulate.output()[-3000:]
        assert run.wait(run_timeout) == 0, run.output()[-3000:]
    finally:
        simulate.stop()
        run.stop()
    return ClosedLoopResult.read_csv(offline_csv), ClosedLoopResult.read_csv(ros_csv)


@pytest.mark.parametrize("mode", ["nmpc"])
def test_failing_solver_same_flows_offline_and_through_the_graph(tmp_path, mode):
    params_file = tmp_path / "failing.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"nmpc": {"max_iterations": 1}}}}))
    common = ["--mode", mode, "--params-file", str(params_file), "--duration", str(DURATION)]
    offline, ros = _offline_and_ros(tmp_path, common, simulate_timeout=120, run_timeout=180)
    assert len(ros.t) == len(offline.t) == round(DURATION / T_S)
    statuses = [s["status"] for s in _statuses(tmp_path / "bag")]
    assert any(s.startswith("fallback") for s in statuses), "the solver never failed: the test tests nothing"
    difference = np.max(np.abs(ros.inlet_flow - offline.inlet_flow))
    print(f"largest flow difference {difference:.3e} m^3/s; {sum(s != 'optimal' for s in statuses)} fallback samples")
    assert difference <= 1e-9


def _statuses(bag):
    from tank_bringup_scripts.bag_io import statuses

    return [s for s in statuses(bag, "/tank/controller") if "t_s" in s]


@pytest.mark.parametrize("mode, estimator", [("ltv", "ekf"), ("nmpc", "mhe")])
def test_ltv_and_mhe_same_flows_offline_and_through_the_graph(tmp_path, mode, estimator):
    """The laboratory's controller and estimator in the ROS graph in lockstep compute what
    the offline loop computes (the paper scenario's first 120 s, the step up included)."""
    common = ["--mode", mode, "--estimator", estimator, "--duration", str(DURATION)]
    offline, ros = _offline_and_ros(tmp_path, common, simulate_timeout=180, run_timeout=240)
    assert len(ros.t) == len(offline.t) == int(DURATION / T_S)
    difference = np.max(np.abs(ros.inlet_flow - offline.inlet_flow))
    print(f"{mode} with {estimator}: largest flow difference {difference:.3e} m^3/s")
    assert difference <= 1e-9


def test_operator_schedule_same_flows_offline_and_through_the_graph(tmp_path):
    """AUTO -> MAN at 60 s (0.03 m^3/s), another manual flow at 80 s, MAN -> AUTO at 100 s: the
    controller node applies the scheduled actions at the samples the offline loop does."""
    params_file = tmp_path / "operator.yaml"
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"scenario": {"operator": {
        "times": [60.0, 80.0, 100.0], "modes": ["manual", "manual", "nmpc"], "manual_flows": [0.03, 0.08, 0.0]}}}}}))
    common = ["--mode", "nmpc", "--params-file", str(params_file), "--duration", str(DURATION)]
    offline, ros = _offline_and_ros(tmp_path, common, simulate_timeout=120, run_timeout=180)
    assert len(ros.t) == len(offline.t) == round(DURATION / T_S)
    statuses = [s["status"] for s in _statuses(tmp_path / "bag")]
    assert statuses.count("manual") == round(40.0 / T_S), statuses
    assert ros.inlet_flow[round(80.0 / T_S) - 1] == pytest.approx(0.03, abs=1e-12)
    difference = np.max(np.abs(ros.inlet_flow - offline.inlet_flow))
    print(f"operator schedule: largest flow difference {difference:.3e} m^3/s")
    assert difference <= 1e-9

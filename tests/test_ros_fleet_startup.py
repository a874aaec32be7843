"""A fleet child runs each tank from the moment it is built while it builds the others
(tank_plant.ros.runner.run_nodes spins its executor between two nodes' construction, and
fleet.node_factories builds tank by tank). Before, a child built every node first, and at
700 tanks its first plants went up to 80 s without an executor, then swamped it with their
backlog.

On time: the fleet's own rule (``fleet.judge_window``): a flow received within T_s/2 after
its sample's level, as the test's own subscriber receives them; a level that never came is
missed too.
"""
from __future__ import annotations

import sys
import time

import pytest

from support.limits import T_S
from support.processes import SUPPORT, Echo, NodeProcess, stop_all, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

SLOW_NODES = 12  # built after tank 1's nodes, each taking
SLOW_BUILD = 0.5  # wall seconds: 6 s = 3 samples of tank 1 while they are built
STARTUP = 30.0  # wall seconds allowed until tank 1 publishes flows


def test_fleet_builds_tank_by_tank_each_plant_last():
    """Each tank's reference publisher, estimator, controller, then its plant, tank after tank."""
    from tank_bringup_scripts.fleet import ALL_NODES, node_factories, parse_nodes

    built = [(f.keywords["namespace"], f.func.__name__) for f in node_factories([1, 2], parse_nodes(ALL_NODES), "nmpc")]
    kinds = ["ReferencePublisher", "EstimatorNode", "ControllerNode", "PlantNode"]
    assert built == [(f"/tank{k}", kind) for k in (1, 2) for kind in kinds]


def test_a_tank_runs_on_time_while_the_next_nodes_are_built(ros_env, tmp_path):
    """Tank 1's nodes, then 12 nodes taking 0.5 s each to build, in one process: every sample
    of tank 1 from its first level until the last node is built is on time (its flow within
    T_s/2), and there were at least 3 of them."""
    from tank_bringup_scripts.fleet import TankTiming, judge_window

    echo = Echo(["/tank1/level:std_msgs/msg/Float64", "/tank1/inlet_flow:std_msgs/msg/Float64"], ros_env,
                tmp_path / "echo.log")
    processes = [echo]
    try:
        wait_for(echo.ready, 30, "the echo")
        child = NodeProcess([sys.executable, str(SUPPORT / "slow_build.py"), str(SLOW_BUILD), str(SLOW_NODES)],
                            ros_env, tmp_path / "child.log", capture=True)
        processes.append(child)
        wait_for(lambda: "built all" in child.lines or not child.alive(), STARTUP + SLOW_NODES * SLOW_BUILD,
                 "the last node built")
        built = time.monotonic()
        assert child.alive(), child.output()[-3000:]
        wait_for(lambda: time.monotonic() > built + T_S / 2, T_S, "the last sample's flow")
    finally:
        stop_all(processes, timeout=15)
    levels = [m["monotonic"] for m in echo.messages("/tank1/level")]
    flows = [m["monotonic"] for m in echo.messages("/tank1/inlet_flow")]
    assert levels, echo.output()[-2000:]
    result = judge_window(TankTiming(levels, flows), levels[0], built, T_S)
    assert not result.missed, (result.missed, [round(t - levels[0], 3) for t in levels],
                               [round(t - levels[0], 3) for t in flows])
    assert result.samples >= 3, f"only {result.samples} samples of tank 1 while the slow nodes were built"

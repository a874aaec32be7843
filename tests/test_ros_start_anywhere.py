"""Through the ROS graph: a stack started at rest at any level holds it bumplessly.

Ten tanks (five levels, two controllers) run in lockstep in one process, each on its own
clock topic (tests/tanks_in_one_process.py); a probe node in the test process watches
every tank's true level and starts them only once it is subscribed."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from ros_harness import REPO, NodeProcess, RosClient, next_domain_id, ros_environment
from test_core_start_anywhere import BUMP_LIMIT, START_LEVELS, resting_disturbance
from tank_plant.model import load_tank_parameters
from tank_plant.ros.names import DATA_QOS
pytestmark = pytest.mark.ros

MODES = ("nmpc", "lmpc")
SAMPLES = 30
PROBE = "start_anywhere_probe"


def test_start_at_rest_anywhere_is_bumpless_through_the_graph(tmp_path: Path):
    params = load_tank_parameters()
    tanks = {}
    for mode in MODES:
        for i, h in enumerate(START_LEVELS):
            tanks[f"/{mode}{i}"] = (mode, h)
    spec = [{"namespace": ns,
             "plant": {"clock_mode": "lockstep", "initial_level": h, "disturbance": resting_disturbance(h, params),
                       "lockstep.wait_for_subscribers": [PROBE]},
             "controller": {"mode": mode},
             "reference": {"scenario.reference_times": [0.0], "scenario.reference_levels": [h]}}
            for ns, (mode, h) in tanks.items()]
    spec_file = tmp_path / "tanks.json"
    spec_file.write_text(json.dumps(spec))
    env = ros_environment(next_domain_id())
    client = RosClient(env, PROBE)
    levels: dict[str, list[float]] = {ns: [] for ns in tanks}
    for ns in tanks:
        client.node.create_subscription(Float64, f"{ns}/true_level", lambda m, ns=ns: levels[ns].append(m.data),
                                        DATA_QOS)
        # the plants start once the probe subscribes to every topic they publish
        for topic in ("level", "applied_inlet_flow"):
            client.node.create_subscription(Float64, f"{ns}/{topic}", lambda m: None, DATA_QOS)
        client.node.create_subscription(Clock, f"{ns}/clock", lambda m: None, DATA_QOS)
    client.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: None, DATA_QOS)
    process = NodeProcess([sys.executable, str(REPO / "tests" / "tanks_in_one_process.py"), str(spec_file)],
                          env, tmp_path / "tanks.log")
    try:
        client.spin_until(lambda: all(len(v) >= SAMPLES for v in levels.values()) or not process.alive(), 120,
                          f"{SAMPLES} samples of every tank")
        assert process.alive(), process.output()[-3000:]
    finally:
        process.stop()
        client.close()
    for ns, (mode, h) in tanks.items():
        deviation = max(abs(v - h) for v in levels[ns][:SAMPLES])
        print(f"{mode} at {h} m: largest level deviation {deviation:.2e} m")
        assert deviation <= BUMP_LIMIT, (ns, mode, h, deviation)

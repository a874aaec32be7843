"""Through the ROS graph: a stack started at rest at any level holds it bumplessly.

Ten tanks (five levels, two controllers) run in lockstep in one process, each on its own
clock topic (tests/support/tanks.py); a probe node in the test process watches every
tank's true level and starts them only once it is subscribed."""
from __future__ import annotations

from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from support.limits import TANK
from support.probe import Probe
from support.processes import ros_environment, wait_for
from support.stacks import start_tanks
from test_core_start_anywhere import BUMP_LIMIT, START_LEVELS, resting_disturbance
from support.limits import PAPER_MODES as MODES

pytestmark = pytest.mark.ros

SAMPLES = 30
PROBE = "start_anywhere_probe"


def test_start_at_rest_anywhere_is_bumpless_through_the_graph(tmp_path: Path):
    tanks = {}
    for mode in MODES:
        for i, h in enumerate(START_LEVELS):
            tanks[f"/{mode}{i}"] = (mode, h)
    spec = [{"namespace": ns,
             "plant": {"clock_mode": "lockstep", "initial_level": h, "disturbance": resting_disturbance(h, TANK),
                       "lockstep.wait_for_subscribers": [PROBE]},
             "controller": {"mode": mode},
             "reference": {"scenario.reference_times": [0.0], "scenario.reference_levels": [h]}}
            for ns, (mode, h) in tanks.items()]
    env = ros_environment()
    probe = Probe(env, PROBE)
    process = None
    try:
        for ns in tanks:
            # the plants start once the probe subscribes to every topic they publish
            for topic in ("true_level", "level", "applied_inlet_flow"):
                probe.subscribe(f"{ns}/{topic}", Float64)
            probe.subscribe(f"{ns}/clock", Clock)
        probe.subscribe("/diagnostics", DiagnosticArray)
        process = start_tanks(spec, env, tmp_path)
        wait_for(lambda: all(probe.count(f"{ns}/true_level") >= SAMPLES for ns in tanks) or not process.alive(), 120,
                 f"{SAMPLES} samples of every tank")
        assert process.alive(), process.output()[-3000:]
    finally:
        if process is not None:
            process.stop()
        probe.close()
    for ns, (mode, h) in tanks.items():
        deviation = max(abs(m.data - h) for m in probe.messages(f"{ns}/true_level")[:SAMPLES])
        print(f"{mode} at {h} m: largest level deviation {deviation:.2e} m")
        assert deviation <= BUMP_LIMIT, (ns, mode, h, deviation)

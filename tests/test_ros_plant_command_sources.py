"""The plant obeys only its controller (``command_sources: controller``, the default): a
second publisher of ``inlet_flow`` on the same host, a process of its own
(tests/support/commander.py), is matched and heard by the plant but refused: counted on
/diagnostics, logged with a throttled WARN, and it never moves the valve nor holds off the
fail-safe. With ``command_sources: any`` the same publisher drives the plant (the operator's
manual command). A process that calls itself ``controller`` in the plant's namespace is
obeyed: what the check cannot stop (docs/plant_commands.md)."""
from __future__ import annotations

import re
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray

from support.limits import T_S, WARN
from support.processes import SUPPORT, NodeProcess, start_node, stop_all, wait_for
from support.probe import Probe
from support.stacks import LockstepStack
from tank_plant.plant_node import REFUSAL_LOG_PERIOD

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

#: Commands a second the second publishers send.
RATE = 50.0
#: The plant's WARN on a refused command; group 1: its log stamp [s], group 2: the sender.
REFUSED = re.compile(r"\[WARN\] \[([0-9.]+)\] \[tank\.plant\]: refused inlet_flow command from ([^\s:]+)")


def commander(node: str, value: float, env: dict, logdir) -> NodeProcess:
    return NodeProcess([sys.executable, str(SUPPORT / "commander.py"), node, "/tank/inlet_flow", repr(value),
                        str(RATE)], env, logdir / f"commander_{node.strip('/').replace('/', '_')}.log")


def refused(statuses: list[dict]) -> int:
    return int(statuses[-1]["commands_refused"]) if statuses else 0


def test_second_publishers_are_refused_and_the_flow_stays_the_controllers(ros_env, tmp_path):
    """A lockstep stack and two more publishers of /tank/inlet_flow sending 0 m^3/s: a stranger
    in the tank's namespace and the controller of another tank (a fleet's /tank2). While
    each sends 100 commands, for every sample the plant applies from t_k on exactly the
    command the controller published for sample k; it counts the 200 refusals."""
    stack = LockstepStack(ros_env, tmp_path, levels=[0.8])
    intruders: list[NodeProcess] = []
    try:
        for node in ("/tank/intruder", "/tank2/controller"):
            intruders.append(commander(node, 0.0, ros_env, tmp_path))
        since = time.monotonic()
        wait_for(lambda: all(f"sent {2 * round(RATE)}" in p.output() for p in intruders), 60,
                 f"{2 * round(RATE)} commands from each second publisher")
        stack.wait_samples(stack.samples() + 20)
        elapsed = time.monotonic() - since
        flows = {round(float(s["sim_time_s"]) / T_S): float(s["inlet_flow_m3s"]) for s in stack.plant_samples()}
        commands = {round(float(s["t_s"]) / T_S): float(s["inlet_flow_m3s"]) for s in stack.controller_samples()}
        samples = [k for k in commands if k + 1 in flows]
        assert len(samples) > 50, (len(flows), len(commands))
        mismatched = [(k, commands[k], flows[k + 1]) for k in samples if flows[k + 1] != commands[k]]
        assert not mismatched, mismatched[:5]
        wait_for(lambda: refused(stack.plant_samples()) >= 4 * RATE, 30, "the plant to count the foreign commands")
        plant = stack.plant_samples()
        log = stack.processes["plant"].output()
    finally:
        stop_all(intruders)
        stack.close()
    assert all(s["failsafe_active"] == "False" for s in plant)
    # counted and said on /diagnostics, naming each sender
    messages = {s["message"] for s in plant if s["level"] == WARN}
    for sender in ("/tank/intruder", "/tank2/controller"):
        assert any(f"refused inlet_flow command from {sender}: only /tank/controller" in m for m in messages), messages
    # a throttled WARN in the log: at most one per REFUSAL_LOG_PERIOD
    stamps = [float(t) for t, _ in REFUSED.findall(log)]
    assert stamps and all(b - a >= REFUSAL_LOG_PERIOD - 0.01 for a, b in zip(stamps, stamps[1:])), stamps
    assert len(stamps) < refused(plant) / 10, (len(stamps), refused(plant))
    print(f"{refused(plant)} commands refused in {elapsed:.1f} s, {len(stamps)} WARN lines; "
          f"{len(samples)} samples with the controller's flow")


#: (command_sources, the second publisher's node, whether it drives the plant)
CASES = [
    ("controller", "/tank/intruder", False),
    ("controller", "/tank2/controller", False),
    ("any", "/tank/intruder", True),
    ("controller", "/tank/controller", True),  # what the check cannot stop: it names itself controller
]


@pytest.mark.parametrize("sources, node, drives", CASES, ids=[f"{s}-{n}" for s, n, _ in CASES])
def test_second_publisher_without_a_controller(ros_env, tmp_path, stop_at_teardown, sources, node, drives):
    """A real-time plant (T_s 0.2 s, command_timeout 1 s) and no controller; another process
    publishes 0.07 m^3/s. Refused, it neither moves the valve from its initial flow nor holds
    off the fail-safe (0.02 m^3/s) at t = 1 s; accepted, it drives the valve."""
    plant = start_node("plant", ros_env, tmp_path, {"clock_mode": "realtime", "sample_time": 0.2,
                                                     "initial_flow": 0.03, "command_timeout": 1.0,
                                                     "failsafe_flow": 0.02, "command_sources": sources})
    stop_at_teardown.append(plant)
    probe = Probe(ros_env)
    try:
        probe.subscribe("/diagnostics", DiagnosticArray)
        second = commander(node, 0.07, ros_env, tmp_path)
        stop_at_teardown.append(second)
        wait_for(lambda: "commander start" in second.output(), 60, "the second publisher")
        since = time.monotonic()
        wait_for(lambda: len(probe.statuses("/tank/plant", since)) >= 10, 30, "10 plant samples")
        statuses = probe.statuses("/tank/plant")
    finally:
        probe.close()
    stop_all([second, plant])
    later = [s for s in statuses if float(s["sim_time_s"]) > 1.0]
    assert later, statuses
    if drives:
        assert float(later[-1]["inlet_flow_m3s"]) == 0.07 and later[-1]["failsafe_active"] == "False", later[-1]
        assert refused(statuses) == 0
    else:
        assert 0.07 not in {float(s["inlet_flow_m3s"]) for s in statuses}, statuses
        assert all(float(s["inlet_flow_m3s"]) == 0.02 and s["failsafe_active"] == "True" for s in later), later
        assert "fail-safe engaged" in plant.output() and "fail-safe released" not in plant.output()
        assert refused(statuses) > 0 and {sender for _, sender in REFUSED.findall(plant.output())} == {node}

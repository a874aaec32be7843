"""The README's `ros2 topic pub` commands, published exactly as ros2topic does it
(tests/support/topic_pub.py: a separate process, a new node, the command line's QoS, wait for one
matched subscription, publish, stay 0.1 s, exit), take effect on a running stack."""
from __future__ import annotations

import math
import re
import shlex
import sys
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray

from support.limits import T_S, VALVE
from support.probe import Probe
from support.processes import REPO, SUPPORT, NodeProcess, start_node, stop_all, wait_for
from support.stacks import start_stack
from tank_plant.ros.names import DATA_QOS

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

NS = "/tank"
REPEATS = 20


def readme_commands() -> dict[str, list[str]]:
    """The arguments after ``ros2 topic pub`` of each README command, by topic."""
    text = (REPO / "README.md").read_text().replace("\\\n", " ")
    commands = {}
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("ros2 topic pub "):
            args = shlex.split(line, comments=True)[3:]
            topic = next(a for a in args if a.startswith("/"))
            commands[topic] = args
    return commands


def with_values(args: list[str], change) -> list[str]:
    """The command with its VALUES (the last argument, YAML) changed by ``change(dict)``."""
    values = yaml.safe_load(args[-1])
    change(values)
    return args[:-1] + [yaml.safe_dump(values, default_flow_style=True).strip()]


class StatusWatch:
    """The controller's and plant's /diagnostics values, in the test process."""

    def __init__(self, client: Probe) -> None:
        self.controller: list[dict] = []
        self.plant: list[dict] = []
        client.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, DATA_QOS)

    def _on(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values} | {"message": status.message}
            if status.name == f"{NS}/controller":
                self.controller.append(values)
            elif status.name == f"{NS}/plant":
                self.plant.append(values)

    def references(self) -> list[str]:
        return [s["reference_levels_m"] for s in self.controller if "reference_levels_m" in s]


def start_publish(args: list[str], env: dict, log: Path) -> NodeProcess:
    return NodeProcess([sys.executable, str(SUPPORT / "topic_pub.py"), *args], env, log)


def publish(args: list[str], env: dict, log: Path) -> None:
    finish(start_publish(args, env, log))


def finish(process: NodeProcess) -> None:
    try:
        assert process.wait(30) == 0, process.output()
    finally:
        process.stop()


def test_readme_names_a_publish_command_for_every_commanded_topic():
    commands = readme_commands()
    assert set(commands) == {f"{NS}/setpoint", f"{NS}/reference_trajectory", f"{NS}/inlet_flow"}
    for topic in ("setpoint", "reference_trajectory"):
        args = commands[f"{NS}/{topic}"]
        assert "--once" in args
        # the publisher stays long enough for a late match on the controller's side
        assert "--keep-alive" in args and float(args[args.index("--keep-alive") + 1]) >= 1.0, args


def test_readme_reference_commands_take_effect_every_time(ros_env, tmp_path, stop_at_teardown):
    commands = readme_commands()
    stop_at_teardown += start_stack(ros_env, tmp_path, NS, clock_mode="realtime")
    client = Probe(ros_env, "readme_probe")
    try:
        watch = StatusWatch(client)
        wait_for(lambda: any("t_s" in s for s in watch.controller), 60, "the stack's first sample")
        # Each command once its predecessor has taken effect; that one may still be in its
        # --keep-alive (the README's 1 s) and ends in the meantime.
        previous = None
        for i in range(REPEATS):
            level = round(0.5 + 0.05 * i, 2)
            args = with_values(commands[f"{NS}/setpoint"], lambda v: v.update(data=level))
            process = start_publish(args, ros_env, tmp_path / f"pub_setpoint_{i}.log")
            stop_at_teardown.append(process)
            wait_for(lambda: str([level]) in watch.references(), 10, f"setpoint #{i} = {level} taking effect")
            if previous is not None:
                finish(previous)
            previous = process
        finish(previous)
        wait_for(lambda: float(watch.controller[-1].get("reference_m", "nan")) == level, 10,
                 f"a sample solved for the last setpoint {level}")
        points = yaml.safe_load(commands[f"{NS}/reference_trajectory"][-1])["points"]
        publish(commands[f"{NS}/reference_trajectory"], ros_env, tmp_path / "pub_trajectory.log")
        expected = str([float(p["positions"][0]) for p in points])
        wait_for(lambda: expected in watch.references(), 10, "the README's trajectory taking effect")
    finally:
        client.close()
    # each message once: the controller reports each of the test's references exactly once
    # (the scenario's own trajectory, received as the stack started, at most once: the
    # probe may have subscribed after it)
    references = watch.references()
    ours = [str([round(0.5 + 0.05 * i, 2)]) for i in range(REPEATS)] + [expected]
    assert sorted(r for r in references if r in ours) == sorted(ours), references
    assert len(references) - len(ours) <= 1, references


def test_readme_inlet_flow_command_drives_the_plant(ros_env, tmp_path, stop_at_teardown):
    """The plant started to take commands by hand (``command_sources: any``), the controller
    absent: the README's command drives the valve and holds off the fail-safe."""
    args = readme_commands()[f"{NS}/inlet_flow"]
    flow = yaml.safe_load(args[-1])["data"]
    plant = start_node("plant", ros_env, tmp_path, {"clock_mode": "realtime", "initial_flow": 0.0,
                                                    "command_sources": "any"}, namespace=NS)
    stop_at_teardown.append(plant)
    client = Probe(ros_env, "readme_probe")
    try:
        watch = StatusWatch(client)
        wait_for(lambda: bool(watch.plant), 30, "the plant's first sample")
        publisher = NodeProcess([sys.executable, str(SUPPORT / "topic_pub.py"), *args], ros_env,
                                tmp_path / "pub_inlet_flow.log")
        stop_at_teardown.append(publisher)
        wait_for(lambda: any(float(s["inlet_flow_m3s"]) == flow for s in watch.plant), 15,
                 f"the plant applying {flow} m^3/s")
        start = len(watch.plant)
        held = math.ceil(VALVE.command_timeout / T_S) + 1  # samples: longer than command_timeout
        wait_for(lambda: len(watch.plant) >= start + held, 15, f"{held} more plant samples")
        assert all(float(s["inlet_flow_m3s"]) == flow and s["failsafe_active"] == "False" for s in watch.plant[start:])
    finally:
        client.close()
    stop_all([publisher, plant])
    assert re.search(r"waiting for the first command on /tank/inlet_flow", plant.output())

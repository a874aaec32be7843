"""One tank's nodes as separate processes (:func:`start_stack`, :class:`LockstepStack`: a test
can kill or restart one), or composed in one process (:func:`start_composed`,
:func:`start_tanks`: one start-up instead of four, where a test needs no separate processes)."""
from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from support.probe import Probe
from support.processes import SUPPORT, NodeProcess, start_node, stop_all, wait_for
from tank_bringup_scripts.run import LOCKSTEP_PATIENCE

#: The nodes of one tank, in the order they are started (the plant last).
STACK_NODES = ("reference_publisher", "estimator", "controller", "plant")


def start_stack(env: dict[str, str], logdir: Path, namespace: str = "/tank", clock_mode: str = "accelerated",
                rate: float = 10.0, clock_step: float = 0.1, plant: dict | None = None, reference: dict | None = None,
                controller: dict | None = None, before_plant: Callable[[list[NodeProcess]], None] | None = None,
                ) -> list[NodeProcess]:
    """One tank's four nodes as separate processes; sim time unless the plant runs in real
    time. The plant starts last, once ``before_plant(processes)`` has returned: a real-time
    plant runs from its start on and would otherwise go without commands (fail-safe flow)
    until a slow-starting controller is up."""
    plant_params = {"clock_mode": clock_mode, **(plant or {})}
    if clock_mode == "accelerated":
        plant_params = {"real_time_factor": rate, "clock_step": clock_step, **plant_params}
    params = {"plant": plant_params, "reference_publisher": reference or {}, "controller": controller or {}}
    processes: list[NodeProcess] = []
    try:
        for name in STACK_NODES:
            if name == "plant" and before_plant is not None:
                before_plant(processes)
            sim_time = clock_mode != "realtime" and name != "plant"
            processes.append(start_node(name, env, logdir, {"use_sim_time": sim_time, **params[name]}
                                        if name in params else {"use_sim_time": sim_time}, namespace=namespace))
    except BaseException:
        stop_all(processes)
        raise
    return processes


def start_composed(env: dict[str, str], logdir: Path, namespace: str = "/tank", clock_mode: str = "accelerated",
                   rate: float = 10.0, clock_step: float = 0.1, plant: dict | None = None,
                   reference: dict | None = None, controller: dict | None = None,
                   common: dict | None = None) -> NodeProcess:
    """One tank's four nodes composed in one process and one executor, as
    ``python -m tank_bringup_scripts.composed --ros-args -r __ns:=NS --params-file FILE`` runs
    them (the same node classes as the separate executables), with the parameters of
    :func:`start_stack` in FILE, and ``common`` for every node (e.g. ``sample_time``). A
    lockstep or accelerated plant starts once the controller and the estimator are connected
    (``lockstep.autostart``)."""
    plant_params = {"clock_mode": clock_mode, **(plant or {})}
    if clock_mode == "accelerated":
        plant_params = {"real_time_factor": rate, "clock_step": clock_step, **plant_params}
    nodes = {"/**": {"use_sim_time": clock_mode != "realtime", **(common or {})},
             "/**/plant": {"use_sim_time": False, **plant_params},
             "/**/controller": controller or {}, "/**/reference_publisher": reference or {}}
    name = f"{namespace.strip('/').replace('/', '_')}_composed"
    params_file = logdir / f"{name}.yaml"
    params_file.write_text(yaml.safe_dump({node: {"ros__parameters": values} for node, values in nodes.items() if values}))
    return NodeProcess.module("tank_bringup_scripts.composed", ["-r", f"__ns:={namespace}", "--params-file",
                                                                str(params_file)], env, logdir / f"{name}.log")


def start_tanks(spec: list[dict[str, Any]], env: dict[str, str], logdir: Path, name: str = "tanks") -> NodeProcess:
    """Several tanks' nodes composed in one process (``tests/support/tanks.py``): ``spec`` a
    list of ``{"namespace": ..., "plant": {...}, "controller": {...}, "reference": {...},
    "estimator": {...}}`` parameter overrides; each tank on its own clock topic."""
    spec_file = logdir / f"{name}.json"
    spec_file.write_text(json.dumps(spec))
    return NodeProcess([sys.executable, str(SUPPORT / "tanks.py"), str(spec_file)], env,
                       logdir / f"{name}.log")


class LockstepStack:
    """Plant (lockstep), estimator, controller and reference publisher as separate processes
    (no run script, so a test can kill and restart single nodes), and a probe listening
    to the plant's and the controller's topics from the plant's first sample on."""

    TOPICS = (("/tank/true_level", Float64), ("/tank/inlet_flow", Float64), ("/tank/applied_inlet_flow", Float64),
              ("/diagnostics", DiagnosticArray))

    def __init__(self, env: dict[str, str], logdir: Path, levels: list[float], times: list[float] | None = None,
                 plant: dict[str, Any] | None = None, controller: dict[str, Any] | None = None,
                 enclaves: bool = False) -> None:
        self.env, self.logdir = env, logdir
        sim = {"use_sim_time": True}
        self.processes: dict[str, NodeProcess] = {}

        def extra(name):
            return ["--enclave", f"/tank/{name}"] if enclaves else []

        try:
            self.processes["reference_publisher"] = start_node(
                "reference_publisher", env, logdir,
                {"scenario.reference_times": times or [float(i) for i in range(len(levels))],
                 "scenario.reference_levels": [float(v) for v in levels]}, extra=extra("reference_publisher"))
            # As in `run --clock lockstep`: no wall-clock wait of the estimator or the plant runs out
            # on a loaded machine (a test that wants a short one sets it); the controller keeps its
            # estimate_wait, with which it goes on when the estimator is gone.
            self.processes["estimator"] = start_node("estimator", env, logdir, {**sim, "input_wait": LOCKSTEP_PATIENCE},
                                                     extra=extra("estimator"))
            self.processes["controller"] = start_node("controller", env, logdir, {**sim, **(controller or {})},
                                                      extra=extra("controller"))
            self.probe = Probe(env)
            for topic, msg_type in self.TOPICS:
                self.probe.subscribe(topic, msg_type)
            self.probe.subscribe("/tank/level", Float64)
            self.probe.subscribe("/clock", Clock)
            wait_for(lambda: any(s.get("reference_source", "none") != "none"
                                 for s in self.probe.statuses("/tank/controller")), 60, "the controller's reference")
            # the plant starts once the probe subscribes to every topic it publishes: the probe sees every sample
            self.processes["plant"] = start_node(
                "plant", env, logdir, {"clock_mode": "lockstep", "lockstep.wait_for_subscribers": [self.probe.node.get_name()],
                                       "lockstep.step_timeout": LOCKSTEP_PATIENCE, **(plant or {})}, extra=extra("plant"))
            wait_for(lambda: self.samples() > 0, 60, "the plant to start")
        except BaseException:
            self.close()
            raise

    def samples(self) -> int:
        return self.probe.count("/tank/true_level")

    def levels(self) -> list[float]:
        return [m.data for m in self.probe.messages("/tank/true_level")]

    def flows(self) -> list[float]:
        return [m.data for m in self.probe.messages("/tank/inlet_flow")]

    def applied_flows(self) -> list[float]:
        return [m.data for m in self.probe.messages("/tank/applied_inlet_flow")]

    def controller_samples(self, since: float = 0.0) -> list[dict[str, Any]]:
        return [s for s in self.probe.statuses("/tank/controller", since) if "t_s" in s]

    def plant_samples(self, since: float = 0.0) -> list[dict[str, Any]]:
        return [s for s in self.probe.statuses("/tank/plant", since) if "sim_time_s" in s]

    def wait_samples(self, n: int, timeout: float = 120.0) -> None:
        wait_for(lambda: self.samples() >= n, timeout, f"{n} plant samples (at {self.samples()})")

    def restart(self, name: str, params: dict[str, Any] | None = None) -> NodeProcess:
        old = self.processes[name]
        self.processes[name] = start_node(name, self.env, self.logdir, params, log_name=f"tank_{name}_{old.pid}")
        return self.processes[name]

    def close(self) -> None:
        try:
            if hasattr(self, "probe"):
                self.probe.close()
        finally:
            stop_all(self.processes.values())

"""What the ROS benchmarks share: their ROS domains and node modules, the environment of a
measurement's nodes, starting and stopping them, the observer that records each level's and
flow's publication and arrival, a distribution's figures and a target's outcome in the format
of :mod:`bench.report`.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

#: The benchmarks' ROS domains start here (the tests take 1..100 with lock files; the
#: benchmark runs under the same lock as the heavy tests, so the two never overlap).
DOMAIN_BASE = 60
NODE_MODULES = {
    "plant": "tank_plant.plant_node",
    "estimator": "tank_estimator.estimator_node",
    "controller": "tank_mpc.controller_node",
    "reference_publisher": "tank_bringup_scripts.reference_publisher",
}
LATENCY_SAMPLE_TIME = 0.1  # s: a fast loop, to get many samples in little time
#: Tanks of the benchmark's fleet (issue 11: their total RSS; the live view of a fleet).
FLEET_RSS_TANKS = 100


def ros_env(domain: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTDDS_BUILTIN_TRANSPORTS="UDPv4", PYTHONUNBUFFERED="1")
    return env


def start_node(module: str, ros_args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args", *ros_args], env=env,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def stop_nodes(processes: list[subprocess.Popen]) -> None:
    for p in processes:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in processes:
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def distribution(values, unit_scale: float = 1.0) -> dict:
    v = np.asarray(values, dtype=float) * unit_scale
    if v.size == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    return {"n": int(v.size), "median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


class Observer:
    """An rclpy node in this process recording, per namespace and topic (level, inlet_flow),
    each message's publication time (its DDS source timestamp, when the publishing node sent
    it) and its arrival at this node's callback [s, system clock]."""

    def __init__(self, domain: int, namespaces: list[str]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import Float64

        from tank_plant.ros.delivery import WithMessageInfo
        from tank_plant.ros.names import DATA_QOS

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("bench_observer", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.published: dict[str, dict[str, list[float]]] = {ns: {"level": [], "inlet_flow": []} for ns in namespaces}
        self.arrivals: dict[str, dict[str, list[float]]] = {ns: {"level": [], "inlet_flow": []} for ns in namespaces}

        def record(ns: str, topic: str):
            def callback(_msg, message_info) -> None:
                self.arrivals[ns][topic].append(time.time())
                self.published[ns][topic].append(message_info["source_timestamp"] / 1e9)
            return WithMessageInfo(callback)

        for ns in namespaces:
            for topic in ("level", "inlet_flow"):
                self.node.create_subscription(Float64, f"{ns}/{topic}", record(ns, topic), DATA_QOS)

    def clear(self) -> None:
        for records in (self.published, self.arrivals):
            for topics in records.values():
                for times in topics.values():
                    times.clear()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def params_file(directory: Path, sample_time: float) -> Path:
    path = directory / "bench.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"sample_time": sample_time}}}))
    return path


def outcome(name: str, description: str, value: float | None, op: str, target: float, unit: str, source: str,
             primary: bool = True) -> dict:
    passed = value is not None and (value <= target if op == "<=" else value >= target if op == ">=" else value == target)
    return {"name": name, "description": description, "value": value, "op": op, "target": target, "unit": unit,
            "pass": bool(passed), "primary": primary, "source": f"ros.{source}"}

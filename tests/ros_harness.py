"""Helpers for tests that start real node processes on real DDS.

Every test gets its own ROS domain (``ros_env`` fixture in conftest.py) with
localhost-only discovery over UDP (no Fast DDS shared-memory files left in
/dev/shm by nodes killed with SIGKILL). Processes are started with the venv's
Python (the ROS wheels' bootstrap is inherited) and always stopped: SIGINT,
then SIGKILL after a timeout.
"""
from __future__ import annotations

import fcntl
import itertools
import tempfile
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: The four ament_python packages of the repository, in their dependency order.
PACKAGES = ("tank_plant", "tank_estimator", "tank_mpc", "tank_bringup_scripts")
_domains = itertools.count((os.getpid() * 7) % 90)
_held: dict[int, object] = {}  # domain id -> the open lock file that reserves it for this process


def next_domain_id() -> int:
    """A ROS domain for one test: 1..100, different for consecutive tests of a run and
    never one that another test session on this machine holds (a lock file per domain,
    kept for the life of this process)."""
    for _ in range(400):
        domain = 1 + next(_domains) % 100
        if domain in _held:
            return domain
        handle = open(Path(tempfile.gettempdir()) / f"tank_mpc_ros_domain_{domain}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _held[domain] = handle
        return domain
    raise RuntimeError("no free ROS domain: other test sessions hold them all")


def ros_environment(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update({
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
        "PYTHONUNBUFFERED": "1",
    })
    return env


class NodeProcess:
    """A child process (a node, the run script, an echo). Output goes to ``log``;
    with ``capture=True`` stdout lines are also kept in ``lines``."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path, capture: bool = False) -> None:
        self.argv, self.log = argv, log
        self.lines: list[str] = []
        self._log = open(log, "w")
        self.process = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE if capture else self._log,
                                        stderr=self._log, text=True, start_new_session=True)
        if capture:
            threading.Thread(target=self._pump, daemon=True).start()

    @classmethod
    def module(cls, module: str, ros_args: list[str], env: dict[str, str], log: Path, **kw) -> "NodeProcess":
        return cls([sys.executable, "-m", module, "--ros-args", *ros_args], env, log, **kw)

    def _pump(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            self._log.write(line)
            self._log.flush()

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def signal(self, signum: int) -> None:
        if self.alive():
            os.kill(self.process.pid, signum)

    def kill9(self) -> None:
        self.signal(signal.SIGKILL)
        self.process.wait()

    def wait(self, timeout: float) -> int:
        return self.process.wait(timeout)

    def stop(self, timeout: float = 5.0) -> int:
        """SIGINT, then SIGKILL after ``timeout``; returns the exit code."""
        if self.alive():
            self.signal(signal.SIGINT)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill9()
        self._log.close()
        return self.process.returncode

    def output(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""


def wait_for(condition: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    """Wait until ``condition()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


class Echo(NodeProcess):
    """``tests/topic_echo.py`` in its own process: like ``ros2 topic echo``, one JSON line
    per message (topic, type, receive wall time, node-clock time, data)."""

    def __init__(self, topics: list[str], env: dict[str, str], log: Path, use_sim_time: bool = False) -> None:
        argv = [sys.executable, str(REPO / "tests" / "topic_echo.py"), *topics]
        if use_sim_time:
            argv.append("--use-sim-time")
        super().__init__(argv, env, log, capture=True)

    def messages(self, topic: str | None = None) -> list[dict]:
        out = []
        for line in list(self.lines):
            if line.startswith("{"):
                record = json.loads(line)
                if topic is None or record["topic"] == topic:
                    out.append(record)
        return out

    def ready(self) -> bool:
        return "echo ready" in self.lines

    def matched(self, topic: str) -> bool:
        return f"matched {topic}" in self.lines


# -- used by tests/test_ros_*.py ---------------------------------------------------------------

#: Discovery variables of a test's domain (``ros_environment``), for rclpy in the test process.
DOMAIN_VARIABLES = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTDDS_BUILTIN_TRANSPORTS")


def start_node(name: str, module: str, env: dict[str, str], logdir: Path, namespace: str = "/tank",
               sim_time: bool = False, params: dict | None = None, extra: list[str] | None = None) -> NodeProcess:
    """``python -m module --ros-args -r __ns:=NS -p use_sim_time:=.. -p k:=v ..`` logging to logdir/name.log."""
    ros_args = ["-r", f"__ns:={namespace}", "-p", f"use_sim_time:={'true' if sim_time else 'false'}"]
    for key, value in (params or {}).items():
        ros_args += ["-p", f"{key}:={json.dumps(value) if not isinstance(value, str) else value}"]
    return NodeProcess.module(module, ros_args + list(extra or []), env, logdir / f"{name}.log")


class RosClient:
    """rclpy in the test process: its own context and node on ``env``'s domain (not the
    default context, no signal handlers). ``close()`` shuts it down and restores os.environ."""

    def __init__(self, env: dict[str, str], name: str = "test_client") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self._saved = {k: os.environ.get(k) for k in DOMAIN_VARIABLES}
        os.environ.update({k: env[k] for k in DOMAIN_VARIABLES})  # read by rcl / Fast DDS at init
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(env["ROS_DOMAIN_ID"]),
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def call(self, client, request, timeout: float = 10.0):
        """A service call, waiting for the service and the response."""
        self.spin_until(client.service_is_ready, timeout, f"service {client.srv_name}")
        future = client.call_async(request)
        self.spin_until(future.done, timeout, f"the response of {client.srv_name}")
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def stop_all(processes: list[NodeProcess]) -> None:
    """Stop every process (SIGINT, then SIGKILL), the last started first."""
    for p in reversed(processes):
        p.stop()


#: The nodes of one tank, in the order they are started (the plant last).
STACK_NODES = {
    "reference_publisher": "tank_bringup_scripts.reference_publisher",
    "estimator": "tank_estimator.estimator_node",
    "controller": "tank_mpc.controller_node",
    "plant": "tank_plant.plant_node",
}


def start_stack(env: dict[str, str], logdir: Path, namespace: str = "/tank", clock_mode: str = "accelerated",
                rate: float = 10.0, clock_step: float = 0.1, plant: dict | None = None, reference: dict | None = None,
                controller: dict | None = None, before_plant: Callable[[list[NodeProcess]], None] | None = None,
                ) -> list[NodeProcess]:
    """One tank's four nodes as separate processes; sim time unless the plant runs in real
    time. The plant starts last, once ``before_plant(processes)`` has returned: an
    accelerated or real-time plant runs from its start on and would otherwise go without
    commands (fail-safe flow) until a slow-starting controller is up."""
    plant_params = {"clock_mode": clock_mode, **(plant or {})}
    if clock_mode == "accelerated":
        plant_params = {"real_time_factor": rate, "clock_step": clock_step, **plant_params}
    params = {"plant": plant_params, "reference_publisher": reference or {}, "controller": controller or {}}
    processes: list[NodeProcess] = []
    try:
        for name, module in STACK_NODES.items():
            if name == "plant" and before_plant is not None:
                before_plant(processes)
            processes.append(start_node(f"{namespace.strip('/')}_{name}", module, env, logdir, namespace,
                                        sim_time=clock_mode != "realtime" and name != "plant",
                                        params=params.get(name, {})))
    except BaseException:
        stop_all(processes)
        raise
    return processes

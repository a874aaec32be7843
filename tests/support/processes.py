"""Child processes of tests on real DDS, started with the run script's own launcher.

Every test gets its own ROS domain (:func:`next_domain_id`, the ``ros_env`` fixture) on this
host only, as ``run`` gives its nodes (UDP on 127.0.0.1 and shared memory), and
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``. That variable takes effect where a test widens it to the
network (:func:`network_environment`; the simulated hosts that share /dev/shm: only UDP makes
them separate hosts). A child is started by :class:`tank_bringup_scripts.run.Stack`,
as the run script starts its nodes: the venv's Python, its own session, its output in a
log file, SIGINT when the test process dies; and it is always stopped: SIGINT, then
SIGKILL after a timeout.
"""
from __future__ import annotations

import fcntl
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from tank_bringup_scripts.discovery import PROFILE_VARIABLE, RANGE_VARIABLE, discovery_environment
from tank_bringup_scripts.run import Stack
from tank_bringup_scripts.shm import clear_stale_shared_memory

REPO = Path(__file__).resolve().parents[2]
#: The runnable stand-ins of this package (echo.py, topic_pub.py, burst.py, tanks.py).
SUPPORT = Path(__file__).resolve().parent
#: The four ament_python packages of the repository, in their dependency order.
PACKAGES = ("tank_plant", "tank_estimator", "tank_mpc", "tank_bringup_scripts")
#: The module of each node (and the recorder), by node name.
NODE_MODULES = {
    "reference_publisher": "tank_bringup_scripts.reference_publisher",
    "estimator": "tank_estimator.estimator_node",
    "controller": "tank_mpc.controller_node",
    "plant": "tank_plant.plant_node",
    "recorder": "tank_bringup_scripts.recorder",
}
#: Discovery variables of a test's domain (:func:`ros_environment`), for rclpy in the test process.
DOMAIN_VARIABLES = ("ROS_DOMAIN_ID", RANGE_VARIABLE, "FASTDDS_BUILTIN_TRANSPORTS", PROFILE_VARIABLE)

_domains = itertools.count((os.getpid() * 7) % 90)
_held: dict[int, object] = {}  # domain id -> the open lock file that reserves it for this process


def next_domain_id() -> int:
    """A ROS domain for one test: 1..100, different for consecutive tests of a run and
    never one that another test session on this machine holds (a lock file per domain,
    kept for the life of this process); cleared of the shared-memory files its earlier
    nodes left (:func:`tank_bringup_scripts.shm.clear_stale_shared_memory`)."""
    for _ in range(400):
        domain = 1 + next(_domains) % 100
        if domain not in _held:
            handle = open(Path(tempfile.gettempdir()) / f"tank_mpc_ros_domain_{domain}.lock", "w")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                handle.close()
                continue
            _held[domain] = handle
        clear_stale_shared_memory(domain)
        return domain
    raise RuntimeError("no free ROS domain: other test sessions hold them all")


def ros_environment(domain_id: int | None = None) -> dict[str, str]:
    """The environment of a test's child processes: its own domain, on this host only as ``run``
    gives its nodes (tank_bringup_scripts.discovery), UDPv4 where a test widens it to the network."""
    env = dict(os.environ)
    env.update({
        "ROS_DOMAIN_ID": str(next_domain_id() if domain_id is None else domain_id),
        "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
        "PYTHONUNBUFFERED": "1",
        **discovery_environment(network=False),
    })
    return env


def network_environment(env: dict[str, str], peers: Iterable[str] = ()) -> dict[str, str]:
    """``env`` opened to the network as ``--network-discovery`` opens the stack (the range SUBNET,
    the network profile), with ``peers`` as ROS_STATIC_PEERS. Only for child processes: Fast DDS
    reads the profile once per process, at its first participant."""
    return dict(env, ROS_STATIC_PEERS=";".join(peers), **discovery_environment(network=True))


def wait_for(condition: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    """Wait until ``condition()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


class NodeProcess:
    """A child process (a node, the run script, an echo) started by the run script's
    :class:`Stack`. Output goes to ``log``; with ``capture=True`` stdout lines are also
    kept in ``lines``."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path, capture: bool = False) -> None:
        self.argv, self.log = argv, log
        self.child = Stack(log.parent, env).spawn(log.stem, argv, watch_stdout=capture)
        self.process: subprocess.Popen = self.child.process

    @classmethod
    def module(cls, module: str, ros_args: list[str], env: dict[str, str], log: Path, **kw) -> "NodeProcess":
        return cls([sys.executable, "-m", module, "--ros-args", *ros_args], env, log, **kw)

    @property
    def lines(self) -> list[str]:
        return self.child.lines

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
        stop_all([self], timeout)
        return self.process.returncode

    def output(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""


class Echo(NodeProcess):
    """``tests/support/echo.py`` in its own process: like ``ros2 topic echo``, one JSON line
    per message (topic, type, receive wall time, node-clock time, data)."""

    def __init__(self, topics: list[str], env: dict[str, str], log: Path, use_sim_time: bool = False,
                 prefix: list[str] = ()) -> None:
        argv = [*prefix, sys.executable, str(SUPPORT / "echo.py"), *topics]
        if use_sim_time:
            argv.append("--use-sim-time")
        super().__init__(argv, env, log, capture=True)
        self._records: list[dict] = []
        self._parsed = 0  # lines parsed into _records so far

    def messages(self, topic: str | None = None) -> list[dict]:
        lines = self.lines
        for line in lines[self._parsed:len(lines)]:
            if line.startswith("{"):
                self._records.append(json.loads(line))
            self._parsed += 1
        return [r for r in self._records if topic is None or r["topic"] == topic]

    def ready(self) -> bool:
        return "echo ready" in self.lines

    def matched(self, topic: str) -> bool:
        return f"matched {topic}" in self.lines


def stop_all(processes: Iterable[NodeProcess], timeout: float = 5.0) -> None:
    """Stop every process as the run script stops its nodes: SIGINT to all at once, SIGKILL
    to any still running after ``timeout`` seconds."""
    Stack.stop([p.child for p in processes], time.monotonic() + timeout)


def ros_value(value: Any) -> str:
    """A parameter value as ``-p name:=VALUE`` takes it (YAML)."""
    if isinstance(value, str):
        return value
    return json.dumps(value)


def start_node(name: str, env: dict[str, str], logdir: Path, params: dict[str, Any] | None = None,
               namespace: str = "/tank", extra: Iterable[str] = (), capture: bool = False,
               log_name: str | None = None) -> NodeProcess:
    """Node ``name`` (a key of :data:`NODE_MODULES`) as ``python -m MODULE --ros-args -r
    __ns:=NAMESPACE -p k:=v ... EXTRA``, logging to ``logdir/LOG_NAME.log`` (default: the
    namespace and the node's name)."""
    args = ["-r", f"__ns:={namespace}"]
    for key, value in (params or {}).items():
        args += ["-p", f"{key}:={ros_value(value)}"]
    log = logdir / f"{log_name or namespace.strip('/').replace('/', '_') + '_' + name}.log"
    return NodeProcess.module(NODE_MODULES[name], [*args, *extra], env, log, capture=capture)

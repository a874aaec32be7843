"""Helpers for tests that start real node processes on real DDS.

Every test gets its own ROS domain (``ros_env`` fixture in conftest.py) with
localhost-only discovery over UDP (no Fast DDS shared-memory files left in
/dev/shm by nodes killed with SIGKILL). Processes are started with the venv's
Python (the ROS wheels' bootstrap is inherited) and always stopped: SIGINT,
then SIGKILL after a timeout.
"""
from __future__ import annotations

import itertools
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
_domains = itertools.count((os.getpid() * 7) % 90)


def next_domain_id() -> int:
    """A ROS domain for one test: 1..100, different for consecutive tests of a run."""
    return 1 + next(_domains) % 100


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

"""The run script (``python -m tank_bringup_scripts.run``) in lockstep, as the tests that read
its bag and CSV share it: :class:`LockstepRun`, started and finished separately so that
runs in different ROS domains can overlap. :func:`run_to_end`: a command (``run``,
``compare``) in its own process from start to exit."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.expand_topic_name import expand_topic_name

from support.processes import Echo, NodeProcess, ros_environment, wait_for
from tank_plant.ros.names import STACK_TOPICS

NS = "/tank"
#: Characters of a failed command's log shown in the failure.
LOG_TAIL = 4000
#: Every topic of the stack with its type, as the bag and the echo have them.
TYPES = {expand_topic_name(name, "probe", NS): type_name for name, type_name, _ in STACK_TOPICS}


class LockstepRun:
    """``run --mode MODE --scenario paper --clock lockstep --bag DIR --csv FILE`` in its own
    ROS domain; with ``echo``, an Echo process subscribed to every topic of the stack, which
    the plant waits for (``--wait-for-subscriber topic_echo``), so it sees every sample."""

    def __init__(self, mode: str, workdir: Path, duration: float, echo: bool) -> None:
        self.mode, self.workdir, self.duration = mode, workdir, duration
        self.env = ros_environment()
        workdir.mkdir(parents=True)
        self.bag, self.csv = workdir / "bag", workdir / "run.csv"
        self.echo: Echo | None = None
        if echo:
            self.echo = Echo([f"{topic}:{type_name}" for topic, type_name in TYPES.items()], self.env,
                             workdir / "echo.log")
            try:
                wait_for(self.echo.ready, 30, "the echo process")
            except AssertionError:
                self.echo.stop()
                raise
        argv = [sys.executable, "-m", "tank_bringup_scripts.run", "--mode", mode, "--scenario", "paper",
                "--clock", "lockstep", "--duration", str(duration), "--bag", str(self.bag), "--csv", str(self.csv),
                "--domain-id", self.env["ROS_DOMAIN_ID"], "--namespace", NS, "--quiet"]
        if echo:
            argv += ["--wait-for-subscriber", "topic_echo"]
        self.wall_start = time.time_ns()
        self.start = time.monotonic()
        self.run = NodeProcess(argv, self.env, workdir / "run.log")

    def finish(self, samples: int, timeout: float = 180.0) -> dict:
        """Wait for the run's end; its bag, CSV, wall time, wall clock bounds [ns], the echo's
        message count per topic (None without an echo) and the run script's output."""
        try:
            code = self.run.wait(timeout)
        finally:
            self.run.stop()
            if self.echo is not None:
                # the recorder has every message once the run is over; give the echo a moment too
                try:
                    wait_for(lambda: len(self.echo.messages(f"{NS}/true_level")) >= samples or not self.echo.alive(),
                             5, "the echo to see every sample")
                except AssertionError:
                    pass  # test_bag_counts_equal_what_an_echo_saw reports the difference
                self.echo.stop()
        wall = time.monotonic() - self.start
        wall_end = time.time_ns()
        print(f"lockstep {self.mode}: {wall:.1f} s wall (run script, incl. start-up and CSV)")
        assert code == 0, f"run script failed ({code}):\n{self.run.output()[-4000:]}"
        assert "run finished" in self.run.output()
        counts = None
        if self.echo is not None:
            counts = {}
            for record in self.echo.messages():
                counts[record["topic"]] = counts.get(record["topic"], 0) + 1
        return {"bag": self.bag, "csv": self.csv, "wall": wall, "wall_start": self.wall_start, "wall_end": wall_end,
                "echo_counts": counts, "log": self.run.output()}

    def abort(self) -> None:
        self.run.stop()
        if self.echo is not None:
            self.echo.stop()


def run_to_end(argv: list[str], env: dict[str, str], log: Path, timeout: float) -> NodeProcess:
    """``argv`` in its own process (output in ``log``) until it exits, within ``timeout``
    seconds; stopped in any case (SIGINT, then SIGKILL); fails with the tail of its log
    unless it exits 0."""
    process = NodeProcess(argv, env, log)
    try:
        code = process.wait(timeout)
    finally:
        process.stop()
    assert code == 0, process.output()[-LOG_TAIL:]
    return process

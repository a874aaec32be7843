"""The run script's own node: watches the stack, starts the lockstep plant, shows progress."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger

from rclpy.expand_topic_name import expand_topic_name
from tank_plant.ros.names import DATA_QOS, Topics
PROGRESS_PERIOD = 1.0


@dataclass(frozen=True)
class ProgressLine:
    """One sample: sim time t_k [s], true level [m], inlet flow chosen for it [m^3/s]."""

    t: float
    level: float
    flow: float

    def format(self, duration: float) -> str:
        return (f"  t = {self.t:7.1f} / {duration:.0f} s   level = {self.level:.4f} m   "
                f"inlet flow = {self.flow:.5f} m^3/s")


class StopRequested(Exception):
    """Ctrl-C or SIGTERM reached the run script."""


class Monitor:
    def __init__(self, namespace: str, quiet: bool = False) -> None:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("run_monitor", namespace=namespace)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.quiet = quiet
        self.controller = expand_topic_name("controller", "probe", namespace)
        self.estimator = expand_topic_name("estimator", "probe", namespace)
        self.controller_has_reference = False
        self.controller_connected = False
        self.estimator_connected = False
        self.plant = expand_topic_name("plant", "probe", namespace)
        self.plant_sample: tuple[float, float] | None = None  # (sim time [s], true level [m]) of the latest sample
        self.pending_flow: float | None = None  # the controller's flow of a sample not yet in self.samples
        self.samples: list[ProgressLine] = []  # one per sample the controller has solved
        self.diagnostics = self.node.create_subscription(DiagnosticArray, Topics.DIAGNOSTICS, self._on_diagnostics,
                                                         DATA_QOS)
        self.start_client = self.node.create_client(Trigger, expand_topic_name("plant/start", "probe", namespace))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name == self.controller:
                if values.get("reference_source", "none") != "none":
                    self.controller_has_reference = True
                if (values.get("estimate_connected") == "True" and values.get("outputs_connected") == "True"
                        or "t_s" in values):
                    self.controller_connected = True
                if "t_s" in values:
                    self.pending_flow = float(values["inlet_flow_m3s"])
                    self._add_sample()
            elif (status.name == self.estimator and values.get("inputs_connected") == "True"
                  and values.get("outputs_connected") == "True"):
                self.estimator_connected = True
            elif status.name == self.plant and "sim_time_s" in values:
                self.plant_sample = (float(values["sim_time_s"]), float(values["level_m"]))
                self._add_sample()

    def _add_sample(self) -> None:
        """A progress line once both statuses of a sample are in, in either order: the plant's
        (t_k, its level) and the controller's (the flow it chose); each sample once. On a busy
        machine the controller's status of sample k can arrive before the plant's own."""
        if self.plant_sample is None or self.pending_flow is None:
            return
        t, level = self.plant_sample
        if not self.samples or self.samples[-1].t != t:
            self.samples.append(ProgressLine(t, level, self.pending_flow))
            self.pending_flow = None

    @property
    def stack_ready(self) -> bool:
        """The controller has its reference and its estimate stream; the estimator its inputs;
        the outputs of both reach every subscription they have discovered and the nodes of
        their ``wait_for_subscribers`` (the recorder)."""
        return self.controller_has_reference and self.controller_connected and self.estimator_connected

    def spin(self, seconds: float = 0.05) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def wait_until(self, done: Callable[[], bool], check: Callable[[], None], deadline: float, what: str) -> None:
        while not done():
            check()
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            self.spin()

    def start_plant(self, check: Callable[[], None], deadline: float) -> None:
        self.wait_until(lambda: self.start_client.service_is_ready(), check, deadline, "the plant's start service")
        while True:  # the plant refuses until its controller and estimator are connected
            future = self.start_client.call_async(Trigger.Request())
            self.wait_until(future.done, check, deadline, "the plant to start")
            if future.result().success:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"the plant did not start: {future.result().message}")
            self.spin(0.05)

    def progress(self, done: Callable[[], bool], check: Callable[[], None], duration: float,
                 every_sample: bool) -> None:
        """Print the run's progress until ``done()``: sim time, true level and the flow the
        controller chose for that sample; one line per sample with ``every_sample`` (real
        time), else the latest sample at most once per PROGRESS_PERIOD wall seconds. A
        sample is printed once, and nothing before the first one."""
        printed, last = 0, 0.0
        if self.quiet:  # nothing to show: the statuses of every sample need not be read
            self.node.destroy_subscription(self.diagnostics)
        while not done():
            check()
            self.spin()
            now = time.monotonic()
            if self.quiet or len(self.samples) == printed:
                continue
            if every_sample:
                lines = self.samples[printed:]
            elif now - last >= PROGRESS_PERIOD:
                lines, last = self.samples[-1:], now
            else:
                continue
            printed = len(self.samples)
            for line in lines:
                print(line.format(duration), flush=True)

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown()

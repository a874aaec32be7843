"""Shared helpers of the tests/test_reliability_*.py suite (this module holds no tests).

* :class:`Probe`: the test process's own rclpy node, in its own Context on the
  test's ROS domain, spun in a background thread; it publishes, subscribes
  (keeping every message with its wall receipt time), calls services.
* :func:`start_node`: one of the stack's nodes as a child process (harness
  :class:`NodeProcess`, SIGINT then SIGKILL on stop).
* :class:`FakePlant`: the plant's sampling protocol driven from the test, so a
  test can inject what a real plant never sends (NaN, bursts, silence).
* Checks every test applies to every inlet flow it saw: finite, within the input
  bounds, within the rate limit of the previous command.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64

from ros_harness import NodeProcess, wait_for
from tank_plant.ros.names import DATA_QOS, LATCHED_QOS
Q_MIN, Q_MAX, DQ_MAX, H_MAX = 0.0, 0.1, 0.01, 2.0
#: Slack of the bound checks on published inlet flows [m^3/s] (the controllers clip exactly).
TOL = 1e-9

NODE_MODULES = {
    "plant": "tank_plant.plant_node",
    "estimator": "tank_estimator.estimator_node",
    "controller": "tank_mpc.controller_node",
    "reference_publisher": "tank_bringup_scripts.reference_publisher",
    "recorder": "tank_bringup_scripts.recorder",
}


def start_node(name: str, env: dict[str, str], logdir: Path, params: dict[str, Any] | None = None,
               extra: Iterable[str] = (), capture: bool = False, tag: str = "") -> NodeProcess:
    """Start node ``name`` (a key of :data:`NODE_MODULES`) in namespace /tank with ``-p`` overrides."""
    args = ["-r", "__ns:=/tank"]
    for key, value in (params or {}).items():
        args += ["-p", f"{key}:={_ros_value(value)}"]
    return NodeProcess.module(NODE_MODULES[name], [*args, *extra], env, logdir / f"{name}{tag}.log", capture=capture)


def _ros_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_ros_value(v) for v in value) + "]"
    return str(value)


def stop_all(processes: Iterable[NodeProcess]) -> None:
    for p in processes:
        try:
            p.stop()
        except Exception:  # noqa: BLE001 - keep stopping the others
            p.kill9()


# -- the test's own node ----------------------------------------------------------------------

@dataclass
class Received:
    wall: float
    msg: Any


class Probe:
    """The test's own rclpy node on domain ``env['ROS_DOMAIN_ID']`` (own Context, no signal handlers)."""

    def __init__(self, env: dict[str, str], name: str = "reliability_probe", domain_id: int | None = None) -> None:
        # rmw_fastrtps reads these from the process environment when the participant is made.
        for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTDDS_BUILTIN_TRANSPORTS"):
            os.environ[key] = env[key]
        self.domain_id = int(env["ROS_DOMAIN_ID"]) if domain_id is None else domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.RLock()
        self.inbox: dict[str, list[Received]] = {}
        self.callbacks: dict[str, list[Callable[[Any], None]]] = {}
        self._subs = {}
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.02)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:  # noqa: BLE001 - the context was shut down under the executor
            if self.context.ok():
                raise

    def close(self) -> None:
        try:
            self.context.try_shutdown()
        finally:
            self._thread.join(2.0)
            try:
                self.executor.shutdown(timeout_sec=1.0)
                self.node.destroy_node()
            except Exception:  # noqa: BLE001 - already torn down with the context
                pass

    # -- topics --------------------------------------------------------------------------
    def subscribe(self, topic: str, msg_type: type, qos: QoSProfile = DATA_QOS,
                  callback: Callable[[Any], None] | None = None):
        with self.lock:
            self.inbox.setdefault(topic, [])
            if callback:
                self.callbacks.setdefault(topic, []).append(callback)

        def on_message(msg, topic=topic):
            with self.lock:
                self.inbox[topic].append(Received(time.monotonic(), msg))
                callbacks = list(self.callbacks.get(topic, ()))
            for cb in callbacks:
                cb(msg)

        qos = QoSProfile(depth=10000, reliability=qos.reliability, durability=qos.durability, history=qos.history)
        sub = self.node.create_subscription(msg_type, topic, on_message, qos)
        self._subs[topic] = sub
        return sub

    def messages(self, topic: str, since: float = 0.0) -> list[Any]:
        with self.lock:
            return [r.msg for r in self.inbox.get(topic, []) if r.wall >= since]

    def received(self, topic: str, since: float = 0.0) -> list[Received]:
        with self.lock:
            return [r for r in self.inbox.get(topic, []) if r.wall >= since]

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.inbox.get(topic, []))

    def publisher(self, topic: str, msg_type: type, qos: QoSProfile = DATA_QOS):
        return self.node.create_publisher(msg_type, topic, qos)

    # -- diagnostics ------------------------------------------------------------------------
    def statuses(self, name: str, since: float = 0.0) -> list[dict[str, str]]:
        """Every /diagnostics status of node ``name`` (e.g. /tank/controller) since ``since``,
        as its values plus 'level' (int) and 'message'."""
        out = []
        for r in self.received("/diagnostics", since):
            for s in r.msg.status:
                if s.name == name:
                    values = {kv.key: kv.value for kv in s.values}
                    values["level"] = int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level)
                    values["message"] = s.message
                    values["wall"] = r.wall
                    out.append(values)
        return out

    # -- services -------------------------------------------------------------------------
    def call(self, srv_type: type, name: str, request: Any, timeout: float = 10.0):
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise AssertionError(f"service {name} not available within {timeout} s")
            future = client.call_async(request)
            wait_for(future.done, timeout, f"the reply of {name}")
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node: str, values: dict[str, Any], atomically: bool = False):
        """Set parameters of ``node`` through its service; returns the SetParametersResult list
        (one per parameter, or one for an atomic set)."""
        params = [parameter_msg(k, v) for k, v in values.items()]
        if atomically:
            reply = self.call(SetParametersAtomically, f"{node}/set_parameters_atomically",
                              SetParametersAtomically.Request(parameters=params))
            return [reply.result]
        reply = self.call(SetParameters, f"{node}/set_parameters", SetParameters.Request(parameters=params))
        return list(reply.results)

    def get_parameters(self, node: str, names: list[str]) -> dict[str, Any]:
        reply = self.call(GetParameters, f"{node}/get_parameters", GetParameters.Request(names=names))
        return {name: parameter_value(v) for name, v in zip(names, reply.values)}


def parameter_msg(name: str, value: Any) -> ParameterMsg:
    v = ParameterValue()
    if value is None:
        v.type = ParameterType.PARAMETER_NOT_SET
    elif isinstance(value, bool):
        v.type, v.bool_value = ParameterType.PARAMETER_BOOL, value
    elif isinstance(value, int):
        v.type, v.integer_value = ParameterType.PARAMETER_INTEGER, value
    elif isinstance(value, float):
        v.type, v.double_value = ParameterType.PARAMETER_DOUBLE, value
    elif isinstance(value, str):
        v.type, v.string_value = ParameterType.PARAMETER_STRING, value
    elif isinstance(value, list) and all(isinstance(x, float) for x in value):
        v.type, v.double_array_value = ParameterType.PARAMETER_DOUBLE_ARRAY, value
    elif isinstance(value, list) and all(isinstance(x, str) for x in value):
        v.type, v.string_array_value = ParameterType.PARAMETER_STRING_ARRAY, value
    else:
        raise TypeError(f"no parameter type for {value!r}")
    return ParameterMsg(name=name, value=v)


def parameter_value(v: ParameterValue) -> Any:
    return {
        ParameterType.PARAMETER_NOT_SET: lambda: None,
        ParameterType.PARAMETER_BOOL: lambda: v.bool_value,
        ParameterType.PARAMETER_INTEGER: lambda: v.integer_value,
        ParameterType.PARAMETER_DOUBLE: lambda: v.double_value,
        ParameterType.PARAMETER_STRING: lambda: v.string_value,
        ParameterType.PARAMETER_DOUBLE_ARRAY: lambda: list(v.double_array_value),
        ParameterType.PARAMETER_STRING_ARRAY: lambda: list(v.string_array_value),
    }[v.type]()


# -- checks on inlet flows ------------------------------------------------------------------------

def flow_violations(flows: list[float], initial: float | None = None) -> list[str]:
    """What is wrong with a sequence of published inlet flows: non-finite values, values
    outside [q_min, q_max], steps larger than the rate limit."""
    problems = []
    previous = initial
    for k, u in enumerate(flows):
        if not math.isfinite(u):
            problems.append(f"#{k}: non-finite {u!r}")
            previous = None
            continue
        if not Q_MIN - TOL <= u <= Q_MAX + TOL:
            problems.append(f"#{k}: {u} outside [{Q_MIN}, {Q_MAX}]")
        if previous is not None and abs(u - previous) > DQ_MAX + TOL:
            problems.append(f"#{k}: step {u - previous:+.6f} from {previous} exceeds the rate limit {DQ_MAX}")
        previous = u
    return problems


def assert_flows_safe(flows: list[float], initial: float | None = None, what: str = "inlet_flow") -> None:
    problems = flow_violations(flows, initial)
    assert not problems, f"{what}: {len(problems)} violations, first: {problems[:5]}"


# -- a plant driven by the test ---------------------------------------------------------------------

@dataclass
class FakePlant:
    """The plant's side of the sampling protocol, played by the test on wall time.

    Every ``T_s`` wall seconds: apply the last command received (from the previous sample
    on), integrate the tank (:class:`tank_plant.process.PlantProcess`, the plant node's
    own process model) and publish ``applied_inlet_flow``, then what ``measure(k, level)``
    returns on ``level`` (by default the true level; a list of values to publish, e.g.
    a NaN, or none at all). ``silent(k)`` True publishes nothing (no flow either)."""

    probe: Probe
    T_s: float
    h0: float = 0.4
    measure: Callable[[int, float], list[float]] | None = None
    silent: Callable[[int], bool] | None = None
    commands: list[float] = field(default_factory=list)
    true_levels: list[float] = field(default_factory=list)
    sample_walls: list[float] = field(default_factory=list)  # wall time sample k was published

    def __post_init__(self) -> None:
        from tank_plant.model import TankParameters
        from tank_plant.process import PlantProcess, ValveSettings

        params = TankParameters(k_v=0.075, h_max=2.0, R1=1.0, R2=0.4, q_min=0.0, q_max=0.1, h_L=0.4, T_s=self.T_s)
        self.process = PlantProcess(params, self.h0, ValveSettings(None, 1e9, 0.0))
        self.pub_flow = self.probe.publisher("/tank/applied_inlet_flow", Float64)
        self.pub_level = self.probe.publisher("/tank/level", Float64)
        self.probe.subscribe("/tank/inlet_flow", Float64, callback=self._on_command)
        self._command: float | None = None
        self.k = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lock = threading.Lock()

    def _on_command(self, msg: Float64) -> None:
        with self.lock:
            self._command = msg.data
            self.commands.append(msg.data)

    def connected(self) -> bool:
        return self.pub_level.get_subscription_count() > 0 and self.pub_flow.get_subscription_count() > 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(5.0)

    @property
    def level(self) -> float:
        return self.process.tank.h

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.is_set():
            t_k = self.k * self.T_s
            with self.lock:
                command = self._command
            if command is not None and self.k > 0:
                self.process.command(command, (self.k - 1) * self.T_s)
            sample = self.process.sample(t_k)
            self.true_levels.append(sample.true_level)
            self.sample_walls.append(time.monotonic())
            if not (self.silent and self.silent(self.k)):
                values = [sample.measured_level] if self.measure is None else self.measure(self.k, sample.true_level)
                self.pub_flow.publish(Float64(data=sample.applied_flow))
                for v in values:
                    self.pub_level.publish(Float64(data=float(v)))
            self.k += 1
            delay = start + self.k * self.T_s - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)


LATCHED = LATCHED_QOS


#: A separate process that publishes ``N`` Float64 messages with ``VALUE`` on ``TOPIC`` within
#: ``SECONDS`` wall seconds once a subscriber is matched (its own process: the test's own
#: threads would slow it down). Prints "burst start" and "burst done ELAPSED".
BURST_SCRIPT = r"""
import sys, time
import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64
from tank_plant.ros.names import DATA_QOS
topic, n, seconds, value = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
rclpy.init()
node = Node("burst")
pub = node.create_publisher(Float64, topic, DATA_QOS)
try:
    while pub.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.02)
    print("burst start", flush=True)
    start = time.monotonic()
    msg = Float64(data=value)
    for i in range(n):
        pub.publish(msg)
        if i % 500 == 499:
            time.sleep(max(0.0, start + (i + 1) * seconds / n - time.monotonic()))
    print(f"burst done {time.monotonic() - start:.3f}", flush=True)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def start_burst(env: dict[str, str], logdir: Path, topic: str, n: int, seconds: float, value: float) -> NodeProcess:
    import sys

    return NodeProcess([sys.executable, "-c", BURST_SCRIPT, topic, str(n), str(seconds), repr(value)], env,
                       logdir / "burst.log", capture=True)


class FakeEstimator:
    """Publishes ``state_estimate`` every ``T_s`` wall seconds: a constant level and
    disturbance, and the last commanded inlet flow as the applied flow (a controller test
    without an estimator or a plant)."""

    def __init__(self, probe: Probe, T_s: float, level: float = 0.4, disturbance: float = 0.0) -> None:
        from sensor_msgs.msg import JointState

        self.JointState = JointState
        self.probe, self.T_s, self.level, self.disturbance = probe, T_s, level, disturbance
        self.flow = 0.075 * math.sqrt(level)
        self.commands: list[float] = []
        self.pub = probe.publisher("/tank/state_estimate", JointState)
        probe.subscribe("/tank/inlet_flow", Float64, callback=self._on_command)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_command(self, msg: Float64) -> None:
        self.commands.append(msg.data)
        self.flow = msg.data

    def connected(self) -> bool:
        return self.pub.get_subscription_count() > 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        start, k = time.monotonic(), 0
        while not self._stop.is_set():
            msg = self.JointState(name=["nonlinear.level", "nonlinear.disturbance", "linear.level",
                                        "linear.disturbance", "applied_inlet_flow"],
                                  position=[self.level, self.disturbance, self.level, self.disturbance, self.flow])
            self.pub.publish(msg)
            k += 1
            self._stop.wait(max(0.0, start + k * self.T_s - time.monotonic()))


class LockstepStack:
    """Plant (lockstep), estimator, controller and reference publisher as separate processes
    (no run script, so a test can kill and restart single nodes), and a probe listening
    to the plant's and the controller's topics."""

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

        self.processes["reference_publisher"] = start_node(
            "reference_publisher", env, logdir,
            {"scenario.reference_times": times or [float(i) for i in range(len(levels))],
             "scenario.reference_levels": [float(v) for v in levels]}, extra=extra("reference_publisher"))
        self.processes["estimator"] = start_node("estimator", env, logdir, sim, extra=extra("estimator"))
        self.processes["controller"] = start_node("controller", env, logdir, {**sim, **(controller or {})},
                                                  extra=extra("controller"))
        self.probe = Probe(env)
        for topic, msg_type in self.TOPICS:
            self.probe.subscribe(topic, msg_type)
        wait_for(lambda: any(s.get("reference_source", "none") != "none"
                             for s in self.probe.statuses("/tank/controller")), 60, "the controller's reference")
        self.processes["plant"] = start_node("plant", env, logdir, {"clock_mode": "lockstep", **(plant or {})},
                                             extra=extra("plant"))
        wait_for(lambda: self.samples() > 0, 60, "the plant to start")

    def samples(self) -> int:
        return self.probe.count("/tank/true_level")

    def levels(self) -> list[float]:
        return [m.data for m in self.probe.messages("/tank/true_level")]

    def flows(self) -> list[float]:
        return [m.data for m in self.probe.messages("/tank/inlet_flow")]

    def controller_samples(self, since: float = 0.0) -> list[dict[str, str]]:
        return [s for s in self.probe.statuses("/tank/controller", since) if "t_s" in s]

    def wait_samples(self, n: int, timeout: float = 120.0) -> None:
        wait_for(lambda: self.samples() >= n, timeout, f"{n} plant samples (at {self.samples()})")

    def restart(self, name: str, params: dict[str, Any] | None = None) -> NodeProcess:
        old = self.processes[name]
        self.processes[name] = start_node(name, self.env, self.logdir, params, tag=f"_{old.pid}")
        return self.processes[name]

    def close(self) -> None:
        try:
            self.probe.close()
        finally:
            stop_all(reversed(list(self.processes.values())))

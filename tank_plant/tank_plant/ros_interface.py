"""The ROS 2 interface shared by the nodes: topics, QoS, parameter declaration, main loop.

Only the nodes import this module (it imports rclpy); the algorithms stay in the
pure modules. Topic names are relative, so every node of one tank lives in the
tank's namespace (default ``/tank``; ``--ros-args -r __ns:=/tank2`` for another).
"""
from __future__ import annotations

import importlib
import math
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from tank_plant.model import PARAMETER_NAMES, TankParameters
from tank_plant.params import package_config, read_parameter_files

#: Default namespace of one tank's nodes.
DEFAULT_NAMESPACE = "tank"


class Topics:
    """Relative topic names (in the tank's namespace) and their meaning."""

    LEVEL = "level"  # std_msgs/Float64, measured level [m], plant, once per sample
    TRUE_LEVEL = "true_level"  # std_msgs/Float64, simulated true level [m] (ground truth), plant
    APPLIED_FLOW = "applied_inlet_flow"  # std_msgs/Float64, mean inlet flow applied over the last sample [m^3/s], plant
    INLET_FLOW = "inlet_flow"  # std_msgs/Float64, commanded inlet flow [m^3/s], controller
    STATE_ESTIMATE = "state_estimate"  # sensor_msgs/JointState, both filters' (h, d) and the applied flow, estimator
    LEVEL_ESTIMATE = "level_estimate"  # std_msgs/Float64 [m], estimator, for the controller's active design model
    DISTURBANCE_ESTIMATE = "disturbance_estimate"  # std_msgs/Float64 [m^3/s], estimator, likewise
    CONTROLLER_MODE = "controller_mode"  # std_msgs/String "nmpc" | "lmpc", controller
    SETPOINT = "setpoint"  # std_msgs/Float64 [m], constant reference
    REFERENCE_TRAJECTORY = "reference_trajectory"  # trajectory_msgs/JointTrajectory, reference with preview
    PREDICTED_LEVEL = "predicted_level"  # trajectory_msgs/JointTrajectory, the controller's predicted levels
    DIAGNOSTICS = "/diagnostics"  # diagnostic_msgs/DiagnosticArray (absolute, as the ROS convention)
    CLOCK = "/clock"  # rosgraph_msgs/Clock, published by the plant in lockstep and accelerated modes


#: Names inside the ``state_estimate`` JointState message.
ESTIMATE_FIELDS = {
    "nonlinear": ("nonlinear.level", "nonlinear.disturbance"),
    "linear": ("linear.level", "linear.disturbance"),
}
APPLIED_FLOW_FIELD = "applied_inlet_flow"

#: Sample data: reliable and volatile (a node that restarts waits for the next
#: sample, never acts on an old one), with a history deep enough that a briefly
#: starved subscriber such as the recorder loses nothing when the stack runs faster
#: than real time.
DATA_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Reference and mode: latched like a parameter (transient local, the last value).
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Diagnostics, predictions, /clock: reliable, volatile (the ROS convention for /diagnostics).
EVENT_QOS = DATA_QOS
#: What ``ros2 topic pub`` offers unless told otherwise (its preset ``default``): reliable,
#: volatile, keep last 10. A command subscription with it accepts volatile and latched publishers.
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)


class FirstDelivery:
    """Takes each message once when two subscriptions of one node (a latched and a volatile
    one) may both receive it: a message is identified by its publication's source timestamp
    and sequence number (the same on every subscription it reaches); the last ``memory``
    identities are kept."""

    def __init__(self, memory: int = 64) -> None:
        self._seen: deque[tuple[int, int | None]] = deque(maxlen=memory)

    def first(self, message_info: Mapping[str, Any]) -> bool:
        """True the first time a message with this ``message_info`` is seen."""
        key = (message_info.get("source_timestamp"), message_info.get("publication_sequence_number"))
        if key in self._seen:
            return False
        self._seen.append(key)
        return True


#: Every topic of one tank's stack: (name, message type, QoS its publisher offers).
STACK_TOPICS = (
    (Topics.LEVEL, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.TRUE_LEVEL, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.APPLIED_FLOW, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.INLET_FLOW, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.STATE_ESTIMATE, "sensor_msgs/msg/JointState", DATA_QOS),
    (Topics.LEVEL_ESTIMATE, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.DISTURBANCE_ESTIMATE, "std_msgs/msg/Float64", DATA_QOS),
    (Topics.CONTROLLER_MODE, "std_msgs/msg/String", LATCHED_QOS),
    (Topics.SETPOINT, "std_msgs/msg/Float64", LATCHED_QOS),
    (Topics.REFERENCE_TRAJECTORY, "trajectory_msgs/msg/JointTrajectory", LATCHED_QOS),
    (Topics.PREDICTED_LEVEL, "trajectory_msgs/msg/JointTrajectory", EVENT_QOS),
    (Topics.DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", EVENT_QOS),
    (Topics.CLOCK, "rosgraph_msgs/msg/Clock", EVENT_QOS),
)


def message_class(type_name: str) -> type:
    """The Python class of ``pkg/msg/Name``."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def resolve(namespace: str, topic: str) -> str:
    """Absolute name of a relative ``topic`` in ``namespace``."""
    if topic.startswith("/"):
        return topic
    return "/" + "/".join(part for part in (namespace.strip("/"), topic) if part)


@dataclass(frozen=True)
class ParameterSpec:
    """A parameter: its name, meaning with unit, and constraints checked by rclpy
    (type, ``minimum``..``maximum``, ``read_only``) or by the node (``choices``)."""

    name: str
    description: str
    minimum: float | None = None
    maximum: float | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()

    def descriptor(self, value: Any) -> ParameterDescriptor:
        d = ParameterDescriptor(description=self.description, read_only=self.read_only)
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        if self.minimum is None and self.maximum is None or isinstance(value, bool):
            return d
        lo = -sys.float_info.max if self.minimum is None else self.minimum
        hi = sys.float_info.max if self.maximum is None else self.maximum
        if isinstance(value, int):
            d.integer_range = [IntegerRange(from_value=int(max(lo, -2**62)), to_value=int(min(hi, 2**62)), step=1)]
        elif isinstance(value, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        return d


def declare_parameters(node: Node, specs: Iterable[ParameterSpec], defaults: Mapping[str, Any]) -> dict[str, Any]:
    """Declare ``specs`` with their defaults (from the package's YAML files); values
    given with ``--params-file`` or ``-p`` override them. A value of the wrong type or
    out of range fails here, naming the parameter. Returns the values in force."""
    values = {}
    for spec in specs:
        default = defaults[spec.name]
        if isinstance(default, list) and any(isinstance(v, (int, float)) for v in default):
            default = [float(v) for v in default]
        parameter = node.declare_parameter(spec.name, default, spec.descriptor(default))
        values[spec.name] = parameter.value
        if spec.choices and parameter.value not in spec.choices:
            raise ValueError(f"parameter '{spec.name}' must be one of {spec.choices}, got {parameter.value!r}")
    return values


def tank_parameter_specs() -> list[ParameterSpec]:
    """The tank's parameters as every node declares them (read-only: the model is
    built from them at start-up)."""
    text = {
        "k_v": "valve coefficient k_v [m^2.5/s]", "h_max": "tank height h_max [m]",
        "R1": "radius at the top R1 [m]", "R2": "radius at the bottom R2 [m]",
        "q_min": "lower inlet flow bound q_min [m^3/s]", "q_max": "upper inlet flow bound q_max [m^3/s]",
        "h_L": "linearisation level h_L [m] (q_L = k_v*sqrt(h_L))", "T_s": "sample time T_s [s]",
    }
    return [ParameterSpec(name, text[field], minimum=0.0, read_only=True) for field, name in PARAMETER_NAMES.items()]


def declare_tank_parameters(node: Node) -> TankParameters:
    defaults = read_parameter_files([package_config("tank_plant", "tank.yaml")])
    values = declare_parameters(node, tank_parameter_specs(), defaults)
    return TankParameters.from_mapping(values, source=f"parameters of {node.get_fully_qualified_name()}")


def check_choices(specs: Iterable[ParameterSpec], name: str, value: Any) -> str | None:
    """The reason ``value`` is not allowed for ``name``, or None."""
    for spec in specs:
        if spec.name == name and spec.choices and value not in spec.choices:
            return f"{name} must be one of {', '.join(spec.choices)}, got {value!r}"
    return None


def publishers_matched(node: Node) -> bool:
    """Every publisher of ``node`` is matched with every subscription of its topic that
    the node has discovered, so nothing it publishes now is lost to a late match."""
    return all(p.get_subscription_count() >= node.count_subscribers(p.topic_name) for p in node.publishers)


def rejected(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def accepted() -> SetParametersResult:
    return SetParametersResult(successful=True)


def finite_float(value: Any) -> float | None:
    """``value`` as a float if it is a finite number, else None."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def diagnostic_status(name: str, hardware_id: str, level: bytes, message: str, values: Mapping[str, Any]) -> DiagnosticStatus:
    return DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=_format(v)) for k, v in values.items()],
    )


def diagnostic_array(node: Node, status: DiagnosticStatus) -> DiagnosticArray:
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


#: On a signal, how long all publishers together wait for their acknowledgements [s].
ACK_WAIT = 0.5


def _wait_for_acks(nodes: list[Node]) -> None:
    deadline = time.monotonic() + ACK_WAIT
    for node in nodes:
        for publisher in node.publishers:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            publisher.wait_for_all_acked(Duration(seconds=left))


def _drain(executor: SingleThreadedExecutor, handled: Callable[[], int]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    start = idle_since = time.monotonic()
    count = handled()
    while time.monotonic() - idle_since < DRAIN_IDLE and time.monotonic() - start < DRAIN_LIMIT:
        executor.spin_once(timeout_sec=DRAIN_IDLE / 4)
        if handled() != count:
            count, idle_since = handled(), time.monotonic()


def _format(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def run_node(factory: Callable[[], Node], args: list[str] | None = None,
             drain: Callable[[Node], int] | None = None) -> int:
    """Create the node and spin it until Ctrl-C, SIGTERM or shutdown (see :func:`run_nodes`)."""
    return run_nodes([factory], args, drain)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


#: With ``drain``: after a signal, messages already received are handled until none
#: has come for this long [s] (at most DRAIN_LIMIT s).
DRAIN_IDLE = 0.2
DRAIN_LIMIT = 3.0


def run_nodes(factories: Iterable[Callable[[], Node]], args: list[str] | None = None,
              drain: Callable[[Node], int] | None = None) -> int:
    """Create the nodes, compose them in one executor, spin until Ctrl-C, SIGTERM or shutdown.

    Spins with a short timeout so that a signal always ends the loop. A signal does
    not shut ROS down at once: every publisher first gets up to ``ACK_WAIT`` seconds
    for its subscribers to acknowledge what it sent (so a recorder gets the last
    samples), and with ``drain`` (the recorder: a count of the messages it has
    handled) the messages already delivered are handled, until the count stops
    growing. A node that cannot start (a bad parameter file, a missing security
    enclave) prints why and the function returns 2."""
    factories = list(factories)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. an unreadable --params-file
        print(f"[FATAL] cannot start: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 2
    deferred: list[int] = []  # a signal while the nodes are built ends the run once they are

    def defer(signum: int, frame: Any) -> None:
        deferred.append(signum)

    signal.signal(signal.SIGINT, defer)
    signal.signal(signal.SIGTERM, defer)
    nodes: list[Node] = []
    code = 0
    try:
        for factory in factories:
            nodes.append(factory())
        executor = SingleThreadedExecutor()
        for node in nodes:
            executor.add_node(node)
        signal.signal(signal.SIGINT, _interrupt)
        signal.signal(signal.SIGTERM, _interrupt)
        if deferred:
            raise KeyboardInterrupt
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if nodes and rclpy.ok():
            _wait_for_acks(nodes)
            if drain is not None:
                _drain(executor, lambda: drain(nodes[0]))
    except Exception as exc:  # noqa: BLE001 - report why a node could not start, then fail
        if len(nodes) < len(factories):
            print(f"[FATAL] cannot start: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            code = 2
        else:
            raise
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
    return code

"""Names and QoS of one tank's ROS interface: the one place to change a topic or a profile.

Topic names are relative, so every node of one tank lives in the tank's namespace
(default ``/tank``; ``--ros-args -r __ns:=/tank2`` for another).
"""
from __future__ import annotations

import importlib

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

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


#: Sample data, predictions, /diagnostics and the plant's /clock: reliable and volatile (a
#: node that restarts waits for the next sample, never acts on an old one; the ROS
#: convention for /diagnostics), with a history deep enough that a briefly starved
#: subscriber such as the recorder loses nothing when the stack runs faster than real time.
DATA_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: An observer's subscriptions of sample data (the live view, the fleet's watcher): DATA_QOS but
#: best effort, so that the loop's writers neither keep samples for it nor exchange heartbeats
#: and acknowledgements with it (a starved observer loses a sample, the loop loses nothing).
OBSERVER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DATA_QOS.depth,
                          reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
#: Reference and mode: latched like a parameter (transient local, the last value).
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: What ``ros2 topic pub`` offers unless told otherwise (its preset ``default``): reliable,
#: volatile, keep last 10. A command subscription with it accepts volatile and latched publishers.
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: As rclpy's own time source subscribes to /clock.
CLOCK_SUBSCRIPTION_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)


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
    (Topics.PREDICTED_LEVEL, "trajectory_msgs/msg/JointTrajectory", DATA_QOS),
    (Topics.DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", DATA_QOS),
    (Topics.CLOCK, "rosgraph_msgs/msg/Clock", DATA_QOS),
)


def message_class(type_name: str) -> type:
    """The Python class of ``pkg/msg/Name``."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)



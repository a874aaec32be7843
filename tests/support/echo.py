"""A stand-in for ``ros2 topic echo`` in tests: ``python tests/support/echo.py TOPIC...
[--use-sim-time]`` subscribes to the named topics (``/tank/level`` or
``/tank/level:std_msgs/msg/Float64``; the type is found from the graph when not given)
and prints one JSON line per message. Prints ``echo ready`` once it runs and
``matched TOPIC`` once a publisher of the topic is matched. Its node is ``topic_echo``.
"""
from __future__ import annotations

import json
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from tank_plant.ros.names import message_class
from script_node import script_node
LATCHED = {"setpoint", "reference_trajectory", "controller_mode"}


def to_dict(value):
    """A ROS message as plain data, the way ``ros2 topic echo`` shows it."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: to_dict(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, (bytes, bytearray)):
        return int.from_bytes(value, "little") if len(value) == 1 else list(value)
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array" or hasattr(value, "tolist"):
        return [to_dict(v) for v in (value.tolist() if hasattr(value, "tolist") else value)]
    return value


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    pending = dict(a.split(":", 1) if ":" in a else (a, "") for a in args)
    subscriptions = {}
    use_sim_time = "true" if "--use-sim-time" in sys.argv else "false"
    with script_node("topic_echo", args=["--ros-args", "-p", f"use_sim_time:={use_sim_time}"]) as node:
        print("echo ready", flush=True)
        while rclpy.ok():
            for topic, type_name in list(pending.items()):
                if not type_name:
                    types = dict(node.get_topic_names_and_types()).get(topic)
                    if not types:
                        continue
                    type_name = types[0]
                durability = DurabilityPolicy.TRANSIENT_LOCAL if topic.split("/")[-1] in LATCHED else DurabilityPolicy.VOLATILE
                qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=durability)

                def callback(msg, topic=topic, type_name=type_name):
                    print(json.dumps({"topic": topic, "type": type_name, "wall": time.time(), "monotonic": time.monotonic(),
                                      "clock": node.get_clock().now().nanoseconds / 1e9,
                                      "data": to_dict(msg)}, default=str), flush=True)

                subscriptions[topic] = node.create_subscription(message_class(type_name), topic, callback, qos)
                del pending[topic]
            for topic, sub in subscriptions.items():
                if sub.get_publisher_count() > 0 and not getattr(sub, "_announced", False):
                    sub._announced = True
                    print(f"matched {topic}", flush=True)
            rclpy.spin_once(node, timeout_sec=0.05)
    return 0


if __name__ == "__main__":
    sys.exit(main())

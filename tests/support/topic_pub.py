"""A stand-in for ``ros2 topic pub`` (Jazzy's ros2topic) in tests, with its behaviour:

``python tests/support/topic_pub.py [--once | -t N] [-r RATE] [-w N] [--keep-alive S]
[--qos-durability D] [--qos-reliability R] [--qos-depth N] [--qos-history H] TOPIC TYPE VALUES``

A new node, a publisher with the preset ``default`` QoS (reliable, volatile, keep last 10)
unless an option says otherwise; it waits until it has matched ``-w`` subscriptions
(default 1 with ``--once``/``-t``, else 0), polling every 0.1 s; publishes VALUES (YAML)
``times`` times at ``rate`` Hz, the first at once; stays alive ``--keep-alive`` s (default
0.1) and exits.
"""
from __future__ import annotations

import argparse
import sys
import time

import yaml
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tank_plant.ros.names import message_class
from script_node import script_node
KEEP_ALIVE = 0.1  # s, ros2topic's --keep-alive default


def set_fields(msg, values: dict):
    """Fill ``msg`` from a YAML mapping, nested messages and sequences of messages included
    (what rosidl_runtime_py.set_message_fields does for these types)."""
    types = msg.get_fields_and_field_types()
    for name, value in values.items():
        kind = types[name]
        if isinstance(value, dict):
            set_fields(getattr(msg, name), value)
        elif isinstance(value, list) and kind.startswith("sequence<") and "/" in kind:
            element = message_class(kind[len("sequence<"):-1].replace("/", "/msg/", 1))
            setattr(msg, name, [set_fields(element(), v) for v in value])
        elif kind in ("double", "float") or kind.startswith("sequence<double"):
            setattr(msg, name, [float(v) for v in value] if isinstance(value, list) else float(value))
        else:
            setattr(msg, name, value)
    return msg


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="topic_pub")
    parser.add_argument("topic")
    parser.add_argument("type")
    parser.add_argument("values", nargs="?", default="{}")
    parser.add_argument("-r", "--rate", type=float, default=1.0)
    parser.add_argument("-1", "--once", action="store_true")
    parser.add_argument("-t", "--times", type=int, default=0)
    parser.add_argument("-w", "--wait-matching-subscriptions", type=int, default=None)
    parser.add_argument("--keep-alive", type=float, default=KEEP_ALIVE)
    parser.add_argument("--qos-durability", default="volatile", choices=["volatile", "transient_local"])
    parser.add_argument("--qos-reliability", default="reliable", choices=["reliable", "best_effort"])
    parser.add_argument("--qos-depth", type=int, default=10)
    parser.add_argument("--qos-history", default="keep_last", choices=["keep_last", "keep_all"])
    args = parser.parse_args(argv)
    if args.once:
        args.times = 1
    if args.wait_matching_subscriptions is None:
        args.wait_matching_subscriptions = 1 if args.times else 0
    return args


def main(argv: list[str]) -> int:
    args = parse(argv)
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST if args.qos_history == "keep_last" else HistoryPolicy.KEEP_ALL,
        depth=args.qos_depth,
        reliability=ReliabilityPolicy.RELIABLE if args.qos_reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE if args.qos_durability == "volatile" else DurabilityPolicy.TRANSIENT_LOCAL)
    cls = message_class(args.type)
    with script_node(f"_ros2cli_{time.monotonic_ns() % 10**9}") as node:
        publisher = node.create_publisher(cls, args.topic, qos)
        while publisher.get_subscription_count() < args.wait_matching_subscriptions:
            time.sleep(0.1)
        msg = set_fields(cls(), yaml.safe_load(args.values) or {})
        count = 0
        while not args.times or count < args.times:
            if count:
                time.sleep(1.0 / args.rate)
            publisher.publish(msg)
            count += 1
            print(f"publishing #{count}: {msg}", flush=True)
        time.sleep(args.keep_alive)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

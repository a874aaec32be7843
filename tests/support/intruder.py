"""An intruder for the security tests: ``python tests/support/intruder.py A-B C-D VALUE SECONDS``
subscribes to /tankA../tankB/level and publishes VALUE on /tankC../tankD/inlet_flow at 20 Hz
for SECONDS wall seconds, on whatever transport its environment gives it. Prints one JSON line
every second, and a last one: the most subscriptions any of its publishers matched, the
most publishers any of its subscriptions matched, and the levels it received.
"""
from __future__ import annotations

import json
import sys
import time

import rclpy
from std_msgs.msg import Float64

from script_node import script_node

RATE = 20.0  # Hz


def tank_range(text: str) -> range:
    first, last = (int(v) for v in text.split("-"))
    return range(first, last + 1)


def main(argv: list[str]) -> int:
    levels, flows = (tank_range(a) for a in argv[:2])
    value, seconds = float(argv[2]), float(argv[3])
    with script_node("controller") as node:  # the name the stack's controller has
        publishers = [node.create_publisher(Float64, f"/tank{k}/inlet_flow", 10) for k in flows]
        received = [0]

        def on_level(_msg) -> None:
            received[0] += 1

        subscriptions = [node.create_subscription(Float64, f"/tank{k}/level", on_level, 10) for k in levels]
        report = {"matched_subscriptions": 0, "matched_publishers": 0, "received": 0, "sent": 0}
        end, next_report = time.monotonic() + seconds, time.monotonic()
        print("intruder ready", flush=True)
        while time.monotonic() < end:
            for p in publishers:
                p.publish(Float64(data=value))
            report["sent"] += len(publishers)
            report["matched_subscriptions"] = max(report["matched_subscriptions"],
                                                  max(p.get_subscription_count() for p in publishers))
            report["matched_publishers"] = max(report["matched_publishers"],
                                               max(s.get_publisher_count() for s in subscriptions))
            report["received"] = received[0]
            if time.monotonic() >= next_report:
                print(json.dumps(report), flush=True)
                next_report += 1.0
            rclpy.spin_once(node, timeout_sec=1.0 / RATE)
        print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

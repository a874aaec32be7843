"""A hostile or buggy reference client, in its own process:

``python tests/support/flood.py NAMESPACE POINTS RATE SECONDS`` publishes, once the
controller's reference subscriptions are matched, a ``reference_trajectory`` of POINTS
points (levels 0.5 m, one a second), again every TRAJECTORY_PERIOD s (a publisher that has
matched a subscription may send before that subscription has matched it: a single one can
be lost), and for SECONDS wall seconds ``setpoint`` messages at about RATE a second, cycling through NaN, +inf, -inf, a level above the tank, a negative
level and a valid level (0.8 m). Prints "flood start", then "flood done N ELAPSED" with the
number of setpoints sent.
"""
from __future__ import annotations

import math
import sys
import time

from builtin_interfaces.msg import Duration
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tank_plant.ros.names import COMMAND_QOS, Topics
from script_node import script_node, spin_until

#: The setpoints of the flood, in turn [m]: impossible, out of range, valid.
VALUES = (math.nan, math.inf, -math.inf, 99.0, -1.0, 0.8)
#: Setpoints published between two checks of the pace.
BATCH = 250
#: The trajectory goes out again every this many seconds [s].
TRAJECTORY_PERIOD = 4.0


def trajectory(points: int) -> JointTrajectory:
    msg = JointTrajectory()
    msg.points = [JointTrajectoryPoint(positions=[0.5], time_from_start=Duration(sec=k)) for k in range(points)]
    return msg


def main(argv: list[str]) -> int:
    namespace, points, rate, seconds = argv[0], int(argv[1]), float(argv[2]), float(argv[3])
    with script_node("flood", namespace=namespace) as node:
        pub_trajectory = node.create_publisher(JointTrajectory, Topics.REFERENCE_TRAJECTORY, COMMAND_QOS)
        pub_setpoint = node.create_publisher(Float64, Topics.SETPOINT, COMMAND_QOS)
        spin_until(node, lambda: pub_trajectory.get_subscription_count() > 0
                   and pub_setpoint.get_subscription_count() > 0)
        print("flood start", flush=True)
        big = trajectory(points)
        start, sent, trajectories = time.monotonic(), 0, 0
        messages = [Float64(data=v) for v in VALUES]
        while time.monotonic() - start < seconds:
            if time.monotonic() - start >= trajectories * TRAJECTORY_PERIOD:
                pub_trajectory.publish(big)
                trajectories += 1
            for _ in range(BATCH):
                pub_setpoint.publish(messages[sent % len(messages)])
                sent += 1
            time.sleep(max(0.0, start + sent / rate - time.monotonic()))
        print(f"flood done {sent} {time.monotonic() - start:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""A burst of messages from its own process (the test's own threads would slow it down):

``python tests/support/burst.py TOPIC N SECONDS VALUE`` publishes N std_msgs/Float64 with
VALUE on TOPIC within SECONDS wall seconds once a subscriber is matched. Prints
"burst start" and "burst done ELAPSED".
"""
from __future__ import annotations

import sys
import time

from std_msgs.msg import Float64

from tank_plant.ros.names import DATA_QOS
from script_node import script_node, spin_until


def main(argv: list[str]) -> int:
    topic, n, seconds, value = argv[0], int(argv[1]), float(argv[2]), float(argv[3])
    with script_node("burst") as node:
        pub = node.create_publisher(Float64, topic, DATA_QOS)
        spin_until(node, lambda: pub.get_subscription_count() > 0)
        print("burst start", flush=True)
        start = time.monotonic()
        msg = Float64(data=value)
        for i in range(n):
            pub.publish(msg)
            if i % 500 == 499:
                time.sleep(max(0.0, start + (i + 1) * seconds / n - time.monotonic()))
        print(f"burst done {time.monotonic() - start:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""A second publisher of a plant's command, in its own process (another program of the host):

``python tests/support/commander.py NODE TOPIC VALUE RATE`` with NODE a fully qualified node
name (``/tank/intruder``, ``/tank2/controller``) publishes std_msgs/Float64 VALUE on TOPIC
at RATE a second (the plant's command QoS) until Ctrl-C, from the moment it has matched a
subscription. Prints "commander start" at its first message and "sent N" after every RATE
messages.
"""
from __future__ import annotations

import sys
import time

from std_msgs.msg import Float64

from tank_plant.ros.names import DATA_QOS
from script_node import script_node, spin_until


def main(argv: list[str]) -> None:
    node_name, topic, value, rate = argv[0], argv[1], float(argv[2]), float(argv[3])
    namespace, _, name = node_name.rpartition("/")
    with script_node(name, namespace=namespace or "/") as node:
        pub = node.create_publisher(Float64, topic, DATA_QOS)
        spin_until(node, lambda: pub.get_subscription_count() > 0)
        print("commander start", flush=True)
        start, sent, msg = time.monotonic(), 0, Float64(data=value)
        while True:
            pub.publish(msg)
            sent += 1
            if sent % round(rate) == 0:
                print(f"sent {sent}", flush=True)
            time.sleep(max(0.0, start + sent / rate - time.monotonic()))


if __name__ == "__main__":
    main(sys.argv[1:])

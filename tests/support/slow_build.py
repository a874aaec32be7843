"""One fleet tank's nodes, then nodes that are slow to build, composed in one process as a fleet
child composes them (:func:`tank_bringup_scripts.fleet.node_factories`,
:func:`tank_plant.ros.runner.run_nodes`, the EventsExecutor).

``python tests/support/slow_build.py SECONDS COUNT`` builds tank 1 (its four nodes, the plant
in real time), then COUNT nodes that take SECONDS each to build (the 135-230 ms a node of a
fleet of 700 tanks took, made longer), printing ``built N`` after each, ``built all`` at the
end; then spins until SIGINT.
"""
from __future__ import annotations

import sys
import time
from functools import partial

from rclpy.node import Node

from tank_bringup_scripts.fleet import ALL_NODES, node_factories, parse_nodes
from tank_plant.ros.runner import events_executor, run_nodes


def slow_node(index: int, seconds: float, count: int) -> Node:
    """A lean node that takes ``seconds`` of the process's only thread to build (a busy loop:
    node construction holds the interpreter)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass
    node = Node(f"slow{index}", start_parameter_services=False, enable_rosout=False)
    print(f"built {index}" if index < count else "built all", flush=True)
    return node


def main() -> int:
    seconds, count = float(sys.argv[1]), int(sys.argv[2])
    factories = node_factories([1], parse_nodes(ALL_NODES), "nmpc")
    factories += [partial(slow_node, i, seconds, count) for i in range(1, count + 1)]
    return run_nodes(factories, ["--ros-args", "--log-level", "warn"], executor_class=events_executor)


if __name__ == "__main__":
    sys.exit(main())

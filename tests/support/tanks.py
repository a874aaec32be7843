"""Several tanks' stacks in one process, each in lockstep on its own clock topic.

``python tests/support/tanks.py SPEC.json`` with SPEC a list of
``{"namespace": "/tankA", "plant": {...}, "controller": {...}, "reference": {...}}``
parameter overrides. Each tank's four nodes are the ordinary node classes; every node
of a tank remaps ``/clock`` to ``<namespace>/clock`` (the plant publishes it, the
others' time sources subscribe to it), so the tanks' sim times stay apart.
"""
from __future__ import annotations

import json
import sys
from functools import partial

from rclpy.parameter import Parameter

from tank_bringup_scripts.reference_publisher import ReferencePublisher
from tank_estimator.estimator_node import EstimatorNode
from tank_mpc.controller_node import ControllerNode
from tank_plant.plant_node import PlantNode
from tank_plant.ros.runner import run_nodes
NODES = {"reference": ReferencePublisher, "estimator": EstimatorNode, "controller": ControllerNode,
         "plant": PlantNode}


def factories(spec: list[dict]) -> list:
    out = []
    for tank in spec:
        namespace = tank["namespace"]
        for key, cls in NODES.items():
            values = {"use_sim_time": key != "plant", **tank.get(key, {})}
            out.append(partial(cls, namespace=namespace,
                               cli_args=["--ros-args", "-r", f"/clock:={namespace}/clock"],
                               parameter_overrides=[Parameter(k, value=v) for k, v in values.items()]))
    return out


def main() -> int:
    with open(sys.argv[1]) as handle:
        spec = json.load(handle)
    return run_nodes(factories(spec), sys.argv[2:])


if __name__ == "__main__":
    sys.exit(main())

"""One tank's whole stack composed in one process and one executor:
``python -m tank_bringup_scripts.composed --ros-args -r __ns:=/tank7 --params-file ...``.

The plant, estimator, controller and reference publisher are the same node
classes the separate executables run; composing them saves a process per node
(memory, start-up), which matters for a fleet of tanks on one machine.
"""
from __future__ import annotations

import sys

from tank_bringup_scripts.reference_publisher import ReferencePublisher
from tank_estimator.estimator_node import EstimatorNode
from tank_mpc.controller_node import ControllerNode
from tank_plant.plant_node import PlantNode
from tank_plant.ros.runner import run_nodes
def main(args: list[str] | None = None) -> int:
    return run_nodes([ReferencePublisher, EstimatorNode, ControllerNode, PlantNode], args)


if __name__ == "__main__":
    sys.exit(main())

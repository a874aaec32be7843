"""What the tests share (a package, not a test module: pytest collects nothing here).

* :mod:`support.limits`: the tank's constants and limits, read from the packages' YAML files
  (tank.yaml, controller.yaml, plant.yaml), and the checks on published inlet flows.
* :mod:`support.processes`: ROS domains for tests, and child processes started with the run
  script's own launcher (:class:`tank_bringup_scripts.run.Stack`).
* :mod:`support.probe`: the test process's own rclpy node (:class:`Probe`).
* :mod:`support.stacks`: one tank's nodes as separate processes, or composed in one.
* :mod:`support.fakes`: a plant and an estimator played by the test.
* :mod:`support.runs`: the run script in lockstep; a command run from start to exit.
* :mod:`support.bags`: bags read with ``mcap`` + ``mcap-ros2-support`` (as Foxglove reads them).
* :mod:`support.netns`: simulated hosts (network namespaces on veth links), removed after use.
* Runnable stand-ins, started by path (``python tests/support/echo.py ...``):
  ``echo.py`` (``ros2 topic echo``), ``topic_pub.py`` (``ros2 topic pub``), ``burst.py`` (a burst
  of messages), ``flood.py`` (a hostile reference client), ``commander.py`` (a second publisher of
  a plant's command), ``tanks.py`` (several tanks composed in one process); the others share ``script_node.py`` (rclpy up, one node, clean shutdown).
"""

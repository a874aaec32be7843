"""The rclpy life of the runnable stand-ins (burst.py, flood.py, topic_pub.py, echo.py).

They are started by path (``python tests/support/burst.py ...``), so this module is
imported by them as ``script_node``, from their own directory (the first entry of
``sys.path`` of a script).

:func:`script_node` inits rclpy, creates the one node and, whatever ends the block,
destroys the node and shuts rclpy down (Jazzy's ``rclpy.init`` is no context manager);
Ctrl-C (SIGINT, what the tests' ``NodeProcess.stop`` sends) and an external shutdown end
the block quietly. :func:`spin_until` spins the node until a condition holds.
"""
from __future__ import annotations

import faulthandler
import gc
import signal
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

#: Longest a turn of :func:`spin_until` waits for work [s].
SPIN_PERIOD = 0.02


@contextmanager
def script_node(name: str, namespace: str | None = None, args: Sequence[str] | None = None) -> Iterator[Node]:
    """rclpy up (with ``args``, e.g. ``--ros-args -p ...``) and a node ``name`` in
    ``namespace``; the node destroyed and rclpy shut down after the block."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # as run_nodes: stacks before a SIGKILL
    rclpy.init(args=None if args is None else list(args))
    node = Node(name, namespace=namespace)
    try:
        yield node
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        gc.freeze()  # as tank_plant.ros.runner.run_nodes: the exit need not collect the imports


def spin_until(node: Node, condition: Callable[[], bool], period: float = SPIN_PERIOD) -> None:
    """Spin ``node`` (turns of at most ``period`` s) until ``condition()`` holds."""
    while not condition():
        rclpy.spin_once(node, timeout_sec=period)

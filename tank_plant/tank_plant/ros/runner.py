"""Running nodes: one or several composed in one executor, until a signal or shutdown."""
from __future__ import annotations

import argparse
import faulthandler
import gc
import signal
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args


#: On a signal, how long all publishers together wait for their acknowledgements [s].
ACK_WAIT = 0.5
#: How long the executor's shutdown waits for a callback in progress [s].
EXECUTOR_SHUTDOWN_WAIT = 0.5


def _wait_for_acks(nodes: list[Node]) -> None:
    deadline = time.monotonic() + ACK_WAIT
    for node in nodes:
        for publisher in node.publishers:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            publisher.wait_for_all_acked(Duration(seconds=left))


def _drain(executor: Executor, handled: Callable[[], int]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    start = idle_since = time.monotonic()
    count = handled()
    while time.monotonic() - idle_since < DRAIN_IDLE and time.monotonic() - start < DRAIN_LIMIT:
        executor.spin_once(timeout_sec=DRAIN_IDLE / 4)
        if handled() != count:
            count, idle_since = handled(), time.monotonic()


def events_executor(**kwargs: Any) -> Executor:
    """rclpy's EventsExecutor (``kwargs``: its own, e.g. ``context``), for the fleet and for
    the run script's lockstep: it dispatches callbacks from C++, where the
    SingleThreadedExecutor rebuilds its wait set in Python at every turn (in lockstep about
    4 ms a sample through the graph against 7-9 ms). But it takes events first come, first
    served, so a flood on one subscription delays everything queued behind it: under 15 000
    setpoints a second the controller missed its flows, and with the plant and the estimator
    in it a burst of 10 000 levels in a second led to two published flows 0.02 m^3/s apart
    (1 of 6 runs). The SingleThreadedExecutor takes one message of each ready entity per
    turn, so the nodes run in it by default, wherever wall-clock deadlines meet input from
    outside."""
    from rclpy.experimental.events_executor import EventsExecutor

    return EventsExecutor(**kwargs)


#: The executors a node process can spin in, by the name of its ``--executor`` option.
EXECUTORS: dict[str, Callable[..., Executor]] = {"single": SingleThreadedExecutor, "events": events_executor}


def executor_option(args: list[str] | None, default: str = "single") -> Callable[..., Executor]:
    """The executor named by ``--executor single|events`` among the process's arguments
    outside ``--ros-args`` (``args``, default sys.argv), e.g. ``ros2 run tank_mpc controller
    --executor events --ros-args ...``; without it, the node's ``default`` (a key of
    :data:`EXECUTORS`)."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--executor", choices=EXECUTORS, default=default)
    own, _ = parser.parse_known_args(remove_ros_args(sys.argv if args is None else args)[1:])
    return EXECUTORS[own.executor]


def run_node(factory: Callable[[], Node], args: list[str] | None = None,
             drain: Callable[[Node], int] | None = None, default_executor: str = "single") -> int:
    """Create the node and spin it until Ctrl-C, SIGTERM or shutdown (see :func:`run_nodes`),
    in the executor of the process's ``--executor`` option, else ``default_executor``."""
    return run_nodes([factory], args, drain, executor_option(args, default_executor))


#: With ``drain``: after a signal, messages already received are handled until none
#: has come for this long [s] (at most DRAIN_LIMIT s).
DRAIN_IDLE = 0.2
DRAIN_LIMIT = 3.0


class _Builder:
    """Creates the nodes of ``factories`` one at a time inside the executor, each added to it at
    once: the first one here, the others each from one call of a timer of period 0 on the first
    node. What became due while a node was being built (a sample, a message) is handled before
    the next one is built (the EventsExecutor queues the timer's next call behind it), so
    no node waits for its executor while the others are built: a fleet child that built its
    700 nodes first and spun then left the plants built first up to 80 s without an executor
    and swamped itself with their backlog. An exception of a factory is raised by
    :meth:`check`, in the executor's loop."""

    def __init__(self, factories: list[Callable[[], Node]], executor: Executor, nodes: list[Node]) -> None:
        self.factories, self.executor, self.nodes = iter(factories), executor, nodes
        self.error: Exception | None = None
        self.timer = None
        if self._build() and len(factories) > 1:
            self.timer = nodes[0].create_timer(0.0, self._next)
        self.check()

    def _build(self) -> bool:
        """Create the next node and add it to the executor; False once there is none (or it failed)."""
        factory = next(self.factories, None)
        if factory is None:
            return False
        try:
            node = factory()
        except Exception as exc:  # noqa: BLE001 - raised by check(), outside the executor's callback
            self.error = exc
            return False
        self.nodes.append(node)
        self.executor.add_node(node)
        return True

    def _next(self) -> None:
        if not self._build():
            self.timer.cancel()

    def check(self) -> None:
        """Raise a factory's exception; once every node is built, remove the timer."""
        if self.error is not None:
            raise self.error
        if self.timer is not None and self.timer.is_canceled():
            self.nodes[0].destroy_timer(self.timer)
            self.timer = None


def run_nodes(factories: Iterable[Callable[[], Node]], args: list[str] | None = None,
              drain: Callable[[Node], int] | None = None,
              executor_class: Callable[[], Executor] | None = None) -> int:
    """Create the nodes, compose them in one executor (``executor_class()``, default: the
    process's ``--executor`` option, see :func:`executor_option`), spin until Ctrl-C,
    SIGTERM or shutdown. The executor spins while the nodes are built, each node from the
    moment it exists (:class:`_Builder`).

    Spins with a short timeout so that a signal always ends the loop, after the callback
    in progress (a signal is never raised inside a callback, where rclpy's EventsExecutor
    would log it as the callback's failure). A signal does not shut ROS down at once:
    every publisher first gets up to ``ACK_WAIT`` seconds for its subscribers to
    acknowledge what it sent (so a recorder gets the last samples), and with ``drain``
    (the recorder: a count of the messages it has handled) the messages already delivered
    are handled, until the count stops growing. A node that cannot start (a bad parameter
    file, a missing security enclave) prints why and the function returns 2."""
    factories = list(factories)
    executor_class = executor_option(args) if executor_class is None else executor_class
    # A node that does not stop: the run script sends SIGUSR1 before SIGKILL, and the stacks of
    # every thread go to stderr (the node's log), Python's even when C code holds the thread.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. an unreadable --params-file
        print(f"[FATAL] cannot start: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 2
    deferred: list[int] = []  # signals received: they end the run between two turns of the executor

    def defer(signum: int, frame: Any) -> None:
        deferred.append(signum)

    def catch_signals() -> None:
        signal.signal(signal.SIGINT, defer)
        signal.signal(signal.SIGTERM, defer)

    catch_signals()
    nodes: list[Node] = []
    executor: Executor | None = None
    code = 0
    try:
        executor = executor_class()
        catch_signals()  # again: an executor may install handlers of its own
        builder = _Builder(factories, executor, nodes)
        while rclpy.ok() and not deferred:
            executor.spin_once(timeout_sec=0.1)
            builder.check()
        if deferred:
            raise KeyboardInterrupt
    except (KeyboardInterrupt, ExternalShutdownException):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if nodes and rclpy.ok():
            _wait_for_acks(nodes)
            if drain is not None:
                _drain(executor, lambda: drain(nodes[0]))
    except Exception as exc:  # noqa: BLE001 - report why a node could not start, then fail
        if len(nodes) < len(factories):
            print(f"[FATAL] cannot start: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
            code = 2
        else:
            raise
    finally:
        # rclpy's order: the executor lets go of the nodes (the EventsExecutor also stops its
        # timer thread and its middleware callbacks), then the nodes go, then the context.
        if executor is not None:
            executor.shutdown(timeout_sec=EXECUTOR_SHUTDOWN_WAIT)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        # Nothing of the nodes is left to collect: the interpreter's exit then skips collecting
        # what the imports made (a controller process: SIGINT to exit 0.36-0.43 -> 0.16-0.25 s,
        # 0.15-0.35 s less CPU). Its own finalization, and Fast DDS's, run as before.
        gc.freeze()
    return code

"""Lifecycle nodes: an invalid transition requested through ``~/change_state`` is refused.

rclpy's LifecycleNode (Jazzy, rclpy 7.1) lets the state machine's RCLError ("Transition is not
registered") escape the ChangeState service callback when a request names a transition the
current state does not have (``activate`` while unconfigured, an unknown id): the executor
re-raises it and the node's process dies. ``ros2 lifecycle set`` checks the transition first,
any other client does not. :func:`refuse_invalid_transitions` wraps the service's callback:
such a request gets ``success: false``, the state stays, and the node says so (WARN).
"""
from __future__ import annotations

from rclpy._rclpy_pybind11 import RCLError
from rclpy.lifecycle import LifecycleNode


def refuse_invalid_transitions(node: LifecycleNode) -> None:
    service = node._service_change_state
    change = service.callback

    def guarded(request, response):
        try:
            return change(request, response)
        except RCLError as exc:  # raised before any state changed: the transition does not exist here
            node.get_logger().warning(f"refused transition {request.transition.id} {request.transition.label!r} "
                                      f"in state {node._state_machine.current_state[1]}: {exc}")
            response.success = False
            return response

    service.callback = guarded

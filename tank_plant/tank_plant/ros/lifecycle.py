"""Lifecycle nodes of the stack: :class:`ManagedNode`, the ``autostart`` parameter, and invalid
transitions requested through ``~/change_state`` refused.

rclpy's LifecycleNode (Jazzy, rclpy 7.1) lets the state machine's RCLError ("Transition is not
registered") escape the ChangeState service callback when a request names a transition the
current state does not have (``activate`` while unconfigured, an unknown id): the executor
re-raises it and the node's process dies. ``ros2 lifecycle set`` checks the transition first,
any other client does not. :func:`refuse_invalid_transitions` wraps the service's callback:
such a request gets ``success: false``, the state stays, and the node says so (WARN).

Every managed node has the read-only ``autostart`` parameter (:data:`AUTOSTART`, true by
default): it configures and activates at start, so ``ros2 run`` alone closes the loop; false
leaves the node unconfigured for a manager (``run``, ``ros2 lifecycle set``). Without the
communication interface (``enable_communication_interface=False``: the fleet's lean nodes) a
node has no lifecycle services and runs as autostart made it.
"""
from __future__ import annotations

from rclpy._rclpy_pybind11 import RCLError
from rclpy.lifecycle import LifecycleNode

from tank_plant.table import Setting

#: The read-only parameter of every managed node.
AUTOSTART = Setting("autostart", "configure and activate at start (false: unconfigured until ~/change_state)",
                    read_only=True)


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


class ManagedNode(LifecycleNode):
    """A LifecycleNode whose ChangeState service refuses invalid transitions, with
    :meth:`lifecycle_state` and :meth:`start` (the ``autostart`` parameter's work)."""

    def __init__(self, node_name: str, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        if hasattr(self, "_service_change_state"):  # with the communication interface
            refuse_invalid_transitions(self)

    def destroy_node(self) -> None:
        """The node, then its state machine: that holds the rcl node (and rcl's transition-event
        publisher) until it is destroyed, which rclpy's destroy_node does not do."""
        super().destroy_node()
        self._state_machine.destroy_when_not_in_use()

    def lifecycle_state(self) -> str:
        """The label of the current state (unconfigured, inactive, active, finalized)."""
        return self._state_machine.current_state[1]

    def start(self, autostart: bool) -> None:
        """With ``autostart``: configure, then activate; ValueError if either fails (the
        node's log says why), so that the process does not run half started."""
        if not autostart:
            return
        self.trigger_configure()
        if self.lifecycle_state() != "inactive":
            raise ValueError("autostart: configure failed (see the log above)")
        self.trigger_activate()
        if self.lifecycle_state() != "active":
            raise ValueError("autostart: activate failed (see the log above)")
